"""Mission protocol (mavlink.io "Mission Protocol"), enough for ground stations.

Downloads (MISSION_REQUEST_LIST → MISSION_COUNT → MISSION_REQUEST_INT → MISSION_ITEM_INT →
MISSION_ACK) and uploads (MISSION_COUNT → MISSION_REQUEST_INT … → MISSION_ACK), and
MISSION_CLEAR_ALL, for the mission, fence and rally plans. A completed mission or fence
upload is checked (`check`, :class:`FormationCheck`: what the formation can fly) before it
is stored: refused, it answers MISSION_ACK with the result and changes nothing; accepted, it
waits in `orders` for the lockstep clock, which hands it to the agent (docs/VEHICLE.md,
"Missions"). Rally points are stored only. Pure: messages in, messages out.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from formation_core.mission import MissionError
from formation_core.orders import (
    FENCE,
    MISSION,
    Route,
    WireItem,
    fence_zones,
    plan_route,
    route_waypoints,
    scenario_under,
)
from formation_core.reference import mission_reference
from formation_core.scenario import Scenario
from vehicle_sim.messages import mavlink
from wire.mavlink import MAV_CMD_FORMATION_MISSION

__all__ = ["CMD_FORMATION_MISSION", "MAX_ITEMS", "FormationCheck", "MissionStore"]

M = mavlink
MAX_ITEMS = 256
MISSION_TYPES = (
    M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY,
)

Item = tuple[int, int, int, int, float, float, float, float, int, int, float]
# (frame, command, current, autocontinue, param1..4, x, y, z)


# agent -> its vehicle (COMMAND_LONG, MAV_CMD_USER_3): the formation flies a mission;
# param1 the current item, param2 the items, param3 MISSION_STATE, param4 the item just
# reached (-1 none), param5 1 when this vehicle is the one the mission was uploaded to
CMD_FORMATION_MISSION = MAV_CMD_FORMATION_MISSION
# (MAV_MISSION_RESULT, why refused, whether the formation flies it)
Check = Callable[[int, tuple[WireItem, ...], float], tuple[int, str, bool]]


class FormationCheck:
    """What the formation can fly, judged at the vehicle when an upload completes: the
    mission's items (formation_core.orders.route_waypoints) and its legs from where the
    leader will be at the next step, on the path this vehicle last gave it (the scenario's
    until then); a fence's items. The agent checks again against its own view."""

    def __init__(self, scenario: Scenario, sysid: int) -> None:
        self.scenario = scenario
        self.sysid = sysid
        self.route: Route | None = None

    def __call__(self, mtype: int, rows: tuple[WireItem, ...], t_s: float,
                 ) -> tuple[int, str, bool]:
        sc = self.scenario
        if mtype == MISSION and len(rows) <= 1:
            return M.MAV_MISSION_ACCEPTED, "", False  # a home position alone: stored only
        try:
            if mtype == MISSION:
                k = min(math.floor(t_s / sc.dt_s + 1e-9) + 1, sc.steps)
                x = mission_reference(scenario_under(sc, self.route, None), 0.0).states[k]
                wps = route_waypoints(sc, rows, float(x[2]))
                self.route = plan_route(sc, wps, k * sc.dt_s, self.sysid,
                                        (float(x[0]), float(x[1]), float(x[3])))
            elif mtype == FENCE:
                fence_zones(sc, rows)
        except MissionError as exc:
            return exc.result, str(exc), False
        return M.MAV_MISSION_ACCEPTED, "", True


@dataclass
class _Upload:
    mission_type: int
    count: int
    partner: tuple[int, int]
    items: list[Item]


