"""Telemetry stream schedule for one link: which message is due when (simulated time).

Each streamed message has an interval (settable by MAV_CMD_SET_MESSAGE_INTERVAL, per link as in
PX4) and is due on the grid k * interval, so measured periods stay exact even when the loop
wakes late; a due time that has passed by more than one interval is skipped, not burst.
"""

from __future__ import annotations

import math

from vehicle_sim.messages import mavlink

__all__ = ["DEFAULT_INTERVALS_S", "StreamSchedule"]

M = mavlink
DEFAULT_INTERVALS_S: dict[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.1,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.1,
    M.MAVLINK_MSG_ID_ATTITUDE: 0.1,
    M.MAVLINK_MSG_ID_VFR_HUD: 0.1,
    M.MAVLINK_MSG_ID_SYS_STATUS: 0.5,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 0.5,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.5,
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 0.5,
    M.MAVLINK_MSG_ID_HOME_POSITION: 2.0,
}
FIXED = frozenset({M.MAVLINK_MSG_ID_HEARTBEAT})  # 1 Hz always: ground stations time out on it
MAX_INTERVAL_S = 3600.0
FAST_INTERVAL_S = 0.25


class StreamSchedule:
    def __init__(self, min_interval_s: float, phase_s: float = 0.0) -> None:
        """`phase_s` shifts every grid (k * interval + phase): hosts with many vehicles
        spread them over the 10 Hz period instead of sending every vehicle at once."""
        self.min_interval_s = min_interval_s
        self.phase_s = phase_s
        self._interval: dict[int, float | None] = dict(DEFAULT_INTERVALS_S)
        self._next: dict[int, float] = {m: phase_s for m in DEFAULT_INTERVALS_S}

    def interval_s(self, msgid: int) -> float | None:
        """Current interval; None when disabled. KeyError when `msgid` is not a stream."""
        return self._interval[msgid]

    def set_interval(self, msgid: int, interval_us: float, t_s: float) -> str | None:
        """Apply SET_MESSAGE_INTERVAL semantics: -1 disables, 0 restores the default.

        Returns None on success or the reason it was refused. Intervals below the physics
        step are raised to it (no new data would exist in between).
        """
        if msgid not in DEFAULT_INTERVALS_S:
            return f"message {msgid} is not streamed"
        if msgid in FIXED:
            return "HEARTBEAT is fixed at 1 Hz"
        if not math.isfinite(interval_us):
            return "interval must be finite"
        if interval_us < -0.5:
            self._interval[msgid] = None
            return None
        if interval_us < 0.5:
            interval = DEFAULT_INTERVALS_S[msgid]
        else:
            interval = min(max(interval_us * 1e-6, self.min_interval_s), MAX_INTERVAL_S)
        self._interval[msgid] = interval
        # restart on the new grid from the next multiple after now
        k = math.floor((t_s - self.phase_s) / interval + 1e-9)
        self._next[msgid] = self.phase_s + (k + 1) * interval
        return None

    def due(self, t_s: float, fast: bool | None = None) -> list[int]:
        """Messages due at `t_s`; each is rescheduled to its next grid point after `t_s`.

        `fast` picks only the streams faster than FAST_INTERVAL_S (True) or only the others
        (False): the host sends the fast ones of every vehicle first, so that the slow ones
        never delay them (period jitter with many vehicles per process).
        """
        out = []
        for msgid, nxt in self._next.items():
            interval = self._interval[msgid]
            if interval is None or nxt > t_s + 1e-9:
                continue
            if fast is not None and (interval < FAST_INTERVAL_S) != fast:
                continue
            out.append(msgid)
            nxt += interval
            if nxt <= t_s + 1e-9:
                nxt += math.floor((t_s - nxt) / interval + 1e-9) * interval + interval
            self._next[msgid] = nxt
        return out

    def next_due_s(self) -> float:
        return min(
            (n for m, n in self._next.items() if self._interval[m] is not None),
            default=math.inf,
        )
