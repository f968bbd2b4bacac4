"""Scale: `sim` and lockstep `up` from 5 to 250 UAVs, timed from outside, side by side.

Formations are generated (scenarios/grid100.toml's sky: a no-fly zone, an early-warning
radar; a grid 600 m apart of N UAVs). Printed:

- `up` against `sim` (the "up" part), for each size and for a line abreast of 100 UAVs
  1.5 km apart: `formation-sitl sim` then `formation-sitl up` of the same scenario, both with
  --no-figures and otherwise default flags, back to back, each timed from process start to
  exit as a user would (start-up, numba cache load, the run, the report; as
  benchmarks/bench_lockstep.py); their ratio; the wall per UAV-step of each (wall / (UAVs x
  control steps)); the plans each agent received per step (report.json
  agents.<i>.mesh.received / steps; '-' where a report has no such counters);
  the peak PSS of up's process tree (sampled every 0.5 s), in all and per UAV; up's process
  layout (agent and vehicle processes); and whether up's results are sim's (the report's
  fields, host measurements aside, and the trajectories bit for bit). A run whose tree nears
  --max-pss-gb is stopped (SIGTERM) and marked;
- `sim` alone (the "sim" part, its UAVs shared over a process per core): wall seconds per
  simulated second, the agents' step compute p50 (report `solve_ms`), the peak resident
  memory of the first process plus the largest of the other shards';
- the same-neighbourhood comparison ("neighbours"): a line abreast 1.5 km apart (about 4
  neighbours within reach) of 5 and of 100 UAVs, the mean number of neighbours a solve kept
  (`DmpcProblem.interacting`), step compute p50 and compiled-solve p50, and their ratio;
- `sim` of the 20-UAV grid in one process on one thread, in a process per core, and in one
  process with a thread per core ("cores"): wall and the ratios to the first, and whether
  the reports are the same (wall-clock fields aside).

`up` binds its default ports (UDP 14540+, 14550, zenoh 7447): run it where they are free
(e.g. in a network namespace of its own). Each measurement runs in its own process, one after
another.

    python benchmarks/bench_scale.py [--sizes 5,20,50,100,250] [--up-s 10] [--sim-s 20]
        [--parts up,line,sim,neighbours,cores] [--max-pss-gb 11] [--up-flags FLAGS] [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import re
import resource
import shlex
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_lockstep import compare_runs  # noqa: E402
from bench_memory import snapshot  # noqa: E402

from engine.shards import available_cores  # noqa: E402
from wire.runfile import load_record  # noqa: E402

GRID100 = ROOT / "scenarios" / "grid100.toml"
WALL_KEYS = ("solve_ms", "wall_s")
DEFAULT_SIZES = "5,20,50,100,250"
LINE_UAVS, LINE_SPACING_M = 100, 1500.0  # the issue's same-neighbourhood case
PSS_SAMPLE_S = 0.5


def scenario_text(count: int, duration_s: float, *, pattern: str = "grid",
                  spacing_m: float = 600.0) -> str:
    text = GRID100.read_text()
    text = re.sub(r"(?m)^count = .*$", f"count = {count}", text)
    text = re.sub(r"(?m)^pattern = .*$", f'pattern = "{pattern}"', text)
    text = re.sub(r"(?m)^spacing_m = .*$", f"spacing_m = {spacing_m:.1f}", text)
    text = re.sub(r"(?m)^name = .*$", f'name = "{pattern}{count}"', text)
    return re.sub(r"(?m)^duration_s = .*$", f"duration_s = {duration_s:.1f}", text)


def write(tmp: Path, name: str, text: str) -> Path:
    path = tmp / f"{name}.toml"
    path.write_text(text)
    return path


# --------------------------------------------------------------------------- children


def child_sim(path: Path, threads: int, jobs: int, solve_sample: int) -> dict[str, Any]:
    import numpy as np

    from engine.shards import run_sim
    from formation_core import dmpc
    from formation_core.scenario import load_scenario

    sc = load_scenario(path)
    t0 = time.perf_counter()
    res = run_sim(sc, threads=threads, jobs=jobs, capture=solve_sample > 0)
    wall = time.perf_counter() - t0
    rss_kb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
              + resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
    out: dict[str, Any] = {
        "wall_s": wall, "sim_s": sc.duration_s, "solve_p50_ms": res.report["solve_ms"]["p50"],
        "maxrss_mb": rss_kb / 1024,
        "report": {k: v for k, v in res.report.items() if k not in WALL_KEYS},
    }
    if res.problems:
        out["neighbours_mean"] = float(np.mean([p.neighbours.shape[0]
                                                for _, _, p in res.problems]))
        pick = np.linspace(0, len(res.problems) - 1, min(solve_sample, len(res.problems)))
        opts = dmpc.SolverOptions.from_config(sc.dmpc)
        times = []
        for j, idx in enumerate(pick.astype(int)):
            prob = res.problems[idx][2]
            s0 = time.perf_counter()
            dmpc.solve_problem(prob, opts, np.random.default_rng([j, 3]))
            times.append((time.perf_counter() - s0) * 1000.0)
        out["kernel_p50_ms"] = float(np.median(times))
    return out


def run_child(*argv: str) -> dict[str, Any]:
    proc = subprocess.run([sys.executable, __file__, "--child", *argv], cwd=ROOT,
                          capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"bench child {argv} failed: {proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


@dataclass(frozen=True)
class Timed:
    """One command timed from outside: wall s, exit status, peak PSS of its tree (MB)."""

    wall_s: float
    rc: int
    pss_mb: float
    stopped: bool  # stopped for nearing the PSS limit


def timed(argv: list[str], max_pss_mb: float = math.inf) -> Timed:
    """Run `argv` (stdout/stderr discarded), sampling its process tree's PSS (itself and its
    children); SIGTERM it once the tree passes `max_pss_mb`."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    peak_kb, stopped = 0, False
    while proc.poll() is None:
        sums, _ = snapshot(proc.pid)
        peak_kb = max(peak_kb, sum(sums.values()))
        if peak_kb / 1024 > max_pss_mb and not stopped:
            proc.send_signal(signal.SIGTERM)  # up stops its children and reports
            stopped = True
        time.sleep(PSS_SAMPLE_S)
    return Timed(time.perf_counter() - t0, proc.returncode, peak_kb / 1024, stopped)


