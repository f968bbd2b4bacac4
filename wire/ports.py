"""The default port layout (PX4 SITL's for UAVs 1-10, then a block of its own).

UAV i's vehicle sends to its agent on UDP ``api_port(i)``:

- i = 1..10: 14540 + i - 1 (14540..14549), as PX4 SITL's offboard links;
- i = 11..250: 14600 + i - 11 (14600..14839), clear of the ground station (14550) and the
  recorder's relay (14551) and of PX4's own local ports (14580 + i, 18570 + i): the PX4
  block would reach 14550 at i = 11.

With an explicit base (``--api-base-port B``) every UAV uses B + i - 1, as before.
"""

from __future__ import annotations

from formation_core.limits import MAX_UAV_ID

__all__ = ["API_BASE_PORT", "GCS_PORT", "MAX_UAVS", "RELAY_PORT", "api_port"]

API_BASE_PORT = 14540
HIGH_BASE_PORT = 14600
GCS_PORT = 14550
RELAY_PORT = 14551
# the layout's limit: a round 250 within the ids a UAV may have (1..MAX_UAV_ID = 254), which
# is what `up` runs with no --api-base-port
MAX_UAVS = MAX_UAV_ID - 4


def api_port(uav_id: int, base: int | None = None) -> int:
    """UDP port on which agent `uav_id` listens for its vehicle (see the module docstring)."""
    if base is not None:
        return base + uav_id - 1
    if uav_id <= 10:
        return API_BASE_PORT + uav_id - 1
    return HIGH_BASE_PORT + uav_id - 11
