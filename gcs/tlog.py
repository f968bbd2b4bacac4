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
- `solve_ms`, `solve_cost`, `solve_violation`: every ``SOLVE_MS`` / ``COST`` / ``VIOL``;
- agreement: `formation_core.metrics.views_agree` of each agent's state and own role;
  timeline: the report's rule (`metrics.majority_timeline`) on the held FSM states.

Messages are read through `gcs.decode`, as the live model reads them.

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
from formation_core.metrics import majority_timeline, views_agree
from formation_core.record import RunRecord, Transition
from formation_core.scenario import Scenario
from gcs.decode import (
    FloatArray,
    GlobalPosition,
    Heartbeat,
    LocalPosition,
    NamedFloat,
    NamedInt,
    Sample,
    StatusText,
    VehicleTarget,
    decode,
)
from gcs.series import Series, control_grid, held_states
from wire.mavlink import split_datagram
from wire.telemetry import HEARD_ARRAY, PLAN_ARRAY, ArrayAssembler, heard_ids, plan_points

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
    return iter_tlog_bytes(Path(path).read_bytes(), stats)


def tlog_gap(path: str | Path, offset: int) -> list[float | None]:
    """Around byte `offset` of a tlog (where a restarted ground station began appending),
    the closed interval of simulated time [lo, hi] (s) whose telemetry may be missing: lo
    is the earliest of each vehicle's last `time_boot_ms` before the offset, hi the latest of
    each one's first after it; every sample outside it is in the tlog. None: no such time."""
    data = Path(path).read_bytes()

    def times(chunk: bytes) -> dict[int, list[float]]:
        out: dict[int, list[float]] = defaultdict(list)
        for _, m in iter_tlog_bytes(chunk):
            if hasattr(m, "time_boot_ms"):
                out[m.get_srcSystem()].append(m.time_boot_ms / 1000.0)
        return out

    before, after = times(data[:offset]), times(data[offset:])
    return [min((max(t) for t in before.values()), default=None),
            max((min(t) for t in after.values()), default=None)]


def iter_tlog_bytes(data: bytes, stats: TlogStats | None = None
                    ) -> Iterator[tuple[float, mavlink2.MAVLink_message]]:
    """iter_tlog over a tlog's bytes."""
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


@dataclass
class _Uav:
    glob: Series = field(default_factory=Series)  # north, east, speed, heading
    local: Series = field(default_factory=Series)
    agent_v: Series = field(default_factory=Series)
    agent_h: Series = field(default_factory=Series)
    target: Series = field(default_factory=Series)  # speed, heading
    fsm: Series = field(default_factory=Series)
    role: Series = field(default_factory=Series)
    des_n: Series = field(default_factory=Series)
    fcost: Series = field(default_factory=Series)
    des_e: Series = field(default_factory=Series)
    ref_n: Series = field(default_factory=Series)
    ref_e: Series = field(default_factory=Series)


# an agent's named floats held per UAV (their `_Uav` series, values in SI units)
_HELD_FLOATS = {"VCMD": "agent_v", "HDGCMD": "agent_h", "DES_N": "des_n", "DES_E": "des_e",
                "FCOST": "fcost", "REF_N": "ref_n", "REF_E": "ref_e"}


@dataclass
class _Samples:
    """Everything a tlog says, per UAV on its simulated clock, and the run-wide lists."""

    uavs: dict[int, _Uav] = field(default_factory=lambda: defaultdict(_Uav))
    solve_ms: list[float] = field(default_factory=list)
    solve_cost: list[float] = field(default_factory=list)
    solve_violation: list[float] = field(default_factory=list)
    transitions: list[Transition] = field(default_factory=list)
    stats: TlogStats = field(default_factory=TlogStats)

    def add(self, u: _Uav, sysid: int, s: Sample, t: float, origin: tuple[float, float]
            ) -> None:
        """File one sample of UAV `sysid` taken at simulated time `t`."""
        if isinstance(s, GlobalPosition):
            n, e = geodetic_to_ned(origin[0], origin[1], s.lat_deg, s.lon_deg)
            hdg = s.heading_rad if s.heading_rad is not None else s.course_rad
            u.glob.add(t, float(n), float(e), s.speed_mps, hdg)
        elif isinstance(s, LocalPosition):
            u.local.add(t, s.north_m, s.east_m, s.speed_mps, s.course_rad)
        elif isinstance(s, VehicleTarget):
            u.target.add(t, s.speed_mps, s.heading_rad)
        elif isinstance(s, NamedFloat):
            held = _HELD_FLOATS.get(s.name)
            if held is not None:
                getattr(u, held).add(t, s.value_si)
            elif s.name == "SOLVE_MS":
                self.solve_ms.append(s.value)
            elif s.name == "COST":
                self.solve_cost.append(s.value)
            elif s.name == "VIOL":
                self.solve_violation.append(s.value)
        elif isinstance(s, NamedInt):
            if s.fsm_state is not None:
                u.fsm.add(t, s.fsm_state)
            elif s.name == "ROLE":
                u.role.add(t, s.value)
        elif isinstance(s, Heartbeat) and s.fsm_state is not None:
            u.fsm.add(t, s.fsm_state)
        elif isinstance(s, StatusText) and s.fsm is not None:
            f = s.fsm  # at its own simulated time
            self.transitions.append(Transition(f.t_s, sysid, f.from_state, f.to_state, f.event))
            u.fsm.add(f.t_s, f.to_state)