def plans_per_agent_step(report: dict[str, Any]) -> float | None:
    """Plans an agent received per step, over all agents (agents.<i>.mesh.received /
    steps; `sim`'s report has no steps, but an agent publishes one plan a step); None when
    the report has no such counters."""
    received = steps = 0
    for a in (report.get("agents") or {}).values():
        mesh = a.get("mesh") if isinstance(a, dict) else None
        n = a.get("steps") or (mesh or {}).get("published") if isinstance(a, dict) else None
        if isinstance(mesh, dict) and "received" in mesh and n:
            received += mesh["received"]
            steps += n
    return received / steps if steps else None


def versus(path: Path, out: Path, max_pss_mb: float, up_flags: Sequence[str] = ()
           ) -> dict[str, Any]:
    """`sim` then `up` of `path` (and `up_flags`), back to back, timed from outside; what the
    table prints."""
    cli = [sys.executable, "-m", "formation_sitl_cli"]
    sim = timed([*cli, "sim", str(path), "--out", str(out / "sim"), "--no-figures"])
    up = timed([*cli, "up", str(path), "--out", str(out / "up"), "--no-figures",
                "--http", "none", *up_flags], max_pss_mb)
    row: dict[str, Any] = {"sim": sim, "up": up, "same": None, "layout": {}}
    rep: dict[str, dict[str, Any]] = {}
    for name in ("sim", "up"):
        report_path = out / name / "report.json"
        rep[name] = json.loads(report_path.read_text()) if report_path.exists() else {}
    row["layout"] = rep["up"].get("layout", {})
    row["plans"] = {k: plans_per_agent_step(rep[k]) for k in rep}
    with contextlib.suppress(OSError, ValueError, KeyError):
        record = load_record(out / "sim" / "trajectories.npz")
        row["uav_steps"] = record.states.shape[0] * record.states.shape[1]
    if sim.rc in (0, 4) and up.rc in (0, 4) and not up.stopped:
        with contextlib.suppress(OSError, ValueError, KeyError):
            differ, same_states = compare_runs(out / "sim", out / "up")
            row["same"] = "yes" if not differ and same_states else \
                ("tracks differ" if not differ else "differ: " + ",".join(differ[:3]))
    return row


