"""Benchmark: one `formation-sitl vehicle --count K` process keeps K vehicles on schedule.

Starts `--count 50` (default) at the default telemetry rates (10 Hz position/attitude/HUD,
1 Hz heartbeat) in real time, listens on the shared ground-station port with kernel receive
timestamps, and prints per-message mean / p5 / p95 periods relative to nominal and the
process's CPU share (from /proc). Baseline in the same run: the same measurement with a
single vehicle, which shows the machine's own wake-up jitter. Exits 1 if a mean or median
period is outside nominal ±10% (the p5/p95 tails are printed next to the baseline's: on a
loaded 2-core VM they are set by scheduling latency, not by the number of vehicles).

    python benchmarks/bench_vehicles.py [--count 50] [--seconds 10]
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
import tempfile
import time
from pathlib import Path

from vehicle_sim.messages import mavlink
from vehicle_sim.testing import (
    VehicleProcess,
    arrival_times,
    free_port_block,
    period_stats,
    write_scenario,
)

M = mavlink
CHECKED = (
    ("HEARTBEAT", M.MAVLINK_MSG_ID_HEARTBEAT, 1.0),
    ("GLOBAL_POSITION_INT", M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0.1),
    ("ATTITUDE", M.MAVLINK_MSG_ID_ATTITUDE, 0.1),
    ("SYS_STATUS", M.MAVLINK_MSG_ID_SYS_STATUS, 0.5),
)
TOLERANCE = 0.10


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process from /proc/<pid>/stat."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def measure(count: int, seconds: float, scenario: Path) -> tuple[dict[str, dict[str, float]],
                                                                float]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    api_base = free_port_block(count)  # nobody listens there: the sends still cost
    proc = VehicleProcess(["--id", "1", "--count", str(count), "--scenario", str(scenario),
                           "--gcs-url", f"udpout:127.0.0.1:{port}",
                           "--api-url", f"udpout:127.0.0.1:{api_base}"])
    try:
        warm = arrival_times(sock, 2.0)  # start-up (imports, first sends)
        if not warm:
            raise RuntimeError(f"no telemetry from the vehicle process:\n{proc.stderr()}")
        cpu0, t0 = cpu_seconds(proc.pid), time.monotonic()
        times = arrival_times(sock, seconds)
        cpu = (cpu_seconds(proc.pid) - cpu0) / (time.monotonic() - t0)
    finally:
        proc.stop()
        sock.close()
    stats = {name: period_stats(times, mid, nominal) for name, mid, nominal in CHECKED}
    for name, st in stats.items():
        if st["senders"] != count:
            raise RuntimeError(f"{name}: heard {st['senders']} of {count} vehicles")
    return stats, cpu


def report(label: str, stats: dict[str, dict[str, float]], cpu: float) -> bool:
    ok = True
    print(f"{label}: process CPU {100 * cpu:.1f}% of one core")
    for name, _mid, nominal in CHECKED:
        st = stats[name]
        good = all(1 - TOLERANCE <= st[k] <= 1 + TOLERANCE for k in ("mean", "median"))
        ok &= good
        ms = {k: st[k] * nominal * 1000 for k in ("mean", "median", "p5", "p95")}
        print(f"  {name:<20} nominal {nominal * 1000:5.0f} ms  n={st['n']:5d}  "
              f"mean {ms['mean']:7.2f}  median {ms['median']:7.2f}  p5 {ms['p5']:7.2f}  "
              f"p95 {ms['p95']:7.2f}  within ±10%: {100 * st['within10']:5.1f}%  "
              f"{'ok' if good else 'FAIL'}")
    return ok


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        scenario = write_scenario(Path(tmp) / "bench.toml", args.count)
        base, base_cpu = measure(1, args.seconds, scenario)
        stats, cpu = measure(args.count, args.seconds, scenario)
    print(f"loadavg {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    report("baseline, --count 1", base, base_cpu)
    ok = report(f"--count {args.count}", stats, cpu)
    print(f"CPU per vehicle: {100 * cpu / args.count:.2f}% "
          f"(single vehicle process: {100 * base_cpu:.2f}%)")
    print("PASS" if ok else "FAIL: a mean or median period is outside nominal ±10%")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
