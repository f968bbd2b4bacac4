"""`formation-sitl sim`: the whole formation in one process, stepped deterministically.

Every agent is a `FormationAgent` solving its own DMPC problem against the plans the
others published one control step earlier, delivered through the same receiver-side radio
model as the SITL (range d_com by the two UAVs' own positions, the scenario's latency,
loss and blackouts); the vehicles fly formation_core's continuous plant. No sockets, no
clock: a seed fixes the run bit for bit (timings aside).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from formation_core.agent import AgentOutput, FormationAgent, radar_keys
from formation_core.dmpc import DmpcProblem
from formation_core.errors import ScenarioError
from formation_core.metrics import compute_report, json_ready
from formation_core.plan import Plan
from formation_core.record import RunRecord, Transition
from formation_core.scenario import Scenario, load_scenario
from formation_core.vehicle import VehicleParams, plant_advance
from launcher import OneLineParser, out_problem
from onboard.radio import RadioModel


@dataclass
class SimResult:
    record: RunRecord
    report: dict
    problems: list[tuple[int, float, DmpcProblem]] = field(default_factory=list)


def initial_states(scenario: Scenario) -> np.ndarray:
    return np.array([
        [v.north_m, v.east_m, v.speed_mps, math.radians(v.heading_deg)]
        for v in scenario.vehicles
    ])


def run_sim(
    scenario: Scenario,
    *,
    optimizer: str | None = None,
    seed: int | None = None,
    compiled: bool = True,
    capture: bool = False,
    on_step: Callable[[int, int], None] | None = None,
    timer: Callable[[], float] = time.perf_counter,
) -> SimResult:
    """Run the scenario; `capture` keeps every DMPC subproblem (for `bench`)."""
    opt = optimizer or scenario.dmpc.optimizer
    seed = scenario.seed if seed is None else seed
    ids = list(scenario.ids)
    n = len(ids)
    agents = {i: FormationAgent(scenario, i, optimizer=opt, seed=seed, compiled=compiled,
                                keep_problem=capture) for i in ids}
    vp = VehicleParams.from_limits(scenario.limits, scenario.dt_s)
    radio = RadioModel.from_network(scenario.network, scenario.formation.d_com_m,
                                    np.random.default_rng([seed, 0xD10]))
    x = initial_states(scenario)
    steps = scenario.steps
    T = steps + 1
    dt = scenario.dt_s
    radars = radar_keys(scenario)
    rec_states = np.full((T, n, 4), np.nan)
    rec_cmd = np.full((T, n, 2), np.nan)
    rec_des = np.full((T, n, 4), np.nan)
    rec_fsm = np.zeros((T, n), dtype=np.int64)
    rec_jam = np.zeros((T, len(radars)), dtype=np.int64)
    rec_agree = np.ones(T, dtype=bool)
    rec_alive = np.ones((T, n), dtype=bool)
    rec_ref = np.full((T, 4), np.nan)
    solve_ms: list[float] = []
    solve_cost: list[float] = []
    solve_viol: list[float] = []
    transitions: list[Transition] = []
    problems: list[tuple[int, float, DmpcProblem]] = []
    in_flight: list[tuple[float, int, int, Plan]] = []  # (deliver_t, sender, receiver, plan)
    latest: dict[int, dict[int, Plan]] = {i: {} for i in ids}
    published: dict[int, Plan] = {}
    events = sorted(scenario.events, key=lambda e: e.t_s)
    ev_i = 0

    for k in range(T):
        t = k * dt
        rec_states[k] = x
        commands: list = []
        while ev_i < len(events) and events[ev_i].t_s < t + dt / 2:
            e = events[ev_i]
            commands.append(e.event if e.id is None or e.event not in ("leave", "join")
                            else (e.event, e.id))
            ev_i += 1
        # deliver what the radio admits: plans published last step, sent now
        for s_id, plan in published.items():
            for r_id in ids:
                if r_id == s_id:
                    continue
                r_pos = x[ids.index(r_id), :2]
                due = radio.admit(t, s_id, r_id, plan.state0[:2], r_pos)
                if due is not None:
                    in_flight.append((due, s_id, r_id, plan))
        keep = []
        for item in in_flight:
            due, s_id, r_id, plan = item
            if due <= t + 1e-9:
                prev = latest[r_id].get(s_id)
                if prev is None or plan.seq > prev.seq:
                    latest[r_id][s_id] = plan
            else:
                keep.append(item)
        in_flight = keep
        if k == T - 1:
            break
        outs: dict[int, AgentOutput] = {}
        for col, i in enumerate(ids):
            t0 = timer()
            out = agents[i].step(t, x[col], latest[i], commands=commands)
            ms = (timer() - t0) * 1000.0
            outs[i] = out
            if out.solved:
                solve_ms.append(ms)
                solve_cost.append(out.cost)
                solve_viol.append(out.violation)
                if capture and out.problem is not None:
                    problems.append((i, t, out.problem))
            for st in out.steps:
                transitions.append(Transition(t, i, st.from_state, st.to_state, st.event))
            rec_cmd[k, col] = out.command
            rec_des[k, col] = out.desired
            rec_fsm[k, col] = out.view.state
        published = {i: o.plan for i, o in outs.items()}
        views = [o.view for o in outs.values()]
        rec_agree[k] = all(v.agrees_with(views[0]) for v in views)
        lead = outs[ids[0]].view
        rec_jam[k] = [lead.jammer_of(r) or 0 for r in radars]
        rec_ref[k] = agents[ids[0]].reference().at(t)
        cmd = np.array([outs[i].command for i in ids])
        x = plant_advance(x, cmd, vp, dt, scenario.dmpc.physics_dt_s)
        if on_step is not None:
            on_step(k + 1, steps)
    # the last sample carries the last command/state labels forward
    rec_fsm[-1] = rec_fsm[-2] if T > 1 else rec_fsm[-1]
    rec_jam[-1] = rec_jam[-2] if T > 1 else rec_jam[-1]
    rec_des[-1] = np.nan
    record = RunRecord(
        t_s=np.arange(T) * dt, ids=np.array(ids), states=rec_states, commands=rec_cmd,
        desired=rec_des, fsm_state=rec_fsm, jammer=rec_jam, agree=rec_agree, alive=rec_alive,
        solve_ms=solve_ms, solve_cost=solve_cost, solve_violation=solve_viol,
        transitions=transitions, reference=rec_ref,
    )
    report = compute_report(record, scenario, opt, extra={
        "seed": seed,
        "radio": dict(radio.counters),
        "solve_violation": {
            "feasible_share": float(np.mean(np.asarray(solve_viol) == 0.0)) if solve_viol
            else math.nan,
        },
    })
    return SimResult(record=record, report=report, problems=problems)


def convergence_traces(
    problems: list[tuple[int, float, DmpcProblem]], scenario: Scenario, seed: int,
    optimizers: Sequence[str] = ("rqpso", "pso"), max_instances: int = 12,
) -> dict[str, np.ndarray]:
    """Fig. 14: median best-cost-per-iteration over captured instances, per optimiser."""
    from formation_core import dmpc

    cfg = scenario.dmpc
    if not problems:
        return {}
    pick = np.linspace(0, len(problems) - 1, min(max_instances, len(problems))).astype(int)
    out = {}
    for opt in optimizers:
        traces = []
        for j, idx in enumerate(pick):
            _, _, prob = problems[idx]
            sol = dmpc.solve(prob, opt, np.random.default_rng([seed, 7, j]), cfg.particles,
                             cfg.iterations, d_low=cfg.d_low, mutation_l=cfg.mutation_l)
            tr = np.where(sol.trace_violation > 0, np.nan, sol.trace_cost)
            traces.append(tr)
        out[opt] = np.nanmedian(np.array(traces), axis=0)
    return out


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="formation-sitl sim", description=__doc__.split("\n")[0])
    p.add_argument("scenario", type=Path, help="scenario TOML file")
    p.add_argument("--out", type=Path, default=Path("out/sim"),
                   help="output directory (default %(default)s)")
    p.add_argument("--optimizer", choices=("rqpso", "qpso", "pso"), default=None,
                   help="DMPC solver (default: the scenario's)")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: the scenario's)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    return p


def write_outputs(result: SimResult, scenario: Scenario, scenario_path: Path, out: Path,
                  figures: bool, traces: dict[str, np.ndarray] | None = None) -> None:
    from gcs.runfile import save_record

    out.mkdir(parents=True, exist_ok=True)
    if traces:
        result.record.traces.update(traces)
    (out / "report.json").write_text(
        json.dumps(json_ready(result.report), indent=2, allow_nan=False) + "\n")
    # timings live in report.json only, so the trajectory file is bit for bit reproducible
    save_record(dataclasses.replace(result.record, solve_ms=[]), out / "trajectories.npz")
    if scenario_path.resolve() != (out / "scenario.toml").resolve():
        shutil.copyfile(scenario_path, out / "scenario.toml")
    if figures:
        from gcs.figures import render_figures

        render_figures(result.record, scenario, out)


def main(argv: Sequence[str]) -> int:
    args = build_parser().parse_args(list(argv))
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(f"formation-sitl sim: {exc}", file=sys.stderr)
        return 2
    if args.seed is not None and args.seed < 0:
        print("formation-sitl sim: --seed: must be >= 0", file=sys.stderr)
        return 2
    problem = out_problem(args.out.resolve())  # before the run, not after it
    if problem is not None:
        print(f"formation-sitl sim: --out {args.out}: {problem}", file=sys.stderr)
        return 2
    seed = scenario.seed if args.seed is None else args.seed
    wall0 = time.perf_counter()
    if sys.stdout.isatty():
        from rich.progress import Progress

        with Progress(transient=True) as bar:
            task = bar.add_task(f"sim {scenario.name}", total=scenario.steps)
            result = run_sim(scenario, optimizer=args.optimizer, seed=seed,
                             capture=not args.no_figures,
                             on_step=lambda k, n: bar.update(task, completed=k))
    else:
        result = run_sim(scenario, optimizer=args.optimizer, seed=seed,
                         capture=not args.no_figures)
    traces = None
    if not args.no_figures:
        traces = convergence_traces(result.problems, scenario, seed)
    result.report["wall_s"] = round(time.perf_counter() - wall0, 3)
    write_outputs(result, scenario, args.scenario, args.out, not args.no_figures, traces)
    r = result.report
    print(
        f"{scenario.name}: {r['vehicles']} UAVs, {r['duration_s']:.0f} s, {r['optimizer']}; "
        f"min separation {r['min_separation_m']:.0f} m, separation violations "
        f"{r['separation_violations']}, NFZ {r['nfz_incursions']}, radar "
        f"{r['radar_detections']}, comm {r['comm_violations']}, disconnected "
        f"{r['disconnected_steps']}; solve p50 {r['solve_ms']['p50']:.1f} ms; "
        f"wall {r['wall_s']:.1f} s -> {args.out}/report.json"
    )
    return 0