def _num(x: float | None, fmt: str) -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, fmt)


def up_table(tmp: Path, cases: list[tuple[str, int, str]], max_pss_mb: float,
             up_flags: Sequence[str] = ()) -> None:
    """The "up against sim" table: one row per (name, UAVs, scenario text)."""
    print(f"\nsim then lockstep up, {' '.join(up_flags) or 'default flags'}, --no-figures, "
          "timed from outside")
    print(f"{'case':>14} {'UAVs':>5} {'sim s':>7} {'up s':>7} {'up/sim':>7} "
          f"{'sim ms/UAV-step':>16} {'up ms/UAV-step':>15} {'plans/agent-step':>17} "
          f"{'up PSS MB':>10} {'MB/UAV':>7} {'agent/veh procs':>16}  same as sim")
    for name, n, text in cases:
        path = write(tmp, name, text)
        r = versus(path, tmp / name, max_pss_mb, up_flags)
        sim, up = r["sim"], r["up"]
        steps = r.get("uav_steps")
        per = {k: None if not steps else t.wall_s * 1000.0 / steps
               for k, t in (("sim", sim), ("up", up))}
        plans = f"{_num(r['plans']['sim'], '.1f')} / {_num(r['plans']['up'], '.1f')}"
        lay = r["layout"]
        procs = f"{lay.get('agent_processes', '-')}/{lay.get('vehicle_processes', '-')}"
        same = r["same"] or (f"up stopped at {up.pss_mb:.0f} MB" if up.stopped
                             else f"rc sim {sim.rc} up {up.rc}")
        print(f"{name:>14} {n:>5} {sim.wall_s:>7.1f} {up.wall_s:>7.1f} "
              f"{up.wall_s / sim.wall_s:>7.2f} {_num(per['sim'], '.3f'):>16} "
              f"{_num(per['up'], '.3f'):>15} {plans:>17} {up.pss_mb:>10.0f} "
              f"{up.pss_mb / n:>7.1f} {procs:>16}  {same}", flush=True)


# --------------------------------------------------------------------------- main


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--child", nargs="*", help=argparse.SUPPRESS)
    ap.add_argument("--sizes", default=DEFAULT_SIZES,
                    help="grid sizes, comma-separated (default %(default)s)")
    ap.add_argument("--sim-s", type=float, default=20.0, help="simulated s of the sim part")
    ap.add_argument("--up-s", type=float, default=10.0, help="simulated s of the up part")
    ap.add_argument("--parts", default="up,line,sim,neighbours,cores",
                    help="which measurements (default: all)")
    ap.add_argument("--max-pss-gb", type=float, default=11.0,
                    help="stop an up whose process tree passes this PSS (default %(default)g)")
    ap.add_argument("--up-flags", default="", metavar="FLAGS",
                    help="extra flags for up, e.g. '--agents-per-process 1' (a layout to "
                         "compare with the default)")
    ap.add_argument("--quick", action="store_true",
                    help="a smoke run: sizes 5,20, 5 simulated s, the up part only")
    args = ap.parse_args()
    if args.child is not None:
        path, threads, jobs, sample = args.child
        print(json.dumps(child_sim(Path(path), int(threads), int(jobs), int(sample))))
        return 0
    if args.quick:
        args.sizes, args.up_s, args.sim_s, args.parts = "5,20", 5.0, 5.0, "up"
    cores = available_cores()
    sizes = [int(x) for x in args.sizes.split(",")]
    parts = set(args.parts.split(","))
    tmp = Path(tempfile.mkdtemp(prefix="bench_scale_"))
    print(f"host: {cores} cores; sim part {args.sim_s:g} simulated s, up part {args.up_s:g} "
          f"s; grid 600 m apart, grid100.toml's threats; runs in {tmp}")
    # the numba cache, once, so that no timed run compiles
    timed([sys.executable, "-m", "formation_sitl_cli", "sim",
           str(write(tmp, "warm", scenario_text(5, 2.0))), "--out", str(tmp / "warm"),
           "--no-figures"])
    cases = [(f"grid{n}", n, scenario_text(n, args.up_s)) for n in sizes] if "up" in parts \
        else []
    if "line" in parts:
        cases.append((f"line{LINE_UAVS} 1.5km", LINE_UAVS,
                      scenario_text(LINE_UAVS, args.up_s, pattern="line",
                                    spacing_m=LINE_SPACING_M)))
    if cases:
        up_table(tmp, [(name.replace(" ", "_"), n, text) for name, n, text in cases],
                 args.max_pss_gb * 1024, shlex.split(args.up_flags))
    if "sim" in parts:
        sim_table(tmp, sizes, args.sim_s, cores)
    if "neighbours" in parts:
        neighbour_table(tmp, args.sim_s)
    if "cores" in parts:
        cores_line(tmp, args.sim_s, cores)
    return 0


