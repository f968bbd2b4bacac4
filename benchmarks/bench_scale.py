"""Scale: `sim` and lockstep `up` at 5, 20, 50 and 100 UAVs, the 5-UAV numbers beside.

Formations are generated (scenarios/grid100.toml's sky: a no-fly zone, an early-warning
radar; a grid 600 m apart of N UAVs). For each N, printed:

- `sim` (its UAVs shared over a process per core): wall seconds per simulated second, the
  agents' step compute p50 (report `solve_ms`), the mean number of neighbours a solve kept
  (`DmpcProblem.interacting`), the peak resident memory of the first process plus the
  largest of the other shards' (forked: shared pages count in each);
- lockstep `up` (agents 5 per process, no port flag): wall seconds per simulated second of
  the run (start-up excluded), the peak PSS of all its processes together, and whether its
  safety results and FSM timeline are `sim`'s;
- the same-neighbourhood comparison: a line abreast 1.5 km apart (about 4 neighbours within
  reach) of 5 and of 100 UAVs, step compute p50 and compiled-solve p50, and their ratio;
- `sim` of the 20-UAV grid in one process on one thread, in a process per core, and in one
  process with a thread per core: wall and the ratios to the first, and whether the reports
  are the same (wall-clock fields aside).

Each measurement runs in its own process, one after another.

    python benchmarks/bench_scale.py [--sizes 5,20,50,100] [--sim-s 20] [--up-s 10]
        [--no-up]
"""

from __future__ import annotations

import argparse
import json
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_memory import snapshot  # noqa: E402

from engine.shards import available_cores  # noqa: E402

GRID100 = ROOT / "scenarios" / "grid100.toml"
WALL_KEYS = ("solve_ms", "wall_s")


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


def run_up(path: Path, out: Path) -> dict[str, Any]:
    # no port flag: the default layout must carry any formation size (issue 12)
    argv = [sys.executable, "-m", "formation_sitl_cli", "up", str(path), "--out", str(out),
            "--no-figures", "--agents-per-process", "5"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    peak = 0
    by_kind: dict[str, int] = {"agent": 0, "vehicle": 0, "other": 0}
    while proc.poll() is None:
        sums, _ = snapshot(proc.pid)
        if sum(sums.values()) > peak:
            peak, by_kind = sum(sums.values()), sums
        time.sleep(1.0)
    total_wall = time.perf_counter() - t0
    report_path = out / "report.json"
    report = json.loads(report_path.read_text()) if report_path.exists() else {}
    return {"rc": proc.returncode, "total_wall_s": total_wall,
            "run_wall_s": report.get("wall_s"), "pss_mb": peak / 1024,
            "pss_by_kind_mb": {k: v / 1024 for k, v in by_kind.items()}, "report": report}


# --------------------------------------------------------------------------- main


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--child", nargs="*", help=argparse.SUPPRESS)
    ap.add_argument("--sizes", default="5,20,50,100")
    ap.add_argument("--sim-s", type=float, default=20.0)
    ap.add_argument("--up-s", type=float, default=10.0)
    ap.add_argument("--no-up", action="store_true")
    ap.add_argument("--parts", default="sim,neighbours,cores,up",
                    help="which measurements (default: all)")
    args = ap.parse_args()
    if args.child is not None:
        path, threads, jobs, sample = args.child
        print(json.dumps(child_sim(Path(path), int(threads), int(jobs), int(sample))))
        return 0
    cores = available_cores()
    sizes = [int(x) for x in args.sizes.split(",")]
    tmp = Path(tempfile.mkdtemp(prefix="bench_scale_"))
    print(f"host: {cores} cores; sim {args.sim_s:g} simulated s, up {args.up_s:g} s; "
          f"grid 600 m apart, grid100.toml's threats")

    parts = set(args.parts.split(","))
    if args.no_up:
        parts.discard("up")
    if "sim" in parts:
        sim_table(tmp, sizes, args.sim_s, cores)
    if "neighbours" in parts:
        neighbour_table(tmp, args.sim_s)
    if "cores" in parts:
        cores_line(tmp, args.sim_s, cores)
    if "up" in parts:
        up_table(tmp, sizes, args.up_s, cores)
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


def up_table(tmp: Path, sizes: list[int], up_s: float, cores: int) -> None:
    print(f"\nlockstep up, agents 5 per process, {up_s:g} simulated s")
    print(f"{'UAVs':>5} {'rc':>3} {'run wall s/sim s':>17} {'PSS MB':>8} "
          f"{'agents MB':>10} {'vehicles MB':>12} {'other MB':>9} {'same as sim':>12}")
    for n in sizes:
        path = write(tmp, f"up{n}", scenario_text(n, up_s))
        up = run_up(path, tmp / f"up{n}")
        sim = run_child(str(path), "1", str(cores), "0")["report"]
        rep = up["report"]
        same = all(rep.get(k) == sim[k] for k in ("separation_violations", "nfz_incursions",
                                                 "radar_detections", "comm_violations",
                                                 "min_separation_m", "fsm_timeline"))
        k = up["pss_by_kind_mb"]
        per = (up["run_wall_s"] or float("nan")) / up_s
        print(f"{n:>5} {up['rc']:>3} {per:>17.2f} {up['pss_mb']:>8.0f} {k['agent']:>10.0f} "
              f"{k['vehicle']:>12.0f} {k['other']:>9.0f} {'yes' if same else 'no':>12}")
        if rep.get("deaths"):
            print(f"      {len(rep['deaths'])} deaths, first: {rep['deaths'][0]}")

if __name__ == "__main__":
    sys.exit(main())
