"""`run.mcap`: a run record as Foxglove topics (wire/foxglove_topics.py), in an MCAP file.

Written from the record alone (wire/rundir.py calls :func:`write_mcap`), so the same run
gives the same messages whoever made it (`sim`, the lockstep clock of `up`, `plot`); only
the solve times (wall clock, `/uav<id>/solve`) differ. One sample per recorded control
time; log time = simulated time.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import foxglove
import numpy as np

from formation_core.jamming import radar_keys
from formation_core.metrics import formation_timeline
from formation_core.record import RunRecord, Transition
from formation_core.scenario import Scenario
from wire.foxglove_topics import (
    LogLine,
    Publisher,
    Sample,
    Scene,
    UavSample,
    formation_log_line,
    links_within,
)
from wire.telemetry import format_fsm_text

__all__ = ["record_samples", "write_mcap"]


def _state_at(timeline: list[Transition], t_s: float) -> int:
    state = 1  # every formation starts in S1
    for tr in timeline:
        if tr.t_s <= t_s + 1e-9:
            state = tr.to_state
    return state


def _logs(record: RunRecord, timeline: list[Transition]) -> dict[int, list[LogLine]]:
    """The agents' transitions (as their STATUSTEXTs read) and the formation's, by sample."""
    dt = float(np.median(np.diff(record.t_s))) if len(record.t_s) > 1 else 1.0
    by_k: dict[int, list[LogLine]] = {}
    for tr in sorted(record.transitions, key=lambda tr: (tr.t_s, tr.uav)):
        by_k.setdefault(round(tr.t_s / dt), []).append(LogLine(
            tr.t_s, f"uav{tr.uav}", format_fsm_text(tr.from_state, tr.to_state, tr.event,
                                                    tr.t_s)))
    for tr in timeline:
        by_k.setdefault(round(tr.t_s / dt), []).append(formation_log_line(tr))
    return by_k


def record_samples(record: RunRecord, scenario: Scenario) -> Iterator[Sample]:
    """One :class:`Sample` per recorded control time."""
    ids = [int(i) for i in record.ids]
    col = {i: c for c, i in enumerate(ids)}
    radars = radar_keys(scenario)
    timeline = formation_timeline(record)
    logs = _logs(record, timeline)
    members = record.members
    d_com = scenario.formation.d_com_m
    # plain Python floats once for the whole record: far cheaper than per element
    states = record.states.tolist()
    commands = record.commands.tolist()
    desired = record.desired.tolist()
    fsm = record.fsm_state.tolist()
    alive = members.tolist()
    plans = record.plans
    fcost = record.formation_cost.tolist() if record.formation_cost is not None else None
    solve = record.step_solve_ms.tolist() if record.step_solve_ms is not None else None
    for k, t in enumerate(record.t_s.tolist()):
        jam = [(radars[r], int(j)) for r, j in enumerate(record.jammer[k].tolist())
               if j and r < len(radars)]
        roles = {uid: key for key, uid in jam}
        uavs = []
        for c, uid in enumerate(ids):
            n, e, v, h = states[k][c]
            plan: list[tuple[float, float]] = []
            if plans is not None and alive[k][c]:
                pts = plans[k, c]
                plan = [(float(a), float(b)) for a, b in pts[np.isfinite(pts[:, 0])].tolist()]
            uavs.append(UavSample(
                id=uid, alive=bool(alive[k][c]), north_m=n, east_m=e, speed_mps=v,
                heading_rad=h, speed_cmd_mps=commands[k][c][0],
                heading_cmd_rad=commands[k][c][1], desired_north_m=desired[k][c][0],
                desired_east_m=desired[k][c][1], fsm=int(fsm[k][c]) if alive[k][c] else 0,
                plan=plan, formation_cost=fcost[k][c] if fcost is not None else math.nan,
                solve_ms=solve[k][c] if solve is not None else math.nan,
                role=("jam " + roles[uid]) if uid in roles else
                ("member" if alive[k][c] else "-")))
        heard = record.heard[k] if record.heard is not None else None

        def held(a: int, b: int, heard: np.ndarray | None = heard) -> bool | None:
            if heard is None:
                return None
            return bool(heard[col[a], col[b]] or heard[col[b], col[a]])

        ref = None
        if record.reference is not None and np.isfinite(record.reference[k, :2]).all():
            ref = (float(record.reference[k, 0]), float(record.reference[k, 1]))
        yield Sample(t_s=t, uavs=uavs, reference=ref, jammers=jam,
                     links=links_within(uavs, d_com, held), fsm=_state_at(timeline, t),
                     logs=logs.get(k, []))


def write_mcap(path: Path, record: RunRecord, scenario: Scenario) -> Path:
    """`record` as `path` (replaced if there); returns the path."""
    ctx = foxglove.Context()  # its own: nothing else in this process logs into the file
    with foxglove.open_mcap(path, allow_overwrite=True, context=ctx) as writer:
        writer.write_metadata("scenario", {"name": scenario.name, "dt_s": repr(scenario.dt_s),
                                           "uavs": ",".join(map(str, scenario.ids))})
        pub = Publisher(Scene.of(scenario), ctx)
        for sample in record_samples(record, scenario):
            pub.log(sample)
    return path
