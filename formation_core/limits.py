"""Limits that the whole stack shares (the core's checks, the wire's codecs, the shells' flags).

Kept in the core because the scenario's checks need them and the core imports nothing else of
the project; `wire` and the shells import them from here.
"""

from __future__ import annotations

__all__ = [
    "MAX_UAV_ID",
    "PLAN_DETOUR_BYTES",
    "PLAN_MAX_BYTES",
    "PLAN_RADAR_BYTES",
    "PLAN_V3_FIXED_BYTES",
    "PLAN_V3_STEP_BYTES",
    "PLAN_V3_UAV_BYTES",
]

# MAVLink system ids 1..254 are the ids a UAV may have (255 is the ground station's); the plan
# payload writes ids as one byte on the same range
MAX_UAV_ID = 254

# The plan payload's size (docs/WIRE.md): at most PLAN_MAX_BYTES. Its most compact version (3)
# is PLAN_V3_FIXED_BYTES (header, own state, the view's fixed part and id bitmaps), plus each
# predicted step, each UAV (member, slot, ready, known state) at most, each radar (sensed and
# jammed) and each no-fly-zone detour. The scenario refuses a horizon that even version 3
# could not carry for its fleet; wire/plan_codec.py asserts these against its layout.
PLAN_MAX_BYTES = 4096
PLAN_V3_FIXED_BYTES = 196
PLAN_V3_STEP_BYTES = 16
PLAN_V3_UAV_BYTES = 14
PLAN_RADAR_BYTES = 5
PLAN_DETOUR_BYTES = 9
