"""Reading tlogs back: the records, and a :class:`RunRecord` rebuilt at the control rate.

The timeline is the vehicles' **simulated** time (`time_boot_ms`), not the tlog's wall
clock: a run at ``--speedup 10`` reads the same as one in real time. A message without a
time of its own (HEARTBEAT, COMMAND_ACK) takes the latest simulated time of its sysid; an
FSM STATUSTEXT carries its own ``t=``.

At each control time ``t_k = k * dt`` the latest sample at or before ``t_k`` is held
(sample-and-hold), per vehicle:

- state: GLOBAL_POSITION_INT (north/east about the scenario origin, speed |v|, heading
  `hdg`), or LOCAL_POSITION_NED for a vehicle that sends no GLOBAL_POSITION_INT;
- command: the agent's ``VCMD`` (m/s) / ``HDGCMD`` (deg) if it sends them, else the
  vehicle's POSITION_TARGET_LOCAL_NED;
- FSM state: NAMED_VALUE_INT ``FSM``, the agent HEARTBEAT's `custom_mode` and the ``to``
  state of FSM STATUSTEXTs; jammer roles: ``ROLE``;
- desired slot position: the agent's optional ``DES_N`` / ``DES_E`` (m), NaN otherwise;
- reference (virtual leader) north/east: the optional ``REF_N`` / ``REF_E`` (m) of the
  lowest-id agent that sends them at that time; no reference without them;
- `solve_ms`, `solve_cost`, `solve_violation`: every ``SOLVE_MS`` / ``COST`` / ``VIOL``.

Commands and desired positions older than `HOLD_STEPS` control steps count as absent
(NaN); a vehicle is alive at ``t_k`` while its last state sample is at most
``max(3.5 s, 3 dt)`` old.
"""

from __future__ import annotations

import math
import struct
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink2

from formation_core.errors import PayloadError
from formation_core.geometry import geodetic_to_ned
from formation_core.limits import MAX_UAV_ID
from formation_core.record import RunRecord, Transition
from formation_core.scenario import Scenario
from gcs.model import (
    AGENT_COMPID,
    POSITION_TARGET_YAW_IGNORE,
    UINT16_UNKNOWN,
    text_of,
)
from wire.mavlink import split_datagram
from wire.telemetry import named_value, parse_fsm_text

HOLD_STEPS = 2.5
LOST_S = 3.5
_TS = struct.Struct(">Q")


@dataclass
class TlogStats:
    records: int = 0
    bad: int = 0  # bytes skipped while resynchronising


def iter_tlog(path: str | Path, stats: TlogStats | None = None
              ) -> Iterator[tuple[float, mavlink2.MAVLink_message]]:
    """(wall-clock s, message) for every well-formed record; bad bytes skipped, counted."""
    data = Path(path).read_bytes()
    st = stats if stats is not None else TlogStats()
    mav = mavlink2.MAVLink(None)
    pos, n = 0, len(data)
    while pos + 8 + 8 <= n:
        marker = data[pos + 8]
        if marker == mavlink2.PROTOCOL_MARKER_V2:
            size = 12 + data[pos + 9] + (13 if data[pos + 10] & 0x01 else 0)
        elif marker == mavlink2.PROTOCOL_MARKER_V1:
            size = 8 + data[pos + 9]
        else:
            pos += 1
            st.bad += 1
            continue
        end = pos + 8 + size
        if end > n:
            st.bad += n - pos
            break
        frames = list(split_datagram(data[pos + 8:end], mav))
        msg = frames[0].msg if len(frames) == 1 else None
        if msg is None:  # bad CRC / length: resynchronise one byte on
            pos += 1
            st.bad += 1
            continue
        (t_us,) = _TS.unpack_from(data, pos)
        st.records += 1
        yield t_us * 1e-6, msg
        pos = end


# --------------------------------------------------------------------------- series


