"""`formation-sitl sim`: the whole formation stepped deterministically in memory, no sockets.

The same shells as `up` - each vehicle (autopilot, MAVLink face, plant) and each onboard
agent (FSM + DMPC, mesh with the receiver-side radio model, clock gate) - joined by memory
transports instead of UDP and zenoh, and stepped by the lockstep clock's own logic
(clock/core.py). An agent reads its state from its vehicle's MAVLink telemetry, hears the plans
the others put in earlier steps through the radio model (range d_com by the two UAVs' own
positions, the scenario's latency, loss and blackouts), and its setpoint is what the vehicle
flies. No sockets, no clock: a seed fixes the run bit for bit (timings aside), and lockstep
`up` with the same seed gives the same run. With `--jobs 1` it all runs in one process; by
default the UAVs are shared over one process per core (launcher/shards.py), the same run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from formation_core.dmpc import DmpcProblem, DmpcSolution
from formation_core.errors import ScenarioError
from formation_core.metrics import json_ready
from formation_core.radio import RadioModel
from formation_core.record import RunRecord
from formation_core.scenario import Scenario, load_scenario
from launcher import (
    OneLineParser,
    exit_status,
    out_problem,
    resolve_scenario,
    summary_line,
    write_provenance,
)
from onboard.agent import AgentConfig, OnboardAgent, VehicleLink
from onboard.gate import MemoryGate
from onboard.mesh import MeshConfig
from onboard.mesh_memory import MemoryBus, MemoryMesh
from vehicle_sim.autopilot import Autopilot, AutopilotConfig
from vehicle_sim.host import API, VehicleNode
from vehicle_sim.lockstep import LockstepFleet
from wire.keys import formation_id_problem, vehicle_step_key
from wire.link import MemoryLink
from wire.lockstep import AgentStep, Tick, VehicleStep, encode


@dataclass
class SimResult:
    record: RunRecord
    report: dict
    problems: list[tuple[int, float, DmpcProblem]] = field(default_factory=list)


@dataclass
class _Uav:
    """One UAV of `sim`: the vehicle shell and the agent shell, joined in memory."""

    fleet: LockstepFleet
    node: VehicleNode
    vehicle_end: MemoryLink
    agent_end: MemoryLink
    agent: OnboardAgent
    gate: MemoryGate
    steps_seen: int = 0


class ClockInputs(Protocol):
    """Where the UAVs' step messages go: the lockstep clock, or a shard's list for it."""

    def on_vehicle(self, vs: VehicleStep) -> None: ...

    def on_agent(self, a: AgentStep) -> None: ...


def build_uavs(scenario: Scenario, clock: ClockInputs, *, optimizer: str, seed: int,
               compiled: bool, capture: bool, timer: Callable[[], float],
               ids: Sequence[int] | None = None, bus: MemoryBus | None = None,
               ) -> dict[int, _Uav]:
    """Every UAV as the processes of `up` have it - a VehicleNode under a LockstepFleet and an
    OnboardAgent with its Mesh and clock gate - over memory transports instead of UDP/zenoh.
    `ids` builds only those UAVs (one shard of a run across processes), on `bus`."""
    net = scenario.network
    bus = MemoryBus() if bus is None else bus
    uavs: dict[int, _Uav] = {}
    own = set(scenario.ids if ids is None else ids)
    fid = scenario.name if not formation_id_problem(scenario.name) else "sim"

    def vehicle_said(vs: VehicleStep) -> None:  # to the clock, and as the position broadcast
        clock.on_vehicle(vs)
        bus.broadcast(vehicle_step_key(fid, vs.uav), encode(vs))

    for port, i in enumerate(scenario.ids):  # ports by place in the scenario, in any shard
        if i not in own:
            continue
        vehicle_end, agent_end = MemoryLink.pair(f"vehicle{i}", f"agent{i}", port)
        gcs = MemoryLink("GCS", ("memory", -1 - port))  # nobody listens: nothing is encoded
        node = VehicleNode(Autopilot(AutopilotConfig.from_scenario(scenario, i)),
                           [gcs, vehicle_end])
        mesh_cfg = MeshConfig(formation_id=fid, uav_id=i,
                              plan_timeout_s=scenario.fsm.plan_timeout_s, lockstep=True)
        cfg = AgentConfig(uav_id=i, scenario=scenario, mavlink_url="memory", mesh=mesh_cfg,
                          latency_s=net.latency_ms / 1000.0, loss=net.loss,
                          blackouts=tuple(net.blackouts), seed=seed, optimizer=optimizer,
                          lockstep=True)
        radio = RadioModel(scenario.formation.d_com_m, cfg.latency_s, cfg.loss, cfg.blackouts,
                           seed=seed)
        gate = MemoryGate(clock.on_agent)
        mesh = MemoryMesh(mesh_cfg, radio, bus).open()
        agent = OnboardAgent(cfg, VehicleLink(agent_end, i), mesh, gate, wall=timer,
                             compiled=compiled, keep_problem=capture)
        uavs[i] = _Uav(LockstepFleet([node], vehicle_said), node, vehicle_end, agent_end,
                       agent, gate)
    return uavs


def exchange(uavs: dict[int, _Uav], acting: list[int], pool: ThreadPoolExecutor | None,
              timer: Callable[[], float], tick: Tick | None = None) -> None:
    """Let vehicles and agents talk until nobody has anything left to say.

    UAV by UAV in id order: the vehicle is released for `tick` (first round only), its agent
    takes what the vehicle said and steps, and the vehicle takes the setpoint. With a pool
    the agent's step stops at its solve (the compiled solve drops the GIL) and is finished
    later, in id order, as soon as its solve and the earlier ones have ended, so the next
    UAVs' vehicle physics and step preparation run beside the solves. The run is the same
    bit for bit whatever the order: what one UAV says in a tick (its vehicle's broadcast,
    its plan) reaches another's step only in a later tick (the mesh's lockstep poll)."""

    def solve(agent: OnboardAgent) -> tuple[DmpcSolution | None, float]:
        t0 = timer()
        sol = agent.core.solve_pending(agent.pending.core)  # type: ignore[union-attr]
        return sol, timer() - t0

    def vehicle_takes(u: _Uav) -> bool:
        if not u.vehicle_end.pending:
            return False
        u.fleet.on_datagrams(u.node, API, u.vehicle_end.recv_batch(1 << 30))
        return True

    def finish(u: _Uav, future: Future[tuple[DmpcSolution | None, float]]) -> None:
        u.agent.complete(*future.result())
        vehicle_takes(u)

    if tick is not None:
        active = set(acting)
        for i, u in uavs.items():
            if i not in active:  # a vehicle whose agent is gone flies on
                u.fleet.release(tick)
    while True:
        moved = False
        solving: deque[tuple[_Uav, Future[tuple[DmpcSolution | None, float]]]] = deque()
        for i in acting:
            u = uavs[i]
            if tick is not None:
                u.fleet.release(tick)
            if u.agent_end.pending:
                u.agent.feed()
                moved = True
            u.agent.pump()
            if pool is not None and u.agent.pending is not None:
                solving.append((u, pool.submit(solve, u.agent)))
                moved = True
            elif not solving:
                moved |= vehicle_takes(u)
            while solving and solving[0][1].done():
                finish(*solving.popleft())
        while solving:
            finish(*solving.popleft())
        for u in uavs.values():
            moved |= vehicle_takes(u)
        tick = None
        if not moved:
            return


def run_sim(
    scenario: Scenario,
    *,
    optimizer: str | None = None,
    seed: int | None = None,
    compiled: bool = True,
    capture: bool = False,
    on_step: Callable[[int, int], None] | None = None,
    timer: Callable[[], float] = time.perf_counter,
    threads: int = 1,
    jobs: int = 1,
) -> SimResult:
    """Run the scenario; `capture` keeps every DMPC subproblem (for `bench`).

    The same vehicle and agent code as `up`, stepped by the same lockstep clock logic, with
    memory links instead of UDP and zenoh: lockstep `up` with the same seed gives the same run.
    The UAVs are stepped in `jobs` shards (launcher/shards.py: the first in this process, the
    others in a process each); `threads` > 1 solves a shard's agents of a step in that many
    threads. The run is the same with any numbers. In other processes, `timer` and anything
    patched must survive a fork.
    """
    if threads < 1:
        raise ValueError(f"threads must be >= 1 (got {threads})")
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1 (got {jobs})")
    opt = optimizer or scenario.dmpc.optimizer
    seed = scenario.seed if seed is None else seed
    from launcher.shards import run_shards  # it builds on this module

    return run_shards(scenario, jobs, optimizer=opt, seed=seed, compiled=compiled,
                      capture=capture, on_step=on_step, timer=timer, threads=threads)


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
            sol = dmpc.solve_problem(prob, dmpc.SolverOptions.from_config(cfg, opt),
                                     np.random.default_rng([seed, 7, j]))
            tr = np.where(sol.trace_violation > 0, np.nan, sol.trace_cost)
            traces.append(tr)
        out[opt] = np.nanmedian(np.array(traces), axis=0)
    return out


def available_cores() -> int:
    """The cores this process may run on (all of them where affinity is not known)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="formation-sitl sim", description=__doc__.split("\n")[0])
    p.add_argument("scenario", type=Path,
                   help="scenario TOML file, or a shipped one by name (paper, turns, swarm)")
    p.add_argument("--out", type=Path, default=Path("out/sim"),
                   help="output directory (default %(default)s)")
    p.add_argument("--optimizer", choices=("rqpso", "qpso", "pso"), default=None,
                   help="DMPC solver (default: the scenario's)")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: the scenario's)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--jobs", type=int, default=None,
                   help="processes that step the UAVs side by side (default: one per core; "
                        "1: all in this process); the run is the same with any number")
    p.add_argument("--threads", type=int, default=1,
                   help="threads that solve a process's agents of a step side by side "
                        "(default %(default)s); the run is the same with any number")
    return p


