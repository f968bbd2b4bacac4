"""The per-vehicle autopilot: modes, setpoints, failsafe, commands, parameters (pure).

Fed with decoded MAVLink messages and the simulated time; returns message objects. No socket,
no clock. The plant is formation_core's continuous model (`plant_step`), integrated in fixed
steps of `physics_dt_s` on the grid k * physics_dt_s; a command takes effect from the step in
progress when it arrives. Modes (docs/WIRE.md): HOLD (start-up; hold speed and heading),
GUIDED (follow setpoints), FAILSAFE (GUIDED without a setpoint for FS_SP_TIMEOUT: loiter
about the point where the setpoints stopped at the speed flown then; the next setpoint
resumes GUIDED).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, fields

import numpy as np
from numpy.typing import NDArray

from formation_core.scenario import Scenario
from formation_core.vehicle import (
    HEADING,
    SPEED,
    VehicleParams,
    clamp_heading,
    loiter_direction_clear_of,
    loiter_heading,
    loiter_lead_rad,
    loiter_params,
    loiter_radius_m,
    plant_step,
    turn_rate_rps,
    wrap,
)
from vehicle_sim import messages as msgs
from vehicle_sim.messages import AUTO, FAILSAFE, GUIDED, HOLD, Snapshot, ftp_nak, mavlink
from vehicle_sim.mission import CMD_FORMATION_MISSION, MISSION_MSG_IDS, FormationCheck, MissionStore
from vehicle_sim.params import DEFAULT_FS_TIMEOUT_S, ParamTable
from vehicle_sim.streams import StreamSchedule
from wire.mavlink import MASK_VELOCITY_YAW, param_name

__all__ = ["Autopilot", "AutopilotConfig", "Counters", "advance_fleet"]

M = mavlink
MASK_VEL_YAW = MASK_VELOCITY_YAW  # 0x09C7: velocity + yaw (wire.mavlink)
MASK_VEL = 3527  # 0x0DC7: velocity only (heading = course of v)
FORCE_DISARM = 21196
CMD_COUNTERS = M.MAV_CMD_USER_2  # 31011 to compid 1: counters as STATUSTEXT
LOCAL_FRAMES = frozenset({M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED})
GLOBAL_FRAMES = frozenset({
    M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT,
    M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
})
SAY_INTERVAL_S = 1.0  # rate limit of repeated STATUSTEXT reports (simulated s)
# A setpoint is reported as clamped only beyond the float32 rounding of the wire: a command
# exactly at a limit arrives as e.g. 200.00001 m/s, which is clamped silently
SPEED_WIRE_TOL_MPS = 1e-3
HEADING_WIRE_TOL_RAD = 1e-5
EPS = 1e-9
API_LINK = 1  # the onboard agent's (vehicle_sim.host.API)


# the messages `Autopilot.handle` acts on (any other is counted unhandled)
HANDLED_IDS = frozenset({
    M.MAVLINK_MSG_ID_COMMAND_LONG, M.MAVLINK_MSG_ID_COMMAND_INT,
    M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED, M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT,
    M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST, M.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
    M.MAVLINK_MSG_ID_PARAM_SET, *MISSION_MSG_IDS, M.MAVLINK_MSG_ID_TIMESYNC,
    M.MAVLINK_MSG_ID_SET_MODE, M.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL,
    M.MAVLINK_MSG_ID_HEARTBEAT,
})

@dataclass(frozen=True)
class AutopilotConfig:
    sysid: int
    lat0_deg: float
    lon0_deg: float
    alt_m: float
    north_m: float
    east_m: float
    speed_mps: float
    heading_rad: float
    vehicle: VehicleParams
    physics_dt_s: float
    n_links: int = 2
    fs_timeout_s: float = DEFAULT_FS_TIMEOUT_S
    stream_phase_s: float = 0.0  # offset of every stream's grid (spreads hosted vehicles)
    # a position-target setpoint takes effect this long after the time it is stamped with
    # (the state it was computed from): the scenario's [network] compute_delay_ms
    compute_delay_s: float = 0.0
    fs_loiter_direction: int = 1  # the failsafe loiter's preferred sense (FS_LOIT_DIR)
    # the geofence: no-fly zones as enclosing circles, north_m, east_m, radius_m
    fence_circles: tuple[tuple[float, float, float], ...] = ()
    # what an uploaded mission is checked against (None: missions are stored only)
    scenario: Scenario | None = field(default=None, compare=False, repr=False)

    @classmethod
    def from_scenario(cls, scenario: Scenario, vid: int, n_links: int = 2,
                      stream_phase_s: float = 0.0) -> AutopilotConfig:
        """Vehicle `vid`'s initial state from the scenario's [[vehicles]] (KeyError if none)."""
        init = scenario.vehicle(vid)
        return cls(
            sysid=vid, lat0_deg=scenario.origin.lat_deg, lon0_deg=scenario.origin.lon_deg,
            alt_m=scenario.origin.alt_m, north_m=init.north_m, east_m=init.east_m,
            speed_mps=init.speed_mps, heading_rad=math.radians(init.heading_deg),
            vehicle=VehicleParams.from_limits(scenario.limits, scenario.dt_s),
            physics_dt_s=scenario.dmpc.physics_dt_s, n_links=n_links,
            stream_phase_s=stream_phase_s,
            compute_delay_s=scenario.network.compute_delay_ms / 1000.0,
            fs_loiter_direction=init.loiter_direction,
            fence_circles=tuple((z.north_m, z.east_m, z.radius_m) for z in scenario.nfz),
            scenario=scenario,
        )


@dataclass
class Counters:
    """Per-vehicle event counts (reported in the exit JSON line and by MAV_CMD_USER_2)."""

    rx_datagrams: int = 0
    rx_bytes: int = 0
    rx_frames: int = 0  # frames that decoded
    bad_prefix: int = 0
    truncated: int = 0
    bad_incompat: int = 0
    bad_crc: int = 0
    bad_payload: int = 0
    unknown_msg: int = 0
    unsigned: int = 0
    bad_signature: int = 0
    replay: int = 0
    own_echo: int = 0
    wrong_target: int = 0
    forwarded: int = 0
    handled: int = 0
    unhandled: int = 0
    handler_error: int = 0
    commands: int = 0
    cmd_unsupported: int = 0
    cmd_denied: int = 0
    sp_accepted: int = 0
    sp_clamped: int = 0
    sp_ignored_mask: int = 0
    sp_ignored_frame: int = 0
    sp_bad_value: int = 0
    sp_not_guided: int = 0
    param_set: int = 0
    param_rejected: int = 0
    param_unknown: int = 0
    failsafe: int = 0
    tx_packets: int = 0
    tx_errors: int = 0

    def add(self, name: str, n: int = 1) -> None:
        setattr(self, name, getattr(self, name) + n)

    def as_dict(self) -> dict[str, int]:
        return asdict(self)

    @property
    def rx_errors(self) -> int:
        return (self.bad_prefix + self.truncated + self.bad_incompat + self.bad_crc
                + self.bad_payload + self.unsigned + self.bad_signature + self.replay)


def _finite(*xs: float) -> bool:
    return all(isinstance(x, int | float) and math.isfinite(x) for x in xs)


class Autopilot:
    """One vehicle: plant state, mode, command, parameters, streams, mission, counters."""

    def __init__(self, cfg: AutopilotConfig) -> None:
        self.cfg = cfg
        self.sysid = cfg.sysid
        self.h_s = cfg.physics_dt_s
        self.state: NDArray[np.float64] = np.array(
            [cfg.north_m, cfg.east_m, cfg.speed_mps, cfg.heading_rad], dtype=float)
        self.cmd: NDArray[np.float64] = np.array([cfg.speed_mps, cfg.heading_rad], dtype=float)
        self.mode = HOLD
        self.armed = True
        self.k = 0  # physics steps done; plant time = k * h_s
        self.turn_rate_rps = 0.0
        self.last_setpoint_s = 0.0
        self.setpoint_stamp_ms: int | None = None  # time_boot_ms of the last setpoint applied
        self._delayed: list[tuple[float, NDArray[np.float64]]] = []  # (apply at s, command)
        # FAILSAFE's loiter: centre north/east (m), radius (m), speed (m/s); its sense
        self.loiter: tuple[float, float, float, float] | None = None
        self.loiter_direction = 1
        self.params = ParamTable(cfg.vehicle, cfg.sysid, cfg.physics_dt_s, cfg.fs_timeout_s,
                                 cfg.fs_loiter_direction)
        self.streams = [StreamSchedule(cfg.physics_dt_s, cfg.stream_phase_s)
                        for _ in range(cfg.n_links)]
        self.mission = MissionStore(
            None if cfg.scenario is None else FormationCheck(cfg.scenario, cfg.sysid),
            lambda text: self.say(M.MAV_SEVERITY_WARNING, text))
        self.counters = Counters()
        self._announce: list[mavlink.MAVLink_message] = []
        self._said: dict[str, float] = {}
        self._masks_reported: set[int] = set()
        self._commands: dict[int, Callable[[Sequence[float], int, float],
                                           int | tuple[int, list[mavlink.MAVLink_message]]]] = {
            M.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            M.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            M.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_capabilities,
            M.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_interval,
            M.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_interval,
            M.MAV_CMD_GUIDED_CHANGE_SPEED: self._cmd_guided_speed,
            M.MAV_CMD_GUIDED_CHANGE_HEADING: self._cmd_guided_heading,
            M.MAV_CMD_DO_CHANGE_SPEED: self._cmd_change_speed,
            M.MAV_CMD_GET_HOME_POSITION: self._cmd_home,
            CMD_COUNTERS: self._cmd_counters,
            CMD_FORMATION_MISSION: self._cmd_formation_mission,
        }

    # ------------------------------------------------------------------ time and physics

    @property
    def t_s(self) -> float:
        return self.k * self.h_s

    def steps_due(self, t_s: float) -> int:
        return max(0, math.floor(t_s / self.h_s + EPS) - self.k)

    def begin_step(self) -> NDArray[np.float64]:
        """Checks the failsafe at the start of a step and returns the command for it.

        FAILSAFE loiters (PX4's Hold on a fixed-wing) about the point where the setpoints
        stopped, in the sense FS_LOIT_DIR says, at the speed flown then, with radius
        `loiter_radius_m` (1.5 x the tightest turn at that speed, at least FS_LOIT_RAD); the
        heading command comes from `formation_core.vehicle.loiter_heading` at every physics
        step.
        """
        timeout = self.params.fs_timeout_s
        if (self.mode == GUIDED and timeout > 0
                and self.t_s - self.last_setpoint_s >= timeout - EPS):
            self.mode = FAILSAFE
            speed = float(self.state[SPEED])
            radius = loiter_radius_m(self.params.vehicle, speed, self.params.fs_loiter_radius_m)
            self.loiter = (float(self.state[0]), float(self.state[1]), radius, speed)
            # FS_LOIT_DIR's sense unless the other keeps it out of the no-fly zones longer
            self.loiter_direction = loiter_direction_clear_of(
                self.state, (self.loiter[0], self.loiter[1]), radius, speed,
                self.params.vehicle, np.array(self.cfg.fence_circles).reshape(-1, 3),
                self.params.fs_loiter_direction)
            self.counters.failsafe += 1
            sense = "cw" if self.loiter_direction > 0 else "ccw"
            self._say(M.MAV_SEVERITY_CRITICAL,
                      f"FAILSAFE: no setpoint for {timeout:g}s, loiter r={radius:.0f}m {sense}")
        while self._delayed and self._delayed[0][0] <= self.t_s + EPS:
            self.cmd = self._delayed.pop(0)[1]  # a delayed setpoint's time has come
        if self.mode == FAILSAFE and self.loiter is not None:
            cn, ce, radius, speed = self.loiter
            self.cmd = np.array([speed, loiter_heading(
                float(self.state[0]), float(self.state[1]), cn, ce, radius,
                float(self.state[HEADING]),
                loiter_lead_rad(self.params.vehicle, speed, radius), self.loiter_direction)])
        return self.cmd

    @property
    def plant_params(self) -> VehicleParams:
        """The limits the plant flies with: in FAILSAFE's loiter without the heading bounds."""
        vp = self.params.vehicle
        return loiter_params(vp) if self.mode == FAILSAFE else vp

    def end_step(self, new_state: NDArray[np.float64]) -> None:
        self.turn_rate_rps = turn_rate_rps(float(self.state[HEADING]), float(new_state[HEADING]),
                                           self.h_s)
        self.state = np.array(new_state, dtype=float)
        self.k += 1

    def advance_to(self, t_s: float) -> None:
        advance_fleet([self], t_s)

    # ------------------------------------------------------------------ outputs

    def snapshot(self) -> Snapshot:
        vp = self.params.vehicle
        return Snapshot(
            t_s=self.t_s, north_m=float(self.state[0]), east_m=float(self.state[1]),
            speed_mps=float(self.state[2]), heading_rad=float(self.state[3]),
            turn_rate_rps=self.turn_rate_rps, speed_cmd_mps=float(self.cmd[0]),
            heading_cmd_rad=float(self.cmd[1]), lat0_deg=self.cfg.lat0_deg,
            lon0_deg=self.cfg.lon0_deg, alt_m=self.cfg.alt_m, home_north_m=self.cfg.north_m,
            home_east_m=self.cfg.east_m, v_min_mps=vp.v_min_mps, v_max_mps=vp.v_max_mps,
            mode=AUTO if self.mode == GUIDED and self.mission.flying else self.mode,
            armed=self.armed, errors_comm=self.counters.rx_errors,
        )

    def due_ids(self, link: int, t_s: float, fast: bool | None = None) -> list[int]:
        return self.streams[link].due(t_s, fast)

    def next_due_s(self) -> float:
        return min(s.next_due_s() for s in self.streams)

    @property
    def has_announcements(self) -> bool:
        return bool(self._announce)

    def take_announcements(self) -> list[mavlink.MAVLink_message]:
        """Messages for every link (STATUSTEXT, PARAM_VALUE after a set), oldest first."""
        out, self._announce = self._announce, []
        return out

    def say(self, severity: int, text: str) -> None:
        self._announce.append(msgs.statustext(severity, text))

    def _say(self, severity: int, text: str, key: str | None = None) -> None:
        """STATUSTEXT; with a `key`, at most once per SAY_INTERVAL_S per key."""
        if key is not None:
            last = self._said.get(key)
            if last is not None and self.t_s - last < SAY_INTERVAL_S:
                return
            self._said[key] = self.t_s
        self.say(severity, text)

    def counter_lines(self) -> list[str]:
        """Non-zero counters packed into STATUSTEXT-sized lines (<= 50 chars)."""
        items = [f"{f.name}={getattr(self.counters, f.name)}" for f in fields(Counters)
                 if getattr(self.counters, f.name)]
        lines, cur = [], "cnt"
        for it in items:
            if len(cur) + 1 + len(it) > 50:
                lines.append(cur)
                cur = "cnt"
            cur += " " + it
        lines.append(cur)
        return lines

    # ------------------------------------------------------------------ input

    def handle(self, msg: mavlink.MAVLink_message, link: int, t_s: float,
               ) -> list[mavlink.MAVLink_message]:  # the ids it answers: HANDLED_IDS
        """Replies (for the sender) to one message addressed to this vehicle."""
        mid = msg.get_msgId()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        c = self.counters
        c.handled += 1
        if mid in (M.MAVLINK_MSG_ID_COMMAND_LONG, M.MAVLINK_MSG_ID_COMMAND_INT):
            return self._on_command(msg, src, link, t_s)
        if mid == M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            self._on_position_target(msg, LOCAL_FRAMES, t_s)
            return []
        if mid == M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT:
            self._on_position_target(msg, GLOBAL_FRAMES, t_s)
            return []
        if mid == M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            return [self._param_value(i) for i in range(len(self.params))]
        if mid == M.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            return self._on_param_read(msg)
        if mid == M.MAVLINK_MSG_ID_PARAM_SET:
            self._on_param_set(msg)
            return []
        if mid in MISSION_MSG_IDS:
            return self.mission.handle(msg, src, t_s)
        if mid == M.MAVLINK_MSG_ID_TIMESYNC:
            if msg.tc1 == 0:
                return [M.MAVLink_timesync_message(tc1=round(t_s * 1e9), ts1=msg.ts1)]
            return []
        if mid == M.MAVLINK_MSG_ID_SET_MODE:
            result = self._set_mode(msg.base_mode, msg.custom_mode)
            return [self._ack(M.MAVLINK_MSG_ID_SET_MODE, result, src)]
        if mid == M.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL:
            nak = ftp_nak(msg, src)
            return [] if nak is None else [nak]
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
            return []
        c.handled -= 1
        c.unhandled += 1
        return []

    # ------------------------------------------------------------------ setpoints

    def _on_position_target(self, msg: mavlink.MAVLink_message, frames: frozenset[int],
                            t_s: float) -> None:
        c = self.counters
        mask = int(msg.type_mask)
        if mask not in (MASK_VEL_YAW, MASK_VEL):
            c.sp_ignored_mask += 1
            if mask not in self._masks_reported and len(self._masks_reported) < 16:
                self._masks_reported.add(mask)  # once per mask value
                self.say(M.MAV_SEVERITY_WARNING, f"setpoint type_mask {mask} ignored "
                         "(use 2503/3527)")
            return
        if msg.coordinate_frame not in frames:
            c.sp_ignored_frame += 1
            self._say(M.MAV_SEVERITY_WARNING,
                      f"setpoint frame {msg.coordinate_frame} ignored (NED only)", key="frame")
            return
        vx, vy, yaw = msg.vx, msg.vy, msg.yaw
        if not _finite(vx, vy) or (mask == MASK_VEL_YAW and not _finite(yaw)):
            c.sp_bad_value += 1
            self._say(M.MAV_SEVERITY_WARNING, "setpoint with non-finite values ignored",
                      key="nan")
            return
        speed = math.hypot(vx, vy)
        if mask == MASK_VEL_YAW:
            heading: float | None = yaw
        else:
            heading = math.atan2(vy, vx) if speed > 1e-6 else None
        delay = self.cfg.compute_delay_s
        at = None if delay <= 0 else max(t_s, msg.time_boot_ms / 1000.0 + delay)
        if self._apply_setpoint(speed, heading, t_s, at) is not None:
            # lockstep: the step a setpoint was computed for, as its sender stamped it
            self.setpoint_stamp_ms = int(msg.time_boot_ms)

    def _apply_setpoint(self, speed: float | None, heading: float | None, t_s: float,
                        at_s: float | None = None) -> bool | None:
        """Clamp and apply a speed and/or heading command (from the physics step that starts
        at or after `at_s`, if given: the simulated compute delay).

        None if refused (not GUIDED/FAILSAFE or disarmed), else whether anything was clamped.
        """
        c = self.counters
        if not self.armed or self.mode == HOLD:
            c.sp_not_guided += 1
            self._say(M.MAV_SEVERITY_WARNING, "setpoint ignored: not in GUIDED", key="mode")
            return None
        vp = self.params.vehicle
        clamped = False
        new = self.cmd.copy()
        if speed is not None:
            v = min(max(speed, vp.v_min_mps), vp.v_max_mps)
            if abs(v - speed) > SPEED_WIRE_TOL_MPS:
                clamped = True
                self._say(M.MAV_SEVERITY_WARNING, f"speed {speed:.1f} clamped to {v:.1f} m/s",
                          key="clamp_v")
            new[0] = v
        if heading is not None:
            chi = float(wrap(heading))
            chi_c = float(clamp_heading(chi, vp.heading_min_rad, vp.heading_max_rad))
            if abs(float(wrap(chi_c - chi))) > HEADING_WIRE_TOL_RAD:
                clamped = True
                self._say(M.MAV_SEVERITY_WARNING,
                          f"heading {math.degrees(chi):.1f} clamped to "
                          f"{math.degrees(chi_c):.1f} deg", key="clamp_hdg")
            new[1] = chi_c
        if at_s is None:
            self.cmd = new
        else:
            self._delayed.append((at_s, new))
        c.sp_accepted += 1
        c.sp_clamped += clamped
        self.last_setpoint_s = t_s
        if self.mode == FAILSAFE:
            self.mode = GUIDED
            self.loiter = None
            self._say(M.MAV_SEVERITY_NOTICE, "setpoints resumed: GUIDED")
        return clamped

    # ------------------------------------------------------------------ modes

    def _set_mode(self, base_mode: float, custom_mode: float) -> int:
        if not _finite(base_mode, custom_mode):
            return M.MAV_RESULT_DENIED
        if not int(base_mode) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._say(M.MAV_SEVERITY_WARNING, "mode change needs CUSTOM_MODE_ENABLED",
                      key="mode_cmd")
            return M.MAV_RESULT_DENIED
        mode = int(custom_mode)
        if mode == GUIDED:
            if not self.armed:
                self._say(M.MAV_SEVERITY_WARNING, "GUIDED refused: disarmed", key="mode_cmd")
                return M.MAV_RESULT_DENIED
            if self.mode != GUIDED:
                self._say(M.MAV_SEVERITY_INFO, "mode GUIDED")
            self.mode = GUIDED
            self.last_setpoint_s = self.t_s  # the failsafe clock starts at entry
            return M.MAV_RESULT_ACCEPTED
        if mode == HOLD:
            self._hold("mode HOLD")
            return M.MAV_RESULT_ACCEPTED
        self._say(M.MAV_SEVERITY_WARNING, f"mode {mode} cannot be commanded", key="mode_cmd")
        return M.MAV_RESULT_DENIED

    def _hold(self, why: str) -> None:
        if self.mode != HOLD:
            self._say(M.MAV_SEVERITY_INFO, why)
        self.mode = HOLD
        self.cmd = np.array([self.state[SPEED], self.state[HEADING]])

    # ------------------------------------------------------------------ commands

    def _ack(self, command: int, result: int, src: tuple[int, int],
             ) -> mavlink.MAVLink_command_ack_message:
        return M.MAVLink_command_ack_message(command=command, result=result, progress=0,
                                             result_param2=0, target_system=src[0],
                                             target_component=src[1])

    def _on_command(self, msg: mavlink.MAVLink_message, src: tuple[int, int], link: int,
                    t_s: float) -> list[mavlink.MAVLink_message]:
        c = self.counters
        c.commands += 1
        cmd = int(msg.command)
        if msg.get_msgId() == M.MAVLINK_MSG_ID_COMMAND_INT:
            params: list[float] = [msg.param1, msg.param2, msg.param3, msg.param4,
                                   float(msg.x), float(msg.y), msg.z]
        else:
            params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                      msg.param7]
        handler = self._commands.get(cmd)
        if handler is None:
            c.cmd_unsupported += 1
            return [self._ack(cmd, M.MAV_RESULT_UNSUPPORTED, src)]
        out = handler(params, link, t_s)
        result, extra = (out, []) if isinstance(out, int) else out
        if result == M.MAV_RESULT_DENIED:
            c.cmd_denied += 1
        return [self._ack(cmd, result, src), *extra]

    def _cmd_formation_mission(self, p: Sequence[float], link: int, t_s: float) -> int:
        if link != API_LINK:  # the agent's word only
            return M.MAV_RESULT_DENIED
        self._announce += self.mission.progress(list(p))
        return M.MAV_RESULT_ACCEPTED

    def _cmd_set_mode(self, p: Sequence[float], link: int, t_s: float) -> int:
        return self._set_mode(p[0], p[1])

    def _cmd_arm(self, p: Sequence[float], link: int, t_s: float) -> int:
        if not _finite(p[0], p[1]):
            return M.MAV_RESULT_DENIED
        if round(p[0]) == 1:
            if not self.armed:
                self._say(M.MAV_SEVERITY_INFO, "armed")
            self.armed = True
            return M.MAV_RESULT_ACCEPTED
        if round(p[0]) != 0:
            return M.MAV_RESULT_DENIED
        if round(p[1]) == FORCE_DISARM:
            self._hold("mode HOLD")
            if self.armed:
                self._say(M.MAV_SEVERITY_CRITICAL, "forced disarm: holding, setpoints refused")
            self.armed = False
            return M.MAV_RESULT_ACCEPTED
        self._say(M.MAV_SEVERITY_WARNING, "disarm refused: in the air (force: 21196)",
                  key="disarm")
        return M.MAV_RESULT_DENIED

    def build(self, msgid: int, snap: Snapshot | None = None) -> mavlink.MAVLink_message:
        """A streamed message (or AUTOPILOT_VERSION) built from `snap` (default: now)."""
        if msgid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return msgs.autopilot_version(self.sysid)
        return msgs.telemetry(msgid, snap or self.snapshot())

    def _cmd_request_message(self, p: Sequence[float], link: int, t_s: float,
                             ) -> int | tuple[int, list[mavlink.MAVLink_message]]:
        if not _finite(p[0], p[1]):
            return M.MAV_RESULT_DENIED
        mid = int(p[0])
        if mid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION or mid in msgs.STREAM_IDS:
            return M.MAV_RESULT_ACCEPTED, [self.build(mid)]
        if mid == M.MAVLINK_MSG_ID_PARAM_VALUE and 0 <= int(p[1]) < len(self.params):
            return M.MAV_RESULT_ACCEPTED, [self._param_value(int(p[1]))]
        if mid == M.MAVLINK_MSG_ID_MESSAGE_INTERVAL:
            return self._cmd_get_interval([p[1]], link, t_s)
        return M.MAV_RESULT_DENIED

    def _cmd_capabilities(self, p: Sequence[float], link: int, t_s: float,
                          ) -> tuple[int, list[mavlink.MAVLink_message]]:
        return M.MAV_RESULT_ACCEPTED, [self.build(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)]

    def _cmd_set_interval(self, p: Sequence[float], link: int, t_s: float) -> int:
        if not _finite(p[0], p[1]):
            return M.MAV_RESULT_DENIED
        why = self.streams[link].set_interval(int(p[0]), p[1], t_s)
        if why is not None:
            self._say(M.MAV_SEVERITY_WARNING, f"interval refused: {why}", key="interval")
            return M.MAV_RESULT_DENIED
        return M.MAV_RESULT_ACCEPTED

    def _cmd_get_interval(self, p: Sequence[float], link: int, t_s: float,
                          ) -> int | tuple[int, list[mavlink.MAVLink_message]]:
        if not _finite(p[0]):
            return M.MAV_RESULT_DENIED
        mid = int(p[0])
        try:
            interval = self.streams[link].interval_s(mid)
        except KeyError:
            return M.MAV_RESULT_ACCEPTED, [M.MAVLink_message_interval_message(mid, 0)]
        us = -1 if interval is None else round(interval * 1e6)
        return M.MAV_RESULT_ACCEPTED, [M.MAVLink_message_interval_message(mid, us)]

    def _guided_command(self, speed: float | None, heading: float | None, t_s: float) -> int:
        if not self.armed or self.mode == HOLD:
            self.counters.sp_not_guided += 1
            self._say(M.MAV_SEVERITY_WARNING, "command refused: not in GUIDED", key="mode")
            return M.MAV_RESULT_DENIED
        self._apply_setpoint(speed, heading, t_s)
        return M.MAV_RESULT_ACCEPTED

    def _cmd_guided_speed(self, p: Sequence[float], link: int, t_s: float) -> int:
        if not _finite(p[1]):
            self.counters.sp_bad_value += 1
            return M.MAV_RESULT_DENIED
        return self._guided_command(p[1], None, t_s)

    def _cmd_guided_heading(self, p: Sequence[float], link: int, t_s: float) -> int:
        if not _finite(p[0], p[1]) or round(p[0]) not in (
                M.HEADING_TYPE_COURSE_OVER_GROUND, M.HEADING_TYPE_HEADING):
            self.counters.sp_bad_value += 1
            return M.MAV_RESULT_DENIED
        return self._guided_command(None, math.radians(p[1]), t_s)

    def _cmd_change_speed(self, p: Sequence[float], link: int, t_s: float) -> int:
        speed = p[1]
        if not _finite(speed):
            self.counters.sp_bad_value += 1
            return M.MAV_RESULT_DENIED
        if speed < 0:  # -1 / -2: no change
            return M.MAV_RESULT_ACCEPTED
        if self.armed and self.mode == HOLD:  # changes the held speed
            vp = self.params.vehicle
            v = min(max(speed, vp.v_min_mps), vp.v_max_mps)
            if abs(v - speed) > SPEED_WIRE_TOL_MPS:
                self.counters.sp_clamped += 1
                self._say(M.MAV_SEVERITY_WARNING, f"speed {speed:.1f} clamped to {v:.1f} m/s",
                          key="clamp_v")
            self.cmd[0] = v
            return M.MAV_RESULT_ACCEPTED
        return self._guided_command(speed, None, t_s)

    def _cmd_home(self, p: Sequence[float], link: int, t_s: float,
                  ) -> tuple[int, list[mavlink.MAVLink_message]]:
        return M.MAV_RESULT_ACCEPTED, [self.build(M.MAVLINK_MSG_ID_HOME_POSITION)]

    def _cmd_counters(self, p: Sequence[float], link: int, t_s: float) -> int:
        for line in self.counter_lines():
            self.say(M.MAV_SEVERITY_INFO, line)
        return M.MAV_RESULT_ACCEPTED

    # ------------------------------------------------------------------ parameters

    def _param_value(self, index: int) -> mavlink.MAVLink_param_value_message:
        spec, value = self.params.get(index)
        return M.MAVLink_param_value_message(
            param_id=spec.name.encode("ascii"), param_value=float(value),
            param_type=spec.ptype, param_count=len(self.params), param_index=index,
        )

    def _on_param_read(self, msg: mavlink.MAVLink_message) -> list[mavlink.MAVLink_message]:
        index = int(msg.param_index)
        if index < 0:
            found = self.params.index(param_name(msg.param_id))
            index = -1 if found is None else found
        if not 0 <= index < len(self.params):
            self.counters.param_unknown += 1
            return []
        return [self._param_value(index)]

    def _on_param_set(self, msg: mavlink.MAVLink_message) -> None:
        name = param_name(msg.param_id)
        index = self.params.index(name)
        if index is None:
            self.counters.param_unknown += 1
            self._say(M.MAV_SEVERITY_WARNING, f"unknown parameter {name[:16]}", key="punk")
            return
        why = self.params.set(name, float(msg.param_value))
        if why is None:
            self.counters.param_set += 1
        else:
            self.counters.param_rejected += 1
            self._say(M.MAV_SEVERITY_WARNING, why, key=f"param_{index}")
        self._announce.append(self._param_value(index))


def advance_fleet(autopilots: Iterable[Autopilot], t_s: float) -> None:
    """Integrate every autopilot's plant up to `t_s` in fixed steps.

    Vehicles on the same step with the same VehicleParams are advanced by one vectorised
    `plant_step` call, so hosting many vehicles costs little more than one.
    """
    aps = list(autopilots)
    while True:
        groups: dict[tuple[int, float, VehicleParams], list[Autopilot]] = defaultdict(list)
        for a in aps:
            if a.steps_due(t_s) > 0:
                groups[(a.k, a.h_s, a.plant_params)].append(a)
        if not groups:
            return
        for (_, h_s, vp), members in groups.items():
            if len(members) == 1:
                a = members[0]
                a.end_step(plant_step(a.state, a.begin_step(), vp, h_s))
                continue
            cmds = np.array([a.begin_step() for a in members])
            states = np.array([a.state for a in members])
            new = plant_step(states, cmds, vp, h_s)
            for a, s in zip(members, new, strict=True):
                a.end_step(s)
