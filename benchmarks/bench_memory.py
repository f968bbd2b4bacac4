"""Memory of a lockstep `up`: proportional set size (PSS) by process kind, agents per process
1 against K in the same run.

For each setting, `formation-sitl up` runs the scenario (default: the paper's, cut to 60 s)
capped at `--speedup` so that the processes can be sampled mid-run; every second the PSS of
each of up's children (/proc/PID/smaps_rollup) is read and the peak of the sum per kind is
kept (agent processes, vehicles, the rest). Printed side by side: agent processes, total
agent PSS, PSS per agent, and the memory each agent beyond a process's first costs:
(PSS of a K-agent process - PSS of a 1-agent process) / (K - 1).

    python benchmarks/bench_memory.py [--scenario scenarios/paper.toml] [--per-process 5]
        [--duration-s 60] [--speedup 3]

With `--processes [--baseline-tree DIR]`: the start-up footprint of single processes
instead, each started on its own (with a zenoh router) and measured once it printed its
readiness lines: a lockstep vehicle process hosting 1, 10 and 25 vehicles (grid100's) and
a lockstep agent process hosting 1 and 5 agents (the paper's): PSS (MB) and the wall s to
readiness. With `--baseline-tree`, each also run from that source tree (PYTHONPATH; e.g. an
export of the previous commit: `git archive HEAD~1 | tar -x -C DIR`), printed beside.
Run it in a network namespace of its own (the agents bind their default MAVLink ports).
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vehicle_sim.testing import free_port_block, free_tcp_port, free_udp_port  # noqa: E402


def pss_kb(pid: int) -> int:
    try:
        text = Path(f"/proc/{pid}/smaps_rollup").read_text()
    except OSError:
        return 0
    m = re.search(r"^Pss:\s+(\d+) kB", text, re.M)
    return int(m.group(1)) if m else 0


def uss_kb(pid: int) -> int:
    """Private (unshared) memory of `pid`: unlike PSS, not lowered by other processes that
    map the same libraries."""
    try:
        text = Path(f"/proc/{pid}/smaps_rollup").read_text()
    except OSError:
        return 0
    return sum(int(m) for m in re.findall(r"^Private_(?:Clean|Dirty):\s+(\d+) kB", text, re.M))


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def children(pid: int) -> list[int]:
    out = []
    for p in os.listdir("/proc"):
        if not p.isdigit():
            continue
        try:
            stat = Path(f"/proc/{p}/stat").read_text()
        except OSError:
            continue
        if int(stat[stat.rindex(")") + 2:].split()[1]) == pid:
            out.append(int(p))
    return out


def kind(cmd: str) -> str:
    if " agent " in f" {cmd} " and "--warmup" not in cmd:
        return "agent"
    if " vehicle " in f" {cmd} ":
        return "vehicle"
    return "other"


def snapshot(pid: int) -> tuple[dict[str, int], dict[int, int]]:
    """PSS (kB) of process `pid` and its children now: summed by kind, and of each agent
    process by pid."""
    sums = {"agent": 0, "vehicle": 0, "other": pss_kb(pid)}
    agents: dict[int, int] = {}
    for c in children(pid):
        k, kb = kind(cmdline(c)), pss_kb(c)
        sums[k] += kb
        if k == "agent":
            agents[c] = kb
    return sums, agents


def run(scenario: Path, per_process: int, speedup: float) -> dict[str, Any]:
    out = Path(tempfile.mkdtemp(prefix="bench_memory_"))
    n = len(re.findall(r"(?m)^\[\[vehicles\]\]", scenario.read_text())) or 5
    argv = [sys.executable, "-m", "formation_sitl_cli", "up", str(scenario), "--out",
            str(out / "run"), "--no-figures", "--speedup", f"{speedup:g}",
            "--agents-per-process", str(per_process),
            "--gcs-port", str(free_udp_port()), "--relay-port", str(free_udp_port()),
            "--api-base-port", str(free_port_block(n)), "--zenoh-port", str(free_tcp_port())]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    peak: dict[str, int] = {"agent": 0, "vehicle": 0, "other": 0}
    agent_peak: dict[int, int] = {}  # pid -> its peak PSS (kB)
    while proc.poll() is None:
        sums, agents = snapshot(proc.pid)
        for c, kb in agents.items():
            agent_peak[c] = max(agent_peak.get(c, 0), kb)
        for k, v in sums.items():
            peak[k] = max(peak[k], v)
        time.sleep(1.0)
    agent_procs = len(agent_peak)
    per_agent_proc = list(agent_peak.values())
    return {"per_process": per_process, "rc": proc.returncode, "agent_processes": agent_procs,
            "agent_process_pss_mb": [round(x / 1024, 1) for x in per_agent_proc],
            "peak_mb": {k: round(v / 1024, 1) for k, v in peak.items()}, "agents": n}


@dataclass(frozen=True)
class Footprint:
    pss_mb: float
    uss_mb: float
    ready_s: float


def start_router(tree: Path, env: dict[str, str]) -> tuple[subprocess.Popen[str], str]:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "formation_sitl_cli", "router", "--listen",
                             endpoint], cwd=tree, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    assert proc.stdout is not None
    for line in proc.stdout:
        if '"ready"' in line:
            return proc, endpoint
    raise RuntimeError("the zenoh router did not start")


def stop(proc: subprocess.Popen[str]) -> None:
    proc.terminate()
    try:
        proc.wait(10.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def footprint(tree: Path, args: list[str], ready_lines: int) -> Footprint:
    """PSS of `formation-sitl ARGS --zenoh-connect R` from source tree `tree`, once it
    printed `ready_lines` readiness lines (and a second more to settle)."""
    env = {**os.environ, "PYTHONPATH": str(tree), "PYTHONUNBUFFERED": "1"}
    router, endpoint = start_router(tree, env)
    try:
        t0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-m", "formation_sitl_cli", *args,
                                 "--zenoh-connect", endpoint], cwd=tree, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        assert proc.stdout is not None
        seen = 0
        for line in proc.stdout:
            seen += line.startswith("{") and '"ready"' in line
            if seen >= ready_lines:
                break
        ready_s = time.perf_counter() - t0
        if seen < ready_lines:
            raise RuntimeError(f"{' '.join(args)}: exited before it was ready")
        time.sleep(1.0)
        kb, private_kb = pss_kb(proc.pid), uss_kb(proc.pid)
        stop(proc)
        return Footprint(round(kb / 1024, 1), round(private_kb / 1024, 1), round(ready_s, 2))
    finally:
        stop(router)


def process_rows() -> list[tuple[str, list[str], int]]:
    grid = str(ROOT / "scenarios" / "grid100.toml")
    paper = str(ROOT / "scenarios" / "paper.toml")
    rows = [(f"vehicle --count {k}", ["vehicle", "--id", "1", "--count", str(k), "--scenario",
                                      grid, "--lockstep", "--duration", "10"], 1)
            for k in (1, 10, 25)]
    rows += [(f"agent --count {k}", ["agent", "--id", "1", "--count", str(k), "--scenario",
                                     paper, "--lockstep", "--zenoh-mode", "client"], k)
             for k in (1, 5)]
    return rows


def processes_main(baseline: Path | None) -> int:
    trees = [("this tree", ROOT)] + ([("baseline", baseline)] if baseline else [])
    head = "".join(f" {name + ' PSS MB':>20} {'USS MB':>7} {'ready s':>8}"
                   for name, _ in trees)
    print(f"{'process':<20}{head}")
    for name, args, ready in process_rows():
        cells = [footprint(tree, args, ready) for _, tree in trees]
        print(f"{name:<20}" + "".join(f" {f.pss_mb:>20.1f} {f.uss_mb:>7.1f} {f.ready_s:>8.2f}"
                                      for f in cells))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--processes", action="store_true",
                    help="single processes' start-up PSS instead of up runs")
    ap.add_argument("--baseline-tree", type=Path, default=None,
                    help="with --processes: also from this source tree, side by side")
    ap.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "paper.toml")
    ap.add_argument("--per-process", type=int, default=5)
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--speedup", type=float, default=3.0)
    args = ap.parse_args()
    if args.processes:
        return processes_main(args.baseline_tree)
    text = re.sub(r"(?m)^duration_s = .*$", f"duration_s = {args.duration_s:.1f}",
                  args.scenario.read_text())
    scen = Path(tempfile.mkdtemp(prefix="bench_memory_")) / args.scenario.name
    scen.write_text(text)
    rows = [run(scen, 1, args.speedup), run(scen, args.per_process, args.speedup)]
    print(f"{'agents/process':>15} {'rc':>3} {'agent procs':>11} {'agent PSS MB':>13} "
          f"{'per agent MB':>13} {'vehicles MB':>12} {'other MB':>9}")
    for r in rows:
        total = r["peak_mb"]["agent"]
        print(f"{r['per_process']:>15} {r['rc']:>3} {r['agent_processes']:>11} {total:>13.0f} "
              f"{total / r['agents']:>13.0f} {r['peak_mb']['vehicle']:>12.0f} "
              f"{r['peak_mb']['other']:>9.0f}")
    one, many = rows
    if one["agent_process_pss_mb"] and many["agent_process_pss_mb"] and args.per_process > 1:
        single = sum(one["agent_process_pss_mb"]) / len(one["agent_process_pss_mb"])
        big = max(many["agent_process_pss_mb"])
        print(f"each agent beyond a process's first: "
              f"{(big - single) / (args.per_process - 1):.0f} MB "
              f"(a {args.per_process}-agent process {big:.0f} MB, a 1-agent process "
              f"{single:.0f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