def write_outputs(result: SimResult, scenario: Scenario, scenario_path: Path, out: Path,
                  figures: bool, traces: dict[str, np.ndarray] | None = None) -> None:
    from wire.runfile import save_record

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


class _CtrlC:
    """SIGINT for `sim`: the first asks the run to stop where it can (at the end of a step,
    or before the outputs are written; `check` raises KeyboardInterrupt there), a second one
    ends the process at once (exit 130). The handler itself never raises: an exception raised
    inside the compiled solver would surface as a SystemError."""

    def __init__(self) -> None:
        self.seen = False
        self._before: Any = None

    def __enter__(self) -> _CtrlC:
        if threading.current_thread() is threading.main_thread():  # else: Python's own
            self._before = signal.signal(signal.SIGINT, self._on_sigint)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._before is not None:  # once interrupted, a late one must not raise on exit
            signal.signal(signal.SIGINT, signal.SIG_IGN if self.seen else self._before)

    def _on_sigint(self, signum: int, frame: object) -> None:
        if self.seen:  # the shard processes end when their pipes close
            os.write(2, b"formation-sitl sim: interrupted\n")
            os._exit(130)
        self.seen = True

    def check(self, *_: object) -> None:
        if self.seen:
            raise KeyboardInterrupt


def _run_with_progress(scenario: Scenario, args: argparse.Namespace, seed: int, jobs: int,
                       check: Callable[[int, int], None]) -> SimResult:
    """run_sim, calling `check` after each step, with a progress bar on a terminal."""
    kwargs = {"optimizer": args.optimizer, "seed": seed, "capture": not args.no_figures,
              "threads": args.threads, "jobs": jobs}
    if not sys.stdout.isatty():
        return run_sim(scenario, **kwargs, on_step=check)
    from rich.progress import Progress

    # drawn on each step, not by a refresh thread: the shard processes are forked from a
    # process running one Python thread (launcher/shards.py)
    with Progress(transient=True, auto_refresh=False) as bar:
        task = bar.add_task(f"sim {scenario.name}", total=scenario.steps)

        def step(k: int, n: int) -> None:
            check(k, n)
            bar.update(task, completed=k, refresh=True)

        return run_sim(scenario, **kwargs, on_step=step)


