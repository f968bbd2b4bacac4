"""The formation's mission progress, told by an agent to its vehicle (issue 29).

MAV_CMD_FORMATION_MISSION (COMMAND_LONG to the vehicle, compid 1; docs/VEHICLE.md,
"Missions"): on each waypoint the virtual leader reaches and once a simulated second. The
vehicle shows AUTO while the mission is flown; the vehicle it was uploaded to reports
MISSION_CURRENT and MISSION_ITEM_REACHED to its ground stations.
"""

from __future__ import annotations

import math
from typing import Any

from formation_core.mission import Route
from wire.mavlink import MAV_CMD_FORMATION_MISSION, mavlink

__all__ = ["MissionTeller"]


class MissionTeller:
    def __init__(self, uav_id: int) -> None:
        self.uav_id = uav_id
        self.route: Route | None = None
        self.reached = 0
        self.t_s = -math.inf

    def tell(self, link: Any, progress: tuple[Route, int] | None, t_s: float) -> None:
        """`progress`: the view's route and how many waypoints the leader has reached."""
        if progress is None:
            return
        route, reached = progress
        if route is not self.route:
            self.route, self.reached, self.t_s = route, 0, -math.inf
        if reached == self.reached and t_s - self.t_s < 1.0:
            return
        wps = route.waypoints
        done = reached >= len(wps)
        state = mavlink.MISSION_STATE_COMPLETE if done else mavlink.MISSION_STATE_ACTIVE
        current = wps[min(reached, len(wps) - 1)].seq
        mine = 1 if route.author == self.uav_id else 0
        passed = [wps[i].seq for i in range(self.reached, reached)] or [-1]
        for seq in passed:
            link.send(mavlink.MAVLink_command_long_message(
                self.uav_id, 1, MAV_CMD_FORMATION_MISSION, 0, current, wps[-1].seq + 1,
                state, seq, mine, 0, 0))
        self.reached, self.t_s = reached, t_s