def _read_samples(path: str | Path, scenario: Scenario) -> _Samples:
    """The tlog's samples; a message without a time of its own takes the latest simulated
    time of its sysid."""
    out = _Samples()
    origin = (scenario.origin.lat_deg, scenario.origin.lon_deg)
    sim_now: dict[int, float] = {}
    for _, msg in iter_tlog(path, out.stats):
        d = decode(msg)
        if not 1 <= d.sysid <= MAX_UAV_ID:
            continue
        if isinstance(d.sample, Heartbeat) and d.sample.source == "gcs":
            continue
        if d.t_boot_s is not None:
            sim_now[d.sysid] = d.t_boot_s
        u = out.uavs[d.sysid]
        if d.sample is not None:
            out.add(u, d.sysid, d.sample, sim_now.get(d.sysid, math.nan), origin)
    return out


@dataclass
class _Columns:
    """The per-UAV arrays of the record, (T, n, ...) at the control times."""

    states: NDArray[np.float64]
    commands: NDArray[np.float64]
    desired: NDArray[np.float64]
    fsm_state: NDArray[np.int64]
    alive: NDArray[np.bool_]
    role_masks: NDArray[np.int64]
    formation_cost: NDArray[np.float64]


def _hold_uavs(samples: _Samples, ids: list[int], pos: dict[int, Series],
               grid: NDArray[np.float64], dt: float) -> _Columns:
    """Sample-and-hold of every UAV's series at the control times (module docstring)."""
    T, n = len(grid), len(ids)
    hold_s = HOLD_STEPS * dt
    c = _Columns(states=np.full((T, n, 4), np.nan), commands=np.full((T, n, 2), np.nan),
                 desired=np.full((T, n, 4), np.nan), fsm_state=np.zeros((T, n), dtype=np.int64),
                 alive=np.zeros((T, n), dtype=bool),
                 role_masks=np.zeros((T, n), dtype=np.int64),
                 formation_cost=np.full((T, n), np.nan))
    for j, vid in enumerate(ids):
        u = samples.uavs[vid]
        st, age = pos[vid].hold(grid, 4)
        live = age <= max(LOST_S, 3 * dt)
        c.states[live, j] = st[live]
        c.alive[:, j] = live
        if u.agent_v.t:
            v, _ = u.agent_v.hold(grid, 1, hold_s)
            h, _ = u.agent_h.hold(grid, 1, hold_s)
            c.commands[:, j, 0], c.commands[:, j, 1] = v[:, 0], h[:, 0]
        else:
            target, _ = u.target.hold(grid, 2, hold_s)
            c.commands[:, j] = target
        dn, _ = u.des_n.hold(grid, 1, hold_s)
        de, _ = u.des_e.hold(grid, 1, hold_s)
        c.desired[:, j, 0], c.desired[:, j, 1] = dn[:, 0], de[:, 0]
        if u.fcost.t:
            fc, _ = u.fcost.hold(grid, 1, hold_s)
            c.formation_cost[:, j] = fc[:, 0]
        c.fsm_state[:, j] = held_states(u.fsm, grid)
        c.role_masks[:, j] = held_states(u.role, grid)
    return c


def _reference(samples: _Samples, ids: list[int], grid: NDArray[np.float64], dt: float
               ) -> NDArray[np.float64] | None:
    """(T, 4) the virtual leader's north/east from the lowest id whose agent reports it at
    each time (speed and heading NaN); None if no agent does."""
    reference = None
    for vid in ids:
        u = samples.uavs[vid]
        if not u.ref_n.t:
            continue
        rn, _ = u.ref_n.hold(grid, 1, HOLD_STEPS * dt)
        re_, _ = u.ref_e.hold(grid, 1, HOLD_STEPS * dt)
        if reference is None:
            reference = np.full((len(grid), 4), np.nan)
        fill = np.isnan(reference[:, 0]) & np.isfinite(rn[:, 0]) & np.isfinite(re_[:, 0])
        reference[fill, 0], reference[fill, 1] = rn[fill, 0], re_[fill, 0]
    return reference


def _claims(c: _Columns, n_radars: int) -> NDArray[np.bool_]:
    """(T, n, max(n_radars, 1)): UAV j claims radar r (bit r of its ROLE)."""
    bits = np.arange(max(n_radars, 1))
    return ((c.role_masks[:, :, None] >> bits) & 1).astype(bool)


def _jammers(c: _Columns, ids: list[int], n_radars: int) -> NDArray[np.int64]:
    """(T, n_radars) the jammer of each radar: the lowest live id claiming it (0: none)."""
    jammer = np.zeros((len(c.alive), n_radars), dtype=np.int64)
    claims = _claims(c, n_radars)
    for k in range(n_radars):
        live_claims = claims[:, :, k] & c.alive
        first = np.argmax(live_claims, axis=1)
        has = live_claims.any(axis=1)
        jammer[has, k] = np.asarray(ids)[first[has]]
    return jammer