@dataclass
class _Series:
    """Time-stamped samples of one quantity, appended in any order."""

    t: list[float] = field(default_factory=list)
    v: list[tuple[float, ...]] = field(default_factory=list)

    def add(self, t_s: float, *values: float) -> None:
        if math.isfinite(t_s):
            self.t.append(t_s)
            self.v.append(tuple(float(x) for x in values))

    def hold(self, grid: NDArray[np.float64], width: int, max_age_s: float = math.inf
             ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(values (T, width), age of each held sample (T,)); NaN where absent or too old."""
        out = np.full((len(grid), width), np.nan)
        age = np.full(len(grid), np.inf)
        if not self.t:
            return out, age
        order = np.argsort(np.asarray(self.t), kind="stable")
        ts = np.asarray(self.t)[order]
        vs = np.asarray(self.v, dtype=float)[order]
        idx = np.searchsorted(ts, grid + 1e-9, side="right") - 1
        ok = idx >= 0
        age[ok] = grid[ok] - ts[idx[ok]]
        ok &= age <= max_age_s
        out[ok] = vs[idx[ok]]
        return out, age


@dataclass
class _Uav:
    glob: _Series = field(default_factory=_Series)  # north, east, speed, heading
    local: _Series = field(default_factory=_Series)
    agent_v: _Series = field(default_factory=_Series)
    agent_h: _Series = field(default_factory=_Series)
    target: _Series = field(default_factory=_Series)  # speed, heading
    fsm: _Series = field(default_factory=_Series)
    role: _Series = field(default_factory=_Series)
    des_n: _Series = field(default_factory=_Series)
    fcost: _Series = field(default_factory=_Series)
    des_e: _Series = field(default_factory=_Series)
    ref_n: _Series = field(default_factory=_Series)
    ref_e: _Series = field(default_factory=_Series)


def record_from_tlog(path: str | Path, scenario: Scenario, dt_s: float | None = None
                     ) -> RunRecord:
    """Rebuild the run's :class:`RunRecord` from a ground-station tlog (module docstring).

    Raises :class:`PayloadError` if the tlog holds no vehicle position.
    """
    dt = float(dt_s if dt_s is not None else scenario.dt_s)
    if not dt > 0:
        raise PayloadError(f"{path}: dt_s must be > 0 (got {dt})")
    lat0, lon0 = scenario.origin.lat_deg, scenario.origin.lon_deg
    uavs: dict[int, _Uav] = defaultdict(_Uav)
    sim_now: dict[int, float] = {}
    solve_ms: list[float] = []
    solve_cost: list[float] = []
    solve_viol: list[float] = []
    transitions: list[Transition] = []
    stats = TlogStats()
    for _, msg in iter_tlog(path, stats):
        sysid, compid = int(msg.get_srcSystem()), int(msg.get_srcComponent())
        if not 1 <= sysid <= MAX_UAV_ID:
            continue
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.type == mavlink2.MAV_TYPE_GCS:
            continue
        if hasattr(msg, "time_boot_ms"):
            sim_now[sysid] = msg.time_boot_ms / 1000.0
        t = sim_now.get(sysid, math.nan)
        u = uavs[sysid]
        if kind == "GLOBAL_POSITION_INT":
            n, e = geodetic_to_ned(lat0, lon0, msg.lat * 1e-7, msg.lon * 1e-7)
            if msg.hdg != UINT16_UNKNOWN:
                hdg = math.radians(msg.hdg / 100.0)
            else:
                hdg = math.atan2(msg.vy, msg.vx)
            u.glob.add(t, float(n), float(e), math.hypot(msg.vx, msg.vy) / 100.0, hdg)
        elif kind == "LOCAL_POSITION_NED":
            u.local.add(t, msg.x, msg.y, math.hypot(msg.vx, msg.vy), math.atan2(msg.vy, msg.vx))
        elif kind == "POSITION_TARGET_LOCAL_NED":
            if msg.type_mask & POSITION_TARGET_YAW_IGNORE:
                hdg = math.atan2(msg.vy, msg.vx)
            else:
                hdg = float(msg.yaw)
            u.target.add(t, math.hypot(msg.vx, msg.vy), hdg)
        elif kind == "NAMED_VALUE_FLOAT":
            name, value = named_value(msg)
            if name == "VCMD":
                u.agent_v.add(t, value)
            elif name == "HDGCMD":
                u.agent_h.add(t, math.radians(value))
            elif name == "DES_N":
                u.des_n.add(t, value)
            elif name == "DES_E":
                u.des_e.add(t, value)
            elif name == "FCOST":
                u.fcost.add(t, value)
            elif name == "REF_N":
                u.ref_n.add(t, value)
            elif name == "REF_E":
                u.ref_e.add(t, value)
            elif name == "SOLVE_MS":
                solve_ms.append(value)
            elif name == "COST":
                solve_cost.append(value)
            elif name == "VIOL":
                solve_viol.append(value)
        elif kind == "NAMED_VALUE_INT":
            name, value = named_value(msg)
            if name == "FSM" and 1 <= value <= 5:
                u.fsm.add(t, value)
            elif name == "ROLE":
                u.role.add(t, value)
        elif kind == "HEARTBEAT" and compid == AGENT_COMPID and 1 <= msg.custom_mode <= 5:
            u.fsm.add(t, msg.custom_mode)
        elif kind == "STATUSTEXT":
            parsed = parse_fsm_text(text_of(msg.text))
            if parsed is not None:
                a, b, ev, t_fsm = parsed
                transitions.append(Transition(t_fsm, sysid, a, b, ev))
                u.fsm.add(t_fsm, b)

    ids = sorted(v for v, u in uavs.items() if u.glob.t or u.local.t)
    if not ids:
        raise PayloadError(f"{path}: no vehicle position (GLOBAL_POSITION_INT or "
                           f"LOCAL_POSITION_NED) in {stats.records} records")
    pos_series = {v: (uavs[v].glob if uavs[v].glob.t else uavs[v].local) for v in ids}
    t_first = min(min(s.t) for s in pos_series.values())
    t_last = max(max(s.t) for s in pos_series.values())
    k0, k1 = math.ceil(t_first / dt - 1e-9), math.floor(t_last / dt + 1e-9)
    grid = np.arange(k0, k1 + 1, dtype=float) * dt
    T, n = len(grid), len(ids)
    hold_s = HOLD_STEPS * dt
    states = np.full((T, n, 4), np.nan)
    commands = np.full((T, n, 2), np.nan)
    desired = np.full((T, n, 4), np.nan)
    fsm_state = np.zeros((T, n), dtype=np.int64)
    alive = np.zeros((T, n), dtype=bool)
    n_radars = len(scenario.ewr) + len(scenario.adr)
    jammer = np.zeros((T, n_radars), dtype=np.int64)
    role_masks = np.zeros((T, n), dtype=np.int64)
    fcost = np.full((T, n), np.nan)
    for j, vid in enumerate(ids):
        u = uavs[vid]
        st, age = pos_series[vid].hold(grid, 4)
        live = age <= max(LOST_S, 3 * dt)
        states[live, j] = st[live]
        alive[:, j] = live
        if u.agent_v.t:
            v, _ = u.agent_v.hold(grid, 1, hold_s)
            h, _ = u.agent_h.hold(grid, 1, hold_s)
            commands[:, j, 0], commands[:, j, 1] = v[:, 0], h[:, 0]
        else:
            c, _ = u.target.hold(grid, 2, hold_s)
            commands[:, j] = c
        dn, _ = u.des_n.hold(grid, 1, hold_s)
        de, _ = u.des_e.hold(grid, 1, hold_s)
        desired[:, j, 0], desired[:, j, 1] = dn[:, 0], de[:, 0]
        if u.fcost.t:
            fc, _ = u.fcost.hold(grid, 1, hold_s)
            fcost[:, j] = fc[:, 0]
        f, _ = u.fsm.hold(grid, 1)
        fsm_state[:, j] = np.where(np.isfinite(f[:, 0]), f[:, 0], 0).astype(np.int64)
        r, _ = u.role.hold(grid, 1)
        role_masks[:, j] = np.where(np.isfinite(r[:, 0]), r[:, 0], 0).astype(np.int64)
    reference = None
    for vid in ids:  # the lowest id whose agent reports the virtual leader, at each time
        u = uavs[vid]
        if not u.ref_n.t:
            continue
        rn, _ = u.ref_n.hold(grid, 1, hold_s)
        re_, _ = u.ref_e.hold(grid, 1, hold_s)
        if reference is None:
            reference = np.full((T, 4), np.nan)
        fill = np.isnan(reference[:, 0]) & np.isfinite(rn[:, 0]) & np.isfinite(re_[:, 0])
        reference[fill, 0], reference[fill, 1] = rn[fill, 0], re_[fill, 0]
    for k in range(n_radars):  # lowest id claiming radar k (ids are sorted)
        claims = ((role_masks >> k) & 1).astype(bool) & alive
        first = np.argmax(claims, axis=1)
        has = claims.any(axis=1)
        jammer[has, k] = np.asarray(ids)[first[has]]
    agree = np.ones(T, dtype=bool)
    for k in range(T):
        live = alive[k] & (fsm_state[k] > 0)
        if live.any():
            s = fsm_state[k, live]
            claims = ((role_masks[k, live, None] >> np.arange(max(n_radars, 1))) & 1)
            agree[k] = bool((s == s[0]).all() and (claims.sum(axis=0) <= 1).all())
    transitions.sort(key=lambda tr: (tr.t_s, tr.uav))
    return RunRecord(
        t_s=grid,
        ids=np.asarray(ids, dtype=np.int64),
        states=states,
        commands=commands,
        desired=desired,
        fsm_state=fsm_state,
        jammer=jammer,
        agree=agree,
        alive=alive,
        solve_ms=solve_ms,
        solve_cost=solve_cost,
        solve_violation=solve_viol,
        transitions=transitions,
        timeline=formation_timeline(transitions),
        reference=reference,
        formation_cost=fcost,
    )


def formation_timeline(transitions: list[Transition]) -> list[Transition]:
    """The formation-level timeline from every agent's transitions (uav = 0).

    Walking the transitions in time order, one whose `from` state is the formation's
    current state moves the formation on; the same transition made by the other agents
    afterwards is then a repeat and skipped. The formation starts in the first
    transition's `from` state.
    """
    out: list[Transition] = []
    ordered = sorted(transitions, key=lambda tr: (tr.t_s, tr.uav))
    if not ordered:
        return out
    current = ordered[0].from_state
    for tr in ordered:
        if tr.from_state == current and tr.to_state != current:
            out.append(Transition(tr.t_s, 0, tr.from_state, tr.to_state, tr.event))
            current = tr.to_state
    return out


def timeline_of(record: RunRecord) -> list[Transition]:
    """The record's formation timeline, or one derived from its agents' transitions."""
    return list(record.timeline) if record.timeline else formation_timeline(record.transitions)
