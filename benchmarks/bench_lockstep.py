"""Lockstep `up` against `sim`, one after the other in the same run: wall time and sameness.

For the scenario (default the paper's): `formation-sitl sim --no-figures`, then
`formation-sitl up --no-figures` (lockstep, uncapped), both timed from the outside as a user
would (process start to exit: start-up, numba cache load, the run, the report). Printed side
by side with the ratio (the bar: up at most 2x sim), the clock's per-step wall time, and
whether the two reports and trajectories are the same (they must be, bit for bit). With
`--load N`, N busy-loop processes spin during both runs (a loaded host: the wall times grow,
the results must not change).

    python benchmarks/bench_lockstep.py [--scenario scenarios/paper.toml] [--load 2]
        [--repeat 1] [--json out.json]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vehicle_sim.testing import free_port_block, free_tcp_port, free_udp_port  # noqa: E402
from wire.runfile import load_record  # noqa: E402

HOST_KEYS = {"wall_s", "solve_ms", "processes", "agents", "vehicle_counters", "clock",
             "deaths", "mode", "lockstep", "speedup", "network", "interrupted", "layout"}


@contextlib.contextmanager
def busy(n: int) -> Iterator[None]:
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield
    finally:
        for p in procs:
            p.kill()
            p.wait()


def timed(argv: list[str]) -> tuple[float, int]:
    t0 = time.perf_counter()
    p = subprocess.run(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0, p.returncode


def one(scenario: Path, tmp: Path, k: int) -> dict[str, Any]:
    cli = [sys.executable, "-m", "formation_sitl_cli"]
    sim_out, up_out = tmp / f"sim{k}", tmp / f"up{k}"
    sim_s, sim_rc = timed([*cli, "sim", str(scenario), "--out", str(sim_out), "--no-figures"])
    ports = ["--gcs-port", str(free_udp_port()), "--relay-port", str(free_udp_port()),
             "--api-base-port", str(free_port_block(len(load_ids(scenario)))),
             "--zenoh-port", str(free_tcp_port())]
    up_s, up_rc = timed([*cli, "up", str(scenario), "--out", str(up_out), "--no-figures",
                         *ports])
    differ, same_states = compare_runs(sim_out, up_out)
    b = json.loads((up_out / "report.json").read_text())
    return {"sim_wall_s": sim_s, "up_wall_s": up_s, "ratio": up_s / sim_s,
            "sim_rc": sim_rc, "up_rc": up_rc, "report_fields_differing": differ,
            "trajectories_bit_for_bit": same_states,
            "clock_step_wall_ms": b.get("clock", {}).get("step_wall_ms")}


def compare_runs(sim_out: Path, up_out: Path) -> tuple[list[str], bool]:
    """The report fields (host measurements aside) in which two run directories differ, and
    whether their trajectories are the same bit for bit."""
    a = json.loads((sim_out / "report.json").read_text())
    b = json.loads((up_out / "report.json").read_text())
    differ = sorted(k for k in (set(a) | set(b)) - HOST_KEYS if a.get(k) != b.get(k))
    ra, rb = load_record(sim_out / "trajectories.npz"), load_record(up_out / "trajectories.npz")
    same_states = ra.states.shape == rb.states.shape and bool(
        np.array_equal(ra.states, rb.states, equal_nan=True))
    return differ, same_states


def load_ids(scenario: Path) -> list[int]:
    from formation_core.scenario import load_scenario

    return list(load_scenario(scenario).ids)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "paper.toml")
    ap.add_argument("--load", type=int, default=0, help="busy-loop processes during the runs")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as d, busy(args.load):
        subprocess.run([sys.executable, "-m", "formation_sitl_cli", "sim", str(args.scenario),
                        "--out", str(Path(d) / "warm"), "--no-figures"], cwd=ROOT,
                       stdout=subprocess.DEVNULL, check=False)  # the numba cache, once
        for k in range(args.repeat):
            rows.append(one(args.scenario, Path(d), k))
    print(f"{args.scenario.name}, {args.load} busy loop(s):")
    print(f"{'run':>3} {'sim s':>7} {'up s':>7} {'up/sim':>6} {'step ms p50':>11} "
          f"{'p95':>6}  same report  same tracks")
    for k, r in enumerate(rows):
        step = r["clock_step_wall_ms"] or {}
        print(f"{k:>3} {r['sim_wall_s']:7.1f} {r['up_wall_s']:7.1f} {r['ratio']:6.2f} "
              f"{step.get('p50', float('nan')):11.1f} {step.get('p95', float('nan')):6.1f}  "
              f"{'yes' if not r['report_fields_differing'] else r['report_fields_differing']}"
              f"  {'yes' if r['trajectories_bit_for_bit'] else 'NO'}")
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2))
    ok = all(not r["report_fields_differing"] and r["trajectories_bit_for_bit"] for r in rows)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
