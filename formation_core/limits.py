"""Limits that the whole stack shares (the core's checks, the wire's codecs, the shells' flags).

Kept in the core because the scenario's checks need them and the core imports nothing else of
the project; `wire` and the shells import them from here.
"""

from __future__ import annotations

__all__ = ["MAX_UAV_ID"]

# MAVLink system ids 1..254 are the ids a UAV may have (255 is the ground station's); the plan
# payload writes ids as one byte on the same range
MAX_UAV_ID = 254
