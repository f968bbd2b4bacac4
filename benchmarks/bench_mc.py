"""`formation-sitl mc` with 1 worker, then with 2, one after the other: runs per minute.

The same study (scenario, seed, N runs) into two fresh directories, timed from the outside
(process start to exit: pool start-up, numba cache load, the runs, the certificate). Printed
side by side with the ratio; the bar for a 2-core host: 2 workers give at least 1.8x the runs
per minute of 1. Each run is single-threaded (one `sim`). Also checks that both studies
stored the same reports (wall-clock fields aside).

    python benchmarks/bench_mc.py [--scenario scenarios/paper.toml] [--runs 6]
        [--duration-s 60] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HOST_KEYS = {"solve_ms", "wall_s", "host"}


def reports(out: Path) -> dict[int, dict]:
    with sqlite3.connect(out / "mc.sqlite") as db:
        rows = db.execute("SELECT run, report FROM runs ORDER BY run").fetchall()
    return {r: {k: v for k, v in json.loads(t).items() if k not in HOST_KEYS} for r, t in rows}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "paper.toml")
    ap.add_argument("--runs", type=int, default=6)
    ap.add_argument("--duration-s", type=float, default=60.0,
                    help="cut the scenario to this many simulated seconds (0: as it is)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        scen = Path(tmp) / "scenario.toml"
        text = args.scenario.read_text()
        if args.duration_s > 0:
            import re

            text = re.sub(r"(?m)^duration_s = .*$", f"duration_s = {args.duration_s:g}", text,
                          count=1)
        scen.write_text(text)
        rows = {}
        for workers in (1, 2):
            out = Path(tmp) / f"w{workers}"
            t0 = time.perf_counter()
            p = subprocess.run([sys.executable, "-m", "formation_sitl_cli", "mc", str(scen),
                                "--runs", str(args.runs), "--out", str(out), "--workers",
                                str(workers), "--no-figures"], cwd=ROOT, capture_output=True,
                               text=True)
            wall = time.perf_counter() - t0
            if p.returncode not in (0, 4):
                print(p.stderr, file=sys.stderr)
                return 1
            rows[workers] = {"wall_s": round(wall, 2),
                             "runs_per_min": round(args.runs / wall * 60.0, 2)}
            rows[workers]["reports"] = reports(out)
        same = rows[1].pop("reports") == rows[2].pop("reports")
    ratio = rows[2]["runs_per_min"] / rows[1]["runs_per_min"]
    print(f"mc {args.scenario.name} ({args.duration_s:g} s), {args.runs} runs")
    print(f"{'workers':>8} {'wall s':>8} {'runs/min':>9}")
    for w, r in rows.items():
        print(f"{w:>8} {r['wall_s']:>8.1f} {r['runs_per_min']:>9.2f}")
    print(f"speed-up 2 vs 1 workers: {ratio:.2f}x (bar >= 1.8x); same reports: {same}")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "ratio": ratio, "same": same}, indent=2))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
