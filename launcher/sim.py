"""`formation-sitl sim`: the whole formation stepped deterministically in memory, no sockets.

The same shells as `up` - each vehicle (autopilot, MAVLink face, plant) and each onboard
agent (FSM + DMPC, mesh with the receiver-side radio model, clock gate) - joined by memory
transports instead of UDP and zenoh, and stepped by the lockstep clock's own logic
(clock/core.py). An agent reads its state from its vehicle's MAVLink telemetry, hears the plans
the others put in earlier steps through the radio model (range d_com by the two UAVs' own
positions, the scenario's latency, loss and blackouts), and its setpoint is what the vehicle
flies. No sockets, no clock: a seed fixes the run bit for bit (timings aside), and lockstep
`up` with the same seed gives the same run. With `--jobs 1` it all runs in one process; by
default the UAVs are shared over one process per core (engine/shards.py), the same run.
This module is the command; engine/ builds (assembly.py) and steps (stepping.py, shards.py)
the UAVs, and wire/rundir.py writes the run directory.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from engine.shards import ShardError, available_cores, run_sim
from engine.stepping import SimResult, convergence_traces
from formation_core.errors import ScenarioError
from formation_core.orders import fenced
from formation_core.scenario import Scenario, load_scenario
from launcher import SCENARIO_HELP, OneLineParser, out_problem, resolve_scenario
from wire.rundir import RunFacts, RunResult, exit_status, summary_line, write_run


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="formation-sitl sim", description=__doc__.split("\n")[0])
    p.add_argument("scenario", type=Path,
                   help=SCENARIO_HELP)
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
                  figures: bool, traces: dict[str, np.ndarray] | None = None,
                  facts: RunFacts | None = None, argv: list[str] | None = None,
                  ) -> dict[str, Any]:
    """The run directory (wire/rundir.py) and the figures; the report written."""
    if traces:
        result.record.traces.update(traces)
    report = write_run(out, RunResult(safety=result.report, facts=facts or RunFacts(),
                                      record=result.record, scenario_path=scenario_path,
                                      argv=argv, scenario=scenario))
    if figures:
        from gcs.figures import render_figures

        render_figures(result.record, fenced(scenario, report.get("missions", []) if report
                                             else []), out)
    return report or {}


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
    # process running one Python thread (engine/shards.py)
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
        except ShardError as exc:
            print(f"formation-sitl sim: {exc}; nothing written", file=sys.stderr)
            return 1
        facts = RunFacts(wall_s=round(time.perf_counter() - wall0, 3))
        report = write_outputs(result, scenario, args.scenario, args.out, not args.no_figures,
                               traces, facts, ["sim", *argv])
        if ctrl_c.seen:  # while writing: the outputs were finished first
            print(f"formation-sitl sim: interrupted; {args.out} was written in full",
                  file=sys.stderr)
            return 130
    print(summary_line(scenario.name, report, args.out))
    return exit_status(report)
