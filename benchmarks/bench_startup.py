"""Where `up`'s wall time goes: a timeline of its start-up and shutdown, beside a baseline tree.

Runs `formation-sitl up SCENARIO --no-figures --http none` (lockstep) in a child interpreter
whose `engine.children.Child` and tick view are wrapped to note, in wall s from that
interpreter's start: each child's start, its readiness (with the CPU s it had used by then,
from /proc/PID/stat), its exit; the clock's first tick; the stops; up's return. Printed per
milestone for this tree and, with `--baseline-tree DIR` (e.g. `git archive HEAD~3 | tar -x
-C DIR`), for that tree in the same run. CPU s are the robust part on a loaded host; the wall
s are only comparable between runs on a quiet one. Run it in a network namespace of its own
(up binds its fixed ports).

    python benchmarks/bench_startup.py [--scenario scenarios/paper.toml] [--baseline-tree DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
T0 = time.monotonic()


def _cpu_s(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return -1.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def instrumented_up(argv: list[str]) -> int:
    """`up ARGV` in this interpreter with its children and tick view wrapped; the events
    as one JSON line on stdout at the end."""
    import engine.children as children
    import launcher.live as live
    import launcher.up as up

    events: list[dict[str, Any]] = []
    lock = threading.Lock()

    def note(what: str, name: str = "", **extra: Any) -> None:
        with lock:
            events.append({"t_s": round(time.monotonic() - T0, 3), "what": what,
                           "name": name, **extra})

    note("imports done")
    start, on_line = children.Child.start, children.Child._note

    def wrapped_start(self: Any, env: dict[str, str]) -> None:
        note("start", self.name, role=self.role)
        start(self, env)

        def reap(proc: Any = self.proc) -> None:
            proc.wait()
            note("exit", self.name, role=self.role, rc=proc.returncode)

        threading.Thread(target=reap, daemon=True).start()

    def wrapped_note(self: Any, raw: bytes) -> None:
        before = len(self.ready)
        on_line(self, raw)
        if len(self.ready) > before and self.proc is not None:
            note("ready", self.name, role=self.role, cpu_s=_cpu_s(self.proc.pid))

    children.Child.start, children.Child._note = wrapped_start, wrapped_note
    latest = live.LiveView.latest
    seen: list[int] = []

    def wrapped_latest(self: Any) -> Any:
        tick = latest.fget(self)  # type: ignore[attr-defined]
        if tick is not None and not seen:
            seen.append(tick.k)
            note("first tick")
        return tick

    live.LiveView.latest = property(wrapped_latest)  # type: ignore[method-assign]
    rc = up.main(argv)
    note("up returned")
    print(json.dumps(events))
    return rc


def milestones(events: list[dict[str, Any]]) -> dict[str, float]:
    """Wall s of each milestone (the last of a role's readiness lines, the first tick...)
    and CPU s each role had used at readiness (summed over its processes)."""
    out: dict[str, float] = {}
    for e in events:
        role = e.get("role", "")
        if e["what"] in ("imports done", "first tick", "up returned"):
            out[e["what"]] = e["t_s"]
        elif e["what"] == "ready":
            out[f"{role} ready"] = e["t_s"]
            out[f"cpu {role}"] = round(out.get(f"cpu {role}", 0.0) + e["cpu_s"], 2)
        elif e["what"] == "exit" and role in ("vehicle", "clock", "gcs", "router", "warmup"):
            out[f"{role} exit"] = e["t_s"]
    return out


ROWS = ["imports done", "router ready", "warmup ready", "warmup exit", "gcs ready",
        "clock ready", "agent ready", "vehicle ready", "first tick", "vehicle exit",
        "clock exit", "gcs exit", "router exit", "up returned", "cpu warmup", "cpu router",
        "cpu gcs", "cpu clock", "cpu agent", "cpu vehicle"]


def run_tree(tree: Path, scenario: Path) -> dict[str, float]:
    out = Path(tempfile.mkdtemp(prefix="bench_startup_"))
    env = {**os.environ, "PYTHONPATH": str(tree), "PYTHONUNBUFFERED": "1"}
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", str(scenario),
                        "--out", str(out), "--no-figures", "--http", "none"], cwd=tree, env=env,
                       stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    wall = time.perf_counter() - t0
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("[")]
    if p.returncode != 0 or not lines:
        raise SystemExit(f"bench_startup: up from {tree} exited {p.returncode}")
    got = milestones(json.loads(lines[-1]))
    got["wall from outside"] = round(wall, 3)
    return got


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        return instrumented_up(sys.argv[2:])
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "paper.toml")
    ap.add_argument("--baseline-tree", type=Path, default=None)
    args = ap.parse_args()
    trees = [("this tree", ROOT)] + ([("baseline", args.baseline_tree)]
                                     if args.baseline_tree else [])
    results = [run_tree(tree, args.scenario.resolve()) for _, tree in trees]
    print(f"{'milestone (s)':<20}" + "".join(f"{name:>12}" for name, _ in trees))
    for row in [*ROWS, "wall from outside"]:
        print(f"{row:<20}" + "".join(f"{r[row]:>12.2f}" if row in r else f"{'-':>12}"
                                     for r in results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
