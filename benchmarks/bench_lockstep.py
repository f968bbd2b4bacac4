"""Lockstep `up` against `sim`, one after the other in the same run: wall time and sameness.

For the scenario (default the paper's): `formation-sitl sim --no-figures`, then
`formation-sitl up --no-figures` (lockstep, uncapped), both timed from the outside as a user
would (process start to exit: start-up, numba cache load, the run, the report). Printed side
by side with the ratio (the bar: up at most 2x sim), the clock's per-step wall time, and
whether the two reports and trajectories are the same (they must be, bit for bit). With
`--load N`, N busy-loop processes spin during both runs (a loaded host: the wall times grow,
the results must not change). With `--insecure-too`, each `up` (mutual TLS and access
control, the default) and the same `up --insecure-mesh` (plain TCP) run back to back, in
turns first: the cost of the mesh's security (the bar: at most 10 %).

    python benchmarks/bench_lockstep.py [--scenario scenarios/paper.toml] [--load 2]
        [--repeat 1] [--insecure-too] [--json out.json]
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
from wire.rundir import RUN_FACT_KEYS  # noqa: E402
from wire.runfile import load_record  # noqa: E402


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


def one(scenario: Path, tmp: Path, k: int, insecure_too: bool = False) -> dict[str, Any]:
    cli = [sys.executable, "-m", "formation_sitl_cli"]
    sim_out = tmp / f"sim{k}"
    sim_s, sim_rc = timed([*cli, "sim", str(scenario), "--out", str(sim_out), "--no-figures"])
    row: dict[str, Any] = {"sim_wall_s": sim_s, "sim_rc": sim_rc}
    runs: list[tuple[str, list[str]]] = [("up", [])]
    if insecure_too:  # which goes first alternates: neither gains from the other's warm cache
        runs.insert(k % 2, ("up_plain", ["--insecure-mesh"]))
    for name, flags in runs:
        up_out = tmp / f"{name}{k}"
        ports = ["--gcs-port", str(free_udp_port()), "--relay-port", str(free_udp_port()),
                 "--api-base-port", str(free_port_block(len(load_ids(scenario)))),
                 "--zenoh-port", str(free_tcp_port())]
        up_s, up_rc = timed([*cli, "up", str(scenario), "--out", str(up_out), "--no-figures",
                             *ports, *flags])
        differ, same_states = compare_runs(sim_out, up_out)
        b = json.loads((up_out / "report.json").read_text())
        row |= {f"{name}_wall_s": up_s, f"{name}_rc": up_rc,
                f"{name}_fields_differing": differ, f"{name}_bit_for_bit": same_states,
                f"{name}_step_wall_ms": b.get("clock", {}).get("step_wall_ms")}
    row["ratio"] = row["up_wall_s"] / sim_s
    if insecure_too:
        row["tls_cost"] = row["up_wall_s"] / row["up_plain_wall_s"] - 1.0
    return row


def compare_runs(sim_out: Path, up_out: Path) -> tuple[list[str], bool]:
    """The report fields (host measurements aside) in which two run directories differ, and
    whether their trajectories are the same bit for bit."""
    a = json.loads((sim_out / "report.json").read_text())
    b = json.loads((up_out / "report.json").read_text())
    differ = sorted(k for k in (set(a) | set(b)) - RUN_FACT_KEYS if a.get(k) != b.get(k))
    ra, rb = load_record(sim_out / "trajectories.npz"), load_record(up_out / "trajectories.npz")
    same_states = ra.states.shape == rb.states.shape and bool(
        np.array_equal(ra.states, rb.states, equal_nan=True))
    return differ, same_states


def _same(row: dict[str, Any], what: str) -> str:
    """'yes', or what differs, for up (and up --insecure-mesh) against sim."""
    out = []
    for name in ("up", "up_plain"):
        if f"{name}_wall_s" not in row:
            continue
        v = row[f"{name}_{what}"]
        out.append(("yes" if not v else str(v)) if what == "fields_differing"
                   else ("yes" if v else "NO"))
    return "/".join(out)


def load_ids(scenario: Path) -> list[int]:
    from formation_core.scenario import load_scenario

    return list(load_scenario(scenario).ids)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "paper.toml")
    ap.add_argument("--load", type=int, default=0, help="busy-loop processes during the runs")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--insecure-too", action="store_true",
                    help="each up again with --insecure-mesh, back to back: TLS's cost")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as d, busy(args.load):
        subprocess.run([sys.executable, "-m", "formation_sitl_cli", "sim", str(args.scenario),
                        "--out", str(Path(d) / "warm"), "--no-figures"], cwd=ROOT,
                       stdout=subprocess.DEVNULL, check=False)  # the numba cache, once
        for k in range(args.repeat):
            rows.append(one(args.scenario, Path(d), k, args.insecure_too))
    print(f"{args.scenario.name}, {args.load} busy loop(s):")
    plain = f" {'plain s':>7} {'TLS cost':>8}" if args.insecure_too else ""
    print(f"{'run':>3} {'sim s':>7} {'up s':>7} {'up/sim':>6}{plain} {'step ms p50':>11} "
          f"{'p95':>6}  same report  same tracks")
    for k, r in enumerate(rows):
        step = r["up_step_wall_ms"] or {}
        cost = (f" {r['up_plain_wall_s']:7.1f} {100 * r['tls_cost']:+7.1f}%"
                if args.insecure_too else "")
        print(f"{k:>3} {r['sim_wall_s']:7.1f} {r['up_wall_s']:7.1f} {r['ratio']:6.2f}{cost} "
              f"{step.get('p50', float('nan')):11.1f} {step.get('p95', float('nan')):6.1f}  "
              f"{_same(r, 'fields_differing')}  {_same(r, 'bit_for_bit')}")
    if args.insecure_too:
        tls = sum(r["up_wall_s"] for r in rows)
        plain_s = sum(r["up_plain_wall_s"] for r in rows)
        print(f"TLS cost over {len(rows)} pair(s): {tls:.1f} s against {plain_s:.1f} s plain "
              f"({100 * (tls / plain_s - 1):+.1f} %)")
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2))
    ok = all(not r[f"{n}_fields_differing"] and r[f"{n}_bit_for_bit"] for r in rows
             for n in ("up", "up_plain") if f"{n}_wall_s" in r)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