def sim_table(tmp: Path, sizes: list[int], sim_s: float, cores: int) -> None:
    sims = {n: run_child(str(write(tmp, f"grid{n}", scenario_text(n, sim_s))),
                         "1", str(cores), "0") for n in sizes}
    base = sims[sizes[0]]
    print(f"\nsim, {cores} processes")
    print(f"{'UAVs':>5} {'wall s/sim s':>13} {'x 5-UAV':>8} {'step p50 ms':>12} "
          f"{'x 5-UAV':>8} {'RSS MB':>7} {'S3':>4} {'viol':>5}")
    for n, r in sims.items():
        per = r["wall_s"] / r["sim_s"]
        rep = r["report"]
        viol = sum(rep[k] for k in ("separation_violations", "nfz_incursions",
                                    "radar_detections", "comm_violations"))
        s3 = any(t["to"] == "S3" for t in rep["fsm_timeline"])
        print(f"{n:>5} {per:>13.2f} {per / (base['wall_s'] / base['sim_s']):>8.1f} "
              f"{r['solve_p50_ms']:>12.1f} {r['solve_p50_ms'] / base['solve_p50_ms']:>8.1f} "
              f"{r['maxrss_mb']:>7.0f} {'yes' if s3 else 'no':>4} {viol:>5}")


def neighbour_table(tmp: Path, sim_s: float) -> None:
    dur = min(sim_s, 12.0)
    cases = {
        "5 grid 600 m": scenario_text(5, dur),
        "5 line 1.5 km": scenario_text(5, dur, pattern="line", spacing_m=1500.0),
        "100 line 1.5 km": scenario_text(100, dur, pattern="line", spacing_m=1500.0),
    }
    rows = {name: run_child(str(write(tmp, name.replace(" ", "_"), text)), "1", "1", "200")
            for name, text in cases.items()}
    print("\nsame neighbourhood, 1 thread: neighbours a solve kept (mean), the agents' step "
          "compute p50, the compiled solve alone p50")
    print(f"{'formation':>16} {'neighbours':>11} {'step p50 ms':>12} {'solve p50 ms':>13}")
    for name, r in rows.items():
        print(f"{name:>16} {r['neighbours_mean']:>11.1f} {r['solve_p50_ms']:>12.1f} "
              f"{r['kernel_p50_ms']:>13.1f}")
    big = rows["100 line 1.5 km"]
    for name in ("5 grid 600 m", "5 line 1.5 km"):
        small = rows[name]
        print(f"100 line / {name}: step {big['solve_p50_ms'] / small['solve_p50_ms']:.2f}x, "
              f"solve {big['kernel_p50_ms'] / small['kernel_p50_ms']:.2f}x")


def cores_line(tmp: Path, sim_s: float, cores: int) -> None:
    g20 = write(tmp, "grid20t", scenario_text(20, sim_s))
    one = run_child(str(g20), "1", "1", "0")
    jobs = run_child(str(g20), "1", str(cores), "0")
    threads = run_child(str(g20), str(cores), "1", "0")
    same = one["report"] == jobs["report"] == threads["report"]
    print(f"\nsim of 20 UAVs: one process {one['wall_s']:.1f} s; {cores} processes "
          f"{jobs['wall_s']:.1f} s ({jobs['wall_s'] / one['wall_s']:.2f}x); one process on "
          f"{cores} threads {threads['wall_s']:.1f} s ({threads['wall_s'] / one['wall_s']:.2f}x)"
          f"; reports {'the same' if same else 'DIFFER'}")


if __name__ == "__main__":
    sys.exit(main())