def _agreement(c: _Columns, ids: list[int], n_radars: int) -> NDArray[np.bool_]:
    """(T,) `views_agree` of the live agents with an FSM state: a tlog carries each agent's
    own role only, so each names itself for the radars it claims and nothing else."""
    agree = np.ones(len(c.alive), dtype=bool)
    claims = _claims(c, n_radars)
    for k in range(len(agree)):
        live = np.flatnonzero(c.alive[k] & (c.fsm_state[k] > 0))
        if live.size:
            agree[k] = views_agree(
                [int(s) for s in c.fsm_state[k, live]],
                [[ids[j] if claimed else None for claimed in claims[k, j]] for j in live])
    return agree


PlanKey = tuple[int, int]  # (UAV id, simulated ms of the plan's step 0)


def tlog_plans(path: Path) -> tuple[dict[PlanKey, list[list[float]]], dict[PlanKey, list[int]]]:
    """The agents' PLAN and HEARD arrays in a tlog, by (UAV, simulated ms)."""
    plans: dict[PlanKey, list[list[float]]] = {}
    heard: dict[PlanKey, list[int]] = {}
    asm: dict[tuple[int, str], ArrayAssembler] = {}
    for _, msg in iter_tlog(path):
        d = decode(msg)
        s = d.sample
        if not isinstance(s, FloatArray) or s.name not in (PLAN_ARRAY, HEARD_ARRAY):
            continue
        flat = asm.setdefault((d.sysid, s.name), ArrayAssembler()).add(
            s.time_usec, s.array_id, s.data)
        if flat is None:
            continue
        key = (d.sysid, round(s.time_usec / 1000))
        if s.name == PLAN_ARRAY:
            plans[key] = [[round(n, 2), round(e, 2)] for n, e in plan_points(flat)]
        else:
            heard[key] = heard_ids(flat)
    return plans, heard


def record_from_tlog(path: str | Path, scenario: Scenario, dt_s: float | None = None
                     ) -> RunRecord:
    """Rebuild the run's :class:`RunRecord` from a ground-station tlog (module docstring).

    Raises :class:`PayloadError` if the tlog holds no vehicle position.
    """
    dt = float(dt_s if dt_s is not None else scenario.dt_s)
    if not dt > 0:
        raise PayloadError(f"{path}: dt_s must be > 0 (got {dt})")
    samples = _read_samples(path, scenario)
    uavs = samples.uavs
    ids = sorted(v for v, u in uavs.items() if u.glob.t or u.local.t)
    if not ids:
        raise PayloadError(f"{path}: no vehicle position (GLOBAL_POSITION_INT or "
                           f"LOCAL_POSITION_NED) in {samples.stats.records} records")
    pos = {v: (uavs[v].glob if uavs[v].glob.t else uavs[v].local) for v in ids}
    t_first = min(min(s.t) for s in pos.values())
    t_last = max(max(s.t) for s in pos.values())
    grid = control_grid(t_first, t_last, dt)
    c = _hold_uavs(samples, ids, pos, grid, dt)
    n_radars = len(scenario.ewr) + len(scenario.adr)
    transitions = sorted(samples.transitions, key=lambda tr: (tr.t_s, tr.uav))
    return RunRecord(
        t_s=grid,
        ids=np.asarray(ids, dtype=np.int64),
        states=c.states,
        commands=c.commands,
        desired=c.desired,
        fsm_state=c.fsm_state,
        jammer=_jammers(c, ids, n_radars),
        agree=_agreement(c, ids, n_radars),
        alive=c.alive,
        solve_ms=samples.solve_ms,
        solve_cost=samples.solve_cost,
        solve_violation=samples.solve_violation,
        transitions=transitions,
        # the one timeline rule (the report's), on the states as held here
        timeline=majority_timeline(grid, c.fsm_state, c.alive, transitions),
        reference=_reference(samples, ids, grid, dt),
        formation_cost=c.formation_cost,
        **_plans_at(path, ids, grid),
    )


def _plans_at(path: str | Path, ids: list[int], grid: NDArray[np.float64],
              ) -> dict[str, NDArray]:
    """The agents' PLAN and HEARD arrays at the control times, as RunRecord.plans and
    .heard (for run.mcap); none when the tlog has no plan."""
    plans, heard = tlog_plans(Path(path))
    if not plans:
        return {}
    col = {v: c for c, v in enumerate(ids)}
    width = max(len(p) for p in plans.values())
    out = np.full((len(grid), len(ids), width, 2), np.nan)
    hears = np.zeros((len(grid), len(ids), len(ids)), dtype=bool)
    for k, t in enumerate(grid.tolist()):
        ms = round(t * 1000)
        for v, c in col.items():
            points = plans.get((v, ms))
            if points:
                out[k, c, :len(points)] = points
            hears[k, c, [col[h] for h in heard.get((v, ms), ()) if h in col]] = True
    return {"plans": out, "heard": hears}
