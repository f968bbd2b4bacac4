"""The live-view model of the ground station: decoded messages + time in, rows out. Pure.

No sockets and no clock: every call takes `now_s` (a monotonic wall-clock second, the same
clock the link-state ages are measured in, as in QGroundControl). A UAV appears when a
HEARTBEAT from its vehicle (compid 1) or its agent (compid 191) arrives; data that arrive
before are kept.

What each column comes from (docs/WIRE.md; every message is read through `gcs.decode`,
as the tlog replay reads it):

- FSM state: the agent's HEARTBEAT `custom_mode`, NAMED_VALUE_INT ``FSM``, or the ``to``
  state of its last ``FSM Sa>Sb Ik t=..`` STATUSTEXT, whichever came last.
- role: NAMED_VALUE_INT ``ROLE`` (bit k = the k-th radar, EWRs first, then ADRs);
  slot: ``SLOT``.
- position: GLOBAL_POSITION_INT through `geodetic_to_ned` about the scenario's origin; with
  no scenario, LOCAL_POSITION_NED (or GLOBAL_POSITION_INT about the vehicle's HOME_POSITION
  or, failing that, the first fix heard).
- speed / heading: GLOBAL_POSITION_INT (vx, vy, hdg), LOCAL_POSITION_NED, VFR_HUD, ATTITUDE.
- setpoint: the agent's ``VCMD`` / ``HDGCMD`` while fresh, else the vehicle's
  POSITION_TARGET_LOCAL_NED (speed = |v|, heading = yaw, or the course of v when yaw is
  ignored by its type_mask).
- link state: age of the last HEARTBEAT; OK, STALE after 1.5 s, LOST after 3.5 s.
- plan / heard: the agent's DEBUG_FLOAT_ARRAY ``PLAN`` (its published plan, N + 1
  north/east points) and ``HEARD`` (the UAVs whose plans it held that step), for the map.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from formation_core.geometry import geodetic_to_ned, is_connected, pairwise_distances
from formation_core.limits import MAX_UAV_ID
from formation_core.plan import STATE_NAMES
from formation_core.record import Transition
from formation_core.scenario import Scenario
from gcs.decode import (
    AGENT_COMPID,
    Attitude,
    CommandAck,
    FloatArray,
    GlobalPosition,
    Heartbeat,
    HomePosition,
    Hud,
    LocalPosition,
    NamedFloat,
    NamedInt,
    StatusText,
    VehicleTarget,
    decode,
)
from gcs.series import Series
from wire.mavlink import MAV_CMD_FORMATION
from wire.telemetry import HEARD_ARRAY, PLAN_ARRAY, ArrayAssembler, heard_ids, plan_points

STALE_S = 1.5
LOST_S = 3.5
SETPOINT_FRESH_S = 3.0  # an agent command older than this yields to the vehicle's target


SEVERITY_NAMES = {
    0: "EMERG", 1: "ALERT", 2: "CRIT", 3: "ERROR", 4: "WARN", 5: "NOTICE", 6: "INFO", 7: "DEBUG",
}
RESULT_NAMES = {
    0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
    5: "IN_PROGRESS", 6: "CANCELLED",
}


def link_state(age_s: float | None, stale_s: float = STALE_S, lost_s: float = LOST_S) -> str:
    if age_s is None:
        return "NONE"
    if age_s > lost_s:
        return "LOST"
    if age_s > stale_s:
        return "STALE"
    return "OK"


@dataclass(frozen=True)
class ModelEvent:
    """Something worth a log line: discovery, transition, STATUSTEXT, ACK, link change."""

    kind: str  # "vehicle" | "agent" | "transition" | "statustext" | "ack" | "link" | "alarm"
    uav: int
    text: str


@dataclass(frozen=True)
class StatusLine:
    t_s: float  # model time it arrived
    sysid: int
    compid: int
    severity: int
    text: str


@dataclass(frozen=True)
class AckRecord:
    t_s: float
    sysid: int
    compid: int
    result: int

    @property
    def result_name(self) -> str:
        return RESULT_NAMES.get(self.result, str(self.result))


@dataclass
class _Uav:
    """Mutable per-UAV state inside the model."""

    id: int
    vehicle_hb_s: float | None = None
    agent_hb_s: float | None = None
    vehicle_mode: int | None = None
    vehicle_status: int | None = None
    fsm: int | None = None
    role: int | None = None
    slot: int | None = None
    epoch: int | None = None
    members: int | None = None
    north_m: float | None = None
    east_m: float | None = None
    pos_from_global: bool = False
    speed_mps: float | None = None
    heading_rad: float | None = None
    agent_speed_cmd: float | None = None
    agent_heading_cmd: float | None = None
    agent_cmd_s: float | None = None
    target_speed: float | None = None
    target_heading: float | None = None
    solve_ms: float | None = None
    sim_time_s: float | None = None
    home: tuple[float, float] | None = None  # lat, lon of HOME_POSITION
    values: dict[str, float] = field(default_factory=dict)
    plan: tuple[tuple[float, float], ...] = ()  # (north_m, east_m), step 0 first
    heard: tuple[int, ...] = ()
    arrays: dict[str, ArrayAssembler] = field(default_factory=dict)


@dataclass(frozen=True)
class UavRow:
    """One line of the live view."""

    id: int
    fsm_state: int | None
    role: int | None
    role_text: str
    slot: int | None
    north_m: float | None
    east_m: float | None
    speed_mps: float | None
    heading_deg: float | None
    setpoint_speed_mps: float | None
    setpoint_heading_deg: float | None
    setpoint_source: str  # "agent" | "vehicle" | ""
    heartbeat_age_s: float | None
    link: str  # vehicle link: OK | STALE | LOST | NONE
    agent_link: str  # agent link: OK | STALE | LOST | NONE
    vehicle_mode: int | None
    sim_time_s: float | None

    @property
    def fsm_name(self) -> str:
        return STATE_NAMES.get(self.fsm_state, "?") if self.fsm_state is not None else "-"


@dataclass(frozen=True)
class FormationSummary:
    n: int  # UAVs with a position and a link that is not LOST
    min_separation_m: float | None
    min_pair: tuple[int, int] | None
    max_pair_distance_m: float | None
    max_pair: tuple[int, int] | None
    connected: bool | None  # link graph d_ij <= d_com; None without d_com
    d_safe_m: float | None
    d_com_m: float | None
    comm: str | None
    alarms: tuple[str, ...]

    @property
    def separation_alarm(self) -> bool:
        return any(a.startswith("SEPARATION") for a in self.alarms)

    @property
    def comm_alarm(self) -> bool:
        return any(a.startswith("COMM") for a in self.alarms)


class GcsModel:
    """Per-UAV rows, formation-wide numbers and recent texts, fed by decoded messages."""

    def __init__(
        self,
        scenario: Scenario | None = None,
        *,
        own_sysid: int = 255,
        stale_s: float = STALE_S,
        lost_s: float = LOST_S,
        max_statustexts: int = 12,
        d_safe_m: float | None = None,
        d_com_m: float | None = None,
        comm: str | None = None,
    ) -> None:
        self.scenario = scenario
        self.own_sysid = own_sysid
        self.stale_s = stale_s
        self.lost_s = lost_s
        self._origin: tuple[float, float] | None = (
            (scenario.origin.lat_deg, scenario.origin.lon_deg) if scenario else None
        )
        f = scenario.formation if scenario else None
        self.d_safe_m = d_safe_m if d_safe_m is not None else (f.d_safe_m if f else None)
        self.d_com_m = d_com_m if d_com_m is not None else (f.d_com_m if f else None)
        self.comm = comm if comm is not None else (f.comm if f else None)
        self.radar_names: list[str] = []
        if scenario:
            self.radar_names = [f"EWR{k + 1}" for k in range(len(scenario.ewr))] + [
                f"ADR{k + 1}" for k in range(len(scenario.adr))
            ]
        self._uavs: dict[int, _Uav] = {}
        self._listed: set[int] = set(scenario.ids) if scenario else set()
        self.statustexts: deque[StatusLine] = deque(maxlen=max_statustexts)
        self.transitions: list[Transition] = []
        self.fsm_samples: dict[int, Series] = {}  # per UAV, on its simulated clock
        self.acks: deque[AckRecord] = deque(maxlen=50)
        self.other_gcs: dict[tuple[int, int], float] = {}
        self.messages = 0
        self._link_seen: dict[int, str] = {}
        self._alarms_seen: tuple[str, ...] = ()

    # ------------------------------------------------------------------ feeding
    def _uav(self, sysid: int) -> _Uav:
        u = self._uavs.get(sysid)
        if u is None:
            u = self._uavs[sysid] = _Uav(sysid)
        return u

    def feed(self, msg: mavlink2.MAVLink_message, now_s: float) -> list[ModelEvent]:
        """Apply one decoded message; returns the events worth a log line."""
        self.messages += 1
        d = decode(msg)
        s = d.sample
        if isinstance(s, Heartbeat) and (s.source == "gcs" or d.sysid == self.own_sysid):
            self.other_gcs[(d.sysid, d.compid)] = now_s
            return []
        if d.sysid == self.own_sysid or not 1 <= d.sysid <= MAX_UAV_ID or s is None:
            return []
        u = self._uav(d.sysid)
        if d.t_boot_s is not None:
            u.sim_time_s = d.t_boot_s
        return self._HANDLERS[type(s)](self, u, s, d.compid, now_s) or []

    def _on_heartbeat(self, u: _Uav, s: Heartbeat, compid: int, now_s: float
                      ) -> list[ModelEvent]:
        events: list[ModelEvent] = []
        if s.source == "agent":
            if u.agent_hb_s is None:
                events.append(ModelEvent("agent", u.id, f"UAV {u.id}: agent discovered"))
            u.agent_hb_s = now_s
            if s.fsm_state is not None:
                self._set_fsm(u, s.fsm_state, u.sim_time_s)
        elif s.source == "vehicle":
            if u.vehicle_hb_s is None:
                events.append(ModelEvent("vehicle", u.id, f"UAV {u.id}: vehicle discovered"))
            u.vehicle_hb_s = now_s
            u.vehicle_mode = s.custom_mode
            u.vehicle_status = s.system_status
        else:
            return []
        self._listed.add(u.id)
        return events

    def _set_fsm(self, u: _Uav, state: int, t_s: float | None) -> None:
        """The agent's FSM state now, and as a sample at simulated time `t_s` (the map's
        timeline holds them as the tlog replay does)."""
        u.fsm = state
        self.fsm_samples.setdefault(u.id, Series()).add(
            math.nan if t_s is None else t_s, state)

    def _set_position(self, u: _Uav, north: float, east: float, from_global: bool) -> None:
        u.north_m, u.east_m, u.pos_from_global = float(north), float(east), from_global

    def _on_global_position(self, u: _Uav, s: GlobalPosition, compid: int, now_s: float
                            ) -> None:
        origin = self._origin or u.home
        if origin is None:
            # no scenario and no HOME_POSITION: the first fix heard anchors the frame
            origin = self._origin = (s.lat_deg, s.lon_deg)
        scenario_frame = self._origin is not None and self.scenario is not None
        if scenario_frame or not (u.north_m is not None and not u.pos_from_global):
            n, e = geodetic_to_ned(origin[0], origin[1], s.lat_deg, s.lon_deg)
            self._set_position(u, float(n), float(e), True)
        u.speed_mps = s.speed_mps
        if s.heading_rad is not None:
            u.heading_rad = s.heading_rad

    def _on_local_position(self, u: _Uav, s: LocalPosition, compid: int, now_s: float) -> None:
        if not (self.scenario is not None and u.pos_from_global):
            self._set_position(u, s.north_m, s.east_m, False)
        if not u.pos_from_global:
            u.speed_mps = s.speed_mps

    def _on_home_position(self, u: _Uav, s: HomePosition, compid: int, now_s: float) -> None:
        u.home = (s.lat_deg, s.lon_deg)

    def _on_hud(self, u: _Uav, s: Hud, compid: int, now_s: float) -> None:
        u.speed_mps = s.groundspeed_mps
        u.heading_rad = s.heading_rad

    def _on_attitude(self, u: _Uav, s: Attitude, compid: int, now_s: float) -> None:
        u.heading_rad = s.yaw_rad % (2 * math.pi)

    def _on_vehicle_target(self, u: _Uav, s: VehicleTarget, compid: int, now_s: float) -> None:
        u.target_speed = s.speed_mps
        u.target_heading = s.heading_rad % (2 * math.pi)

    def _on_named_int(self, u: _Uav, s: NamedInt, compid: int, now_s: float) -> None:
        name, value = s.name, s.value
        if s.fsm_state is not None:
            self._set_fsm(u, s.fsm_state, u.sim_time_s)
        elif name == "ROLE":
            u.role = value
        elif name == "SLOT":
            u.slot = value
        elif name == "EPOCH":
            u.epoch = value
        elif name == "MEMBERS":
            u.members = value
        u.values[name] = float(value)

    def _on_named_float(self, u: _Uav, s: NamedFloat, compid: int, now_s: float) -> None:
        if s.name == "VCMD":
            u.agent_speed_cmd, u.agent_cmd_s = s.value_si, now_s
        elif s.name == "HDGCMD":
            u.agent_heading_cmd, u.agent_cmd_s = s.value_si, now_s
        elif s.name == "SOLVE_MS":
            u.solve_ms = s.value
        u.values[s.name] = s.value

    def _on_float_array(self, u: _Uav, s: FloatArray, compid: int, now_s: float) -> None:
        if compid != AGENT_COMPID or s.name not in (PLAN_ARRAY, HEARD_ARRAY):
            return
        flat = u.arrays.setdefault(s.name, ArrayAssembler()).add(
            s.time_usec, s.array_id, s.data)
        if flat is None:
            return
        if s.name == PLAN_ARRAY:
            u.plan = tuple(plan_points(flat))
        else:
            u.heard = tuple(heard_ids(flat))

    def _on_status_text(self, u: _Uav, s: StatusText, compid: int, now_s: float
                        ) -> list[ModelEvent]:
        self.statustexts.append(StatusLine(now_s, u.id, compid, s.severity, s.text))
        if s.fsm is None:
            return [ModelEvent("statustext", u.id, f"[{u.id}/{compid}] "
                               f"{SEVERITY_NAMES.get(s.severity, s.severity)} {s.text}")]
        f = s.fsm
        self.transitions.append(Transition(f.t_s, u.id, f.from_state, f.to_state, f.event))
        self._set_fsm(u, f.to_state, f.t_s)
        return [ModelEvent("transition", u.id, f"UAV {u.id}: {s.text}")]

    def _on_command_ack(self, u: _Uav, s: CommandAck, compid: int, now_s: float
                        ) -> list[ModelEvent]:
        if s.command != MAV_CMD_FORMATION:
            return []
        rec = AckRecord(now_s, u.id, compid, s.result)
        self.acks.append(rec)
        return [ModelEvent("ack", u.id, f"UAV {u.id}/{compid}: formation command "
                           f"{rec.result_name}")]

    _HANDLERS: ClassVar[dict[type, Any]] = {
        Heartbeat: _on_heartbeat, GlobalPosition: _on_global_position,
        LocalPosition: _on_local_position, HomePosition: _on_home_position, Hud: _on_hud,
        Attitude: _on_attitude, VehicleTarget: _on_vehicle_target, NamedInt: _on_named_int,
        NamedFloat: _on_named_float, FloatArray: _on_float_array,
        StatusText: _on_status_text, CommandAck: _on_command_ack,
    }

    # ------------------------------------------------------------------ reading
    def uav_ids(self) -> list[int]:
        return sorted(self._listed)

    def _role_text(self, role: int | None) -> str:
        if role is None:
            return "-"
        if role == 0:
            return "member"
        names = []
        for k in range(32):
            if role >> k & 1:
                names.append(self.radar_names[k] if k < len(self.radar_names) else f"r{k}")
        return "jam " + ",".join(names)

    def map_data(self, vid: int) -> tuple[tuple[tuple[float, float], ...], tuple[int, ...],
                                          dict[str, float]]:
        """A UAV's latest plan (north, east points), the UAVs it heard, its named values."""
        u = self._uavs.get(vid)
        return (u.plan, u.heard, dict(u.values)) if u else ((), (), {})

    def rows(self, now_s: float) -> list[UavRow]:
        out = []
        for vid in self.uav_ids():
            u = self._uavs.get(vid) or _Uav(vid)
            hb = u.vehicle_hb_s if u.vehicle_hb_s is not None else u.agent_hb_s
            age = None if hb is None else max(0.0, now_s - hb)
            agent_age = None if u.agent_hb_s is None else max(0.0, now_s - u.agent_hb_s)
            fresh = u.agent_cmd_s is not None and now_s - u.agent_cmd_s <= SETPOINT_FRESH_S
            if fresh and u.agent_speed_cmd is not None:
                sp_v, sp_h, src = u.agent_speed_cmd, u.agent_heading_cmd, "agent"
            elif u.target_speed is not None:
                sp_v, sp_h, src = u.target_speed, u.target_heading, "vehicle"
            else:
                sp_v, sp_h, src = None, None, ""
            out.append(UavRow(
                id=vid,
                fsm_state=u.fsm,
                role=u.role,
                role_text=self._role_text(u.role),
                slot=u.slot,
                north_m=u.north_m,
                east_m=u.east_m,
                speed_mps=u.speed_mps,
                heading_deg=None if u.heading_rad is None else math.degrees(u.heading_rad) % 360,
                setpoint_speed_mps=sp_v,
                setpoint_heading_deg=None if sp_h is None else math.degrees(sp_h) % 360,
                setpoint_source=src,
                heartbeat_age_s=age,
                link=link_state(age, self.stale_s, self.lost_s),
                agent_link=link_state(agent_age, self.stale_s, self.lost_s),
                vehicle_mode=u.vehicle_mode,
                sim_time_s=u.sim_time_s,
            ))
        return out

    def formation(self, now_s: float) -> FormationSummary:
        live = [r for r in self.rows(now_s)
                if r.north_m is not None and r.east_m is not None and r.link in ("OK", "STALE")]
        alarms: list[str] = []
        if len(live) < 2:
            return FormationSummary(len(live), None, None, None, None, None,
                                    self.d_safe_m, self.d_com_m, self.comm, ())
        ids = [r.id for r in live]
        d = pairwise_distances([r.north_m for r in live], [r.east_m for r in live])
        iu = np.triu_indices(len(live), 1)
        pair_d = d[iu]
        k_min, k_max = int(np.argmin(pair_d)), int(np.argmax(pair_d))
        min_pair = (ids[iu[0][k_min]], ids[iu[1][k_min]])
        max_pair = (ids[iu[0][k_max]], ids[iu[1][k_max]])
        d_min, d_max = float(pair_d[k_min]), float(pair_d[k_max])
        connected = None
        if self.d_safe_m is not None and d_min < self.d_safe_m:
            alarms.append(f"SEPARATION {d_min:.0f} m < d_safe {self.d_safe_m:.0f} m "
                          f"(UAV{min_pair[0]}-UAV{min_pair[1]})")
        if self.d_com_m is not None:
            connected = is_connected(d <= self.d_com_m)
            if self.comm == "all_pairs" and d_max > self.d_com_m:
                alarms.append(f"COMM {d_max:.0f} m > d_com {self.d_com_m:.0f} m "
                              f"(UAV{max_pair[0]}-UAV{max_pair[1]})")
            elif self.comm != "all_pairs" and not connected:
                alarms.append(f"COMM link graph disconnected at d_com {self.d_com_m:.0f} m")
        return FormationSummary(len(live), d_min, min_pair, d_max, max_pair, connected,
                                self.d_safe_m, self.d_com_m, self.comm, tuple(alarms))

    def tick(self, now_s: float) -> list[ModelEvent]:
        """Time-driven events: link state changes and alarm changes since the last tick."""
        events: list[ModelEvent] = []
        for r in self.rows(now_s):
            old = self._link_seen.get(r.id)
            if r.link != old and r.link != "NONE":
                if old is not None or r.link != "OK":
                    events.append(ModelEvent("link", r.id, f"UAV {r.id}: link {r.link}"))
                self._link_seen[r.id] = r.link
        alarms = self.formation(now_s).alarms
        kinds = tuple(a.split(" ", 1)[0] for a in alarms)
        if kinds != tuple(a.split(" ", 1)[0] for a in self._alarms_seen):
            text = "; ".join(alarms) if alarms else "alarms cleared"
            events.append(ModelEvent("alarm", 0, text))
        self._alarms_seen = alarms
        return events

    def snapshot(self, now_s: float) -> dict[str, Any]:
        """A JSON-ready picture of the model (what `gcs --snapshot FILE` writes)."""
        f = self.formation(now_s)
        return {
            "uavs": [
                {**r.__dict__, "fsm": r.fsm_name} for r in self.rows(now_s)
            ],
            "formation": {
                "n": f.n, "min_separation_m": f.min_separation_m,
                "min_pair": list(f.min_pair) if f.min_pair else None,
                "max_pair_distance_m": f.max_pair_distance_m,
                "max_pair": list(f.max_pair) if f.max_pair else None,
                "connected": f.connected, "d_safe_m": f.d_safe_m, "d_com_m": f.d_com_m,
                "comm": f.comm, "alarms": list(f.alarms),
            },
            "statustexts": [s.__dict__ for s in self.statustexts],
            "transitions": [t.__dict__ for t in self.transitions],
            "acks": [{**a.__dict__, "result_name": a.result_name} for a in self.acks],
            "other_gcs": [
                {"sysid": s, "compid": c, "age_s": now_s - t}
                for (s, c), t in self.other_gcs.items()
            ],
            "messages": self.messages,
        }