class MissionStore:
    def __init__(self, check: Check | None = None,
                 say: Callable[[str], None] | None = None) -> None:
        self._plans: dict[int, list[Item]] = {t: [] for t in MISSION_TYPES}
        self._upload: _Upload | None = None
        self._check = check
        self._say = say
        # accepted uploads for the formation, (mission_type, items), oldest first
        self.orders: list[tuple[int, tuple[WireItem, ...]]] = []
        self.refused = 0
        # the formation's mission as the agent reports it (CMD_FORMATION_MISSION)
        self.flying = False
        self.current = -1

    def take_orders(self) -> list[tuple[int, tuple[WireItem, ...]]]:
        out, self.orders = self.orders, []
        return out

    def progress(self, p: list[float]) -> list[mavlink.MAVLink_message]:
        """The agent's report of the formation's mission: AUTO while it is active; the
        vehicle it was uploaded to reports MISSION_CURRENT and MISSION_ITEM_REACHED."""
        if not all(math.isfinite(x) for x in p[:5]):
            return []
        seq, total, state, reached = (max(round(x), -1) for x in p[:4])
        self.flying = state == M.MISSION_STATE_ACTIVE
        if round(p[4]) != 1:
            return []
        out: list[mavlink.MAVLink_message] = []
        if reached >= 0:
            out.append(M.MAVLink_mission_item_reached_message(min(reached, 65535)))
        self.current = seq
        out.append(M.MAVLink_mission_current_message(
            min(max(seq, 0), 65535), min(max(total, 0), 65535), min(max(state, 0), 255)))
        return out

    def _complete(self, up: _Upload, src: tuple[int, int], t_s: float,
                  ) -> mavlink.MAVLink_message:
        """A whole upload: checked for the formation, then stored (or refused whole)."""
        self._upload = None
        rows = tuple((f, c, p1, p2, p3, p4, x, y, z)
                     for f, c, _, _, p1, p2, p3, p4, x, y, z in up.items)
        if self._check is not None and up.mission_type in (MISSION, FENCE):
            result, why, flies = self._check(up.mission_type, rows, t_s)
            if result != M.MAV_MISSION_ACCEPTED:
                self.refused += 1
                if self._say is not None:
                    self._say(f"mission refused: {why}"[:50])
                return self._ack(src, result, up.mission_type)
            # one of each type waits: a later upload replaces an earlier (the formation
            # would fly the later anyway), so a flood cannot swell a step's report
            if flies:
                self.orders = [o for o in self.orders if o[0] != up.mission_type]
                self.orders.append((up.mission_type, rows))
        self._plans[up.mission_type] = up.items
        return self._ack(src, M.MAV_MISSION_ACCEPTED, up.mission_type)

    def count(self, mission_type: int = M.MAV_MISSION_TYPE_MISSION) -> int:
        return len(self._plans.get(mission_type, ()))

    def handle(self, msg: mavlink.MAVLink_message, src: tuple[int, int], t_s: float = 0.0,
               ) -> list[mavlink.MAVLink_message]:
        """Replies to one mission-protocol message from `src` = (sysid, compid)."""
        mid = msg.get_msgId()
        mtype = int(getattr(msg, "mission_type", 0))
        sysid, compid = src
        if mtype not in self._plans:
            return [self._ack(src, M.MAV_MISSION_UNSUPPORTED, mtype)]
        if mid == M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST:
            return [M.MAVLink_mission_count_message(sysid, compid, len(self._plans[mtype]),
                                                    mtype)]
        if mid in (M.MAVLINK_MSG_ID_MISSION_REQUEST_INT, M.MAVLINK_MSG_ID_MISSION_REQUEST):
            plan = self._plans[mtype]
            if not 0 <= msg.seq < len(plan):
                return [self._ack(src, M.MAV_MISSION_INVALID_SEQUENCE, mtype)]
            fr, cmd, cur, auto, p1, p2, p3, p4, x, y, z = plan[msg.seq]
            return [M.MAVLink_mission_item_int_message(
                sysid, compid, msg.seq, fr, cmd, cur, auto, p1, p2, p3, p4, x, y, z, mtype)]
        if mid == M.MAVLINK_MSG_ID_MISSION_COUNT:
            if msg.count > MAX_ITEMS:
                self._upload = None
                return [self._ack(src, M.MAV_MISSION_NO_SPACE, mtype)]
            if msg.count == 0:
                self._plans[mtype] = []
                self._upload = None
                return [self._ack(src, M.MAV_MISSION_ACCEPTED, mtype)]
            self._upload = _Upload(mtype, msg.count, src, [])
            return [M.MAVLink_mission_request_int_message(sysid, compid, 0, mtype)]
        if mid in (M.MAVLINK_MSG_ID_MISSION_ITEM_INT, M.MAVLINK_MSG_ID_MISSION_ITEM):
            up = self._upload
            if up is None or up.partner != src or up.mission_type != mtype:
                return [self._ack(src, M.MAV_MISSION_OPERATION_CANCELLED, mtype)]
            if msg.seq != len(up.items):  # duplicate or out of order: ask again for the next
                return [M.MAVLink_mission_request_int_message(sysid, compid, len(up.items),
                                                              mtype)]
            x, y = msg.x, msg.y
            if mid == M.MAVLINK_MSG_ID_MISSION_ITEM:  # float lat/lon in degrees
                x, y = round(x * 1e7), round(y * 1e7)
            up.items.append((msg.frame, msg.command, msg.current, msg.autocontinue, msg.param1,
                             msg.param2, msg.param3, msg.param4, int(x), int(y), msg.z))
            if len(up.items) < up.count:
                return [M.MAVLink_mission_request_int_message(sysid, compid, len(up.items),
                                                              mtype)]
            return [self._complete(up, src, t_s)]
        if mid == M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL:
            self._plans[mtype] = []
            self._upload = None
            return [self._ack(src, M.MAV_MISSION_ACCEPTED, mtype)]
        return []  # MISSION_ACK from the other side and anything else: nothing to say

    @staticmethod
    def _ack(src: tuple[int, int], result: int, mtype: int) -> mavlink.MAVLink_message:
        return M.MAVLink_mission_ack_message(src[0], src[1], result, mtype)


MISSION_MSG_IDS = frozenset({
    M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST, M.MAVLINK_MSG_ID_MISSION_REQUEST_INT,
    M.MAVLINK_MSG_ID_MISSION_REQUEST, M.MAVLINK_MSG_ID_MISSION_COUNT,
    M.MAVLINK_MSG_ID_MISSION_ITEM_INT, M.MAVLINK_MSG_ID_MISSION_ITEM,
    M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL, M.MAVLINK_MSG_ID_MISSION_ACK,
})