def main(argv: Sequence[str]) -> int:
    args = build_parser().parse_args(list(argv))
    args.scenario = resolve_scenario(args.scenario)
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
    for flag, value in (("--jobs", args.jobs), ("--threads", args.threads)):
        if value is not None and value < 1:
            print(f"formation-sitl sim: {flag}: must be >= 1", file=sys.stderr)
            return 2
    jobs = args.jobs if args.jobs is not None else available_cores()
    seed = scenario.seed if args.seed is None else args.seed
    wall0 = time.perf_counter()
    with _CtrlC() as ctrl_c:
        try:
            result = _run_with_progress(scenario, args, seed, jobs, ctrl_c.check)
            traces = None
            if not args.no_figures:
                traces = convergence_traces(result.problems, scenario, seed)
            ctrl_c.check()
        except KeyboardInterrupt:  # every shard process is stopped by then
            print("formation-sitl sim: interrupted; nothing written", file=sys.stderr)
            return 130
        except RuntimeError as exc:
            from launcher.shards import ShardError

            if not isinstance(exc, ShardError):
                raise
            print(f"formation-sitl sim: {exc}; nothing written", file=sys.stderr)
            return 1
        result.report["wall_s"] = round(time.perf_counter() - wall0, 3)
        write_outputs(result, scenario, args.scenario, args.out, not args.no_figures, traces)
        write_provenance(args.out, ["sim", *argv])
        if ctrl_c.seen:  # while writing: the outputs were finished first
            print(f"formation-sitl sim: interrupted; {args.out} was written in full",
                  file=sys.stderr)
            return 130
    print(summary_line(scenario.name, result.report, args.out))
    return exit_status(result.report)
