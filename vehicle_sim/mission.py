"""Mission protocol (mavlink.io "Mission Protocol"), enough for ground stations.

Downloads (MISSION_REQUEST_LIST → MISSION_COUNT → MISSION_REQUEST_INT → MISSION_ITEM_INT →
MISSION_ACK) and uploads (MISSION_COUNT → MISSION_REQUEST_INT … → MISSION_ACK), and
MISSION_CLEAR_ALL, for the mission, fence and rally plans. Items are stored and returned, never
flown: the vehicle has no AUTO mode (docs/VEHICLE.md). Pure: messages in, messages out.
"""

from __future__ import annotations

from dataclasses import dataclass

from vehicle_sim.messages import mavlink

__all__ = ["MAX_ITEMS", "MissionStore"]

M = mavlink
MAX_ITEMS = 256
MISSION_TYPES = (
    M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY,
)

Item = tuple[int, int, int, int, float, float, float, float, int, int, float]
# (frame, command, current, autocontinue, param1..4, x, y, z)


@dataclass
class _Upload:
    mission_type: int
    count: int
    partner: tuple[int, int]
    items: list[Item]


class MissionStore:
    def __init__(self) -> None:
        self._plans: dict[int, list[Item]] = {t: [] for t in MISSION_TYPES}
        self._upload: _Upload | None = None

    def count(self, mission_type: int = M.MAV_MISSION_TYPE_MISSION) -> int:
        return len(self._plans.get(mission_type, ()))

    def handle(self, msg: mavlink.MAVLink_message, src: tuple[int, int],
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
            self._plans[mtype] = up.items
            self._upload = None
            return [self._ack(src, M.MAV_MISSION_ACCEPTED, mtype)]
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
