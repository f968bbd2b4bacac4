"""What writing `run.mcap` costs: `python benchmarks/bench_mcap.py RUN_DIR [RUN_DIR ...]`.

For each run directory (written by `sim` or `up`): the record from its trajectories.npz,
then the wall time of wire.runmcap.write_mcap and the file's size, beside the time of
writing the same record's trajectories.npz (wire.runfile.save_record) in the same run.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

from formation_core.scenario import load_scenario
from wire.runfile import load_record, save_record
from wire.runmcap import write_mcap


def bench(run: Path, repeat: int = 3) -> str:
    record = load_record(run / "trajectories.npz")
    scenario = load_scenario(run / "scenario.toml")
    with tempfile.TemporaryDirectory() as tmp:
        mcap_s, npz_s = [], []
        for _ in range(repeat):
            t0 = time.perf_counter()
            path = write_mcap(Path(tmp) / "bench.mcap", record, scenario)
            mcap_s.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            npz = save_record(record, Path(tmp) / "baseline.npz")  # a temporary copy
            npz_s.append(time.perf_counter() - t0)
        size, npz_size = path.stat().st_size, npz.stat().st_size
    T, n = record.states.shape[:2]
    return (f"{scenario.name}: {n} UAVs x {T} samples: run.mcap {min(mcap_s):.2f} s "
            f"(best of {repeat}), {size / 1e6:.1f} MB; trajectories.npz {min(npz_s):.2f} s, "
            f"{npz_size / 1e6:.1f} MB")


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__.splitlines()[0], file=sys.stderr)
        return 2
    for run in argv:
        print(bench(Path(run)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
