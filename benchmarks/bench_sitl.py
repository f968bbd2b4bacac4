"""`formation-sitl up --realtime` on the paper scenario at increasing --speedup: mesh latency,
deadlines (the free-running mode; lockstep, the default, has none to miss).

For each speedup, one real `formation-sitl up` (embedded router, ground station, 5 agents,
5 vehicles; free ports; --no-figures), then from its outputs:

- **plan publish -> receive latency** (wall ms), from the agents' jsonl logs: every step
  logs ``seq`` and ``pub_mono_s`` (time.monotonic() just before ``Mesh.publish``) and
  ``rx`` = {sender: [seq, rx_monotonic_s]} for each sender whose plan the step's poll
  delivered (rx = time.monotonic() when the receiver's zenoh callback got the sample,
  before decoding). CLOCK_MONOTONIC is one clock for all processes of a machine, so
  ``rx - pub`` of the same (sender, seq) is the transport latency, agent to router to
  agent, including the receiver waiting for its GIL while it solves. The plan then waits in
  the mesh queue for the receiver's next control step (up to one period); that is not in it.
- **same-run baseline for the latency**: this process subscribes to the same router with a
  bare zenoh session (no solver, nothing else to do) and timestamps every plan the same
  way, joined with the publishers' ``pub_mono_s``.
- **control loop**: deadline misses summed over the agents (a step whose setpoint left more
  than one control period after the step was due, or a skipped step), ``late_s`` (simulated
  seconds a step started after it was due) p50 / p99 / max pooled over agents and steps,
  and the DMPC step time p50 (``solve_ms``).
- **same-run baseline for the step time**: `formation-sitl sim` of the same scenario in
  one process (no sockets, no other process competing for the cores), run first.

Speedup 1 runs a shortened copy of the scenario (--short-s, default 60 s: 60 s of wall time
instead of 200). Higher speedups continue until the deadline-miss rate exceeds
--stop-miss-rate, or the list ends. One SITL at a time: run this on an otherwise idle machine.

    /work/venv/bin/python benchmarks/bench_sitl.py [--speedups 1,5,10,15,20,25,30]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from formation_core.errors import PayloadError
from formation_core.scenario import load_scenario
from vehicle_sim.testing import free_port_block, free_tcp_port, free_udp_port
from wire.keys import all_plans_key
from wire.plan_codec import decode_plan
from wire.session import session_config, undeclare_all

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper.toml"


# --------------------------------------------------------------------------- side subscriber


class SideSubscriber:
    """A bare zenoh client on the run's router: (sender, seq) -> first rx monotonic time."""

    def __init__(self, endpoint: str, formation_id: str, config_file: Path | None = None
                 ) -> None:
        """`config_file`: the run's observer certificate (OUT/keys/observer.json5)."""
        self.endpoint, self.fid, self.config_file = endpoint, formation_id, config_file
        self.rx: dict[tuple[int, int], float] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.error: str | None = None

    def _on_sample(self, sample: zenoh.Sample) -> None:
        rx = time.monotonic()  # before decoding, as the agents' mesh does
        try:
            plan = decode_plan(sample.payload.to_bytes())
        except PayloadError:
            return
        key = (plan.sender, plan.seq)
        with self._lock:
            self.rx.setdefault(key, rx)

    def _run(self) -> None:
        conf = session_config("client", config_file=self.config_file, connect=[self.endpoint],
                              plan_queue=False, connect_timeout_ms=30000)
        try:
            with zenoh.open(conf) as session:
                sub = session.declare_subscriber(all_plans_key(self.fid), self._on_sample)
                self._stop.wait()
                undeclare_all([sub])
        except Exception as exc:  # reported, never fatal: the baseline is then missing
            self.error = str(exc)

    def start(self) -> SideSubscriber:
        self._thread.start()
        return self

    def stop(self) -> dict[tuple[int, int], float]:
        self._stop.set()
        self._thread.join(15)
        with self._lock:
            return dict(self.rx)


# --------------------------------------------------------------------------- one run


def _shortened(duration_s: float, directory: Path) -> Path:
    text = re.sub(r"(?m)^duration_s = .*$", f"duration_s = {duration_s:.1f}",
                  PAPER.read_text())
    path = directory / f"paper_{duration_s:g}s.toml"
    path.write_text(text)
    assert load_scenario(path).duration_s == duration_s
    return path


def _wait_lines(paths: list[Path], needle: str, proc: subprocess.Popen, timeout_s: float
                ) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        if all(p.exists() and needle in p.read_text(errors="replace") for p in paths):
            return True
        time.sleep(0.1)
    return False


def run_up(scenario: Path, speedup: float, out: Path, ids: list[int]) -> dict[str, Any]:
    gcs, relay, zport = free_udp_port(), free_udp_port(), free_tcp_port()
    api = free_port_block(len(ids))
    argv = [sys.executable, "-m", "formation_sitl_cli", "up", str(scenario), "--out", str(out),
            "--realtime", "--allow-late", "--speedup", f"{speedup:g}", "--no-figures",
            "--gcs-port", str(gcs),
            "--relay-port", str(relay), "--api-base-port", str(api), "--zenoh-port",
            str(zport)]
    duration = load_scenario(scenario).duration_s
    log = (out.parent / f"{out.name}.log").open("w")
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, start_new_session=True)
    log.close()
    side = None
    try:
        # the router is up once the agents are connected: subscribe before the vehicles start
        agent_logs = [out / "logs" / f"agent{i}.log" for i in ids]
        if _wait_lines(agent_logs, "mesh open", proc, 120):
            side = SideSubscriber(f"tls/127.0.0.1:{zport}", load_scenario(scenario).name,
                                  out / "keys" / "observer.json5")
            side.start()
        proc.wait(timeout=duration / speedup + 180)
    finally:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, 15)
            proc.wait(20)
        side_rx = side.stop() if side is not None else {}
    report = json.loads((out / "report.json").read_text())
    return {"report": report, "side_rx": side_rx, "side_error": side and side.error,
            "returncode": proc.returncode}


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def analyse(out: Path, ids: list[int], run: dict[str, Any], dt_s: float) -> dict[str, Any]:
    logs = {}
    for i in ids:
        rows = []
        with contextlib.suppress(OSError):
            for line in (out / "logs" / f"agent{i}.jsonl").read_text().splitlines():
                with contextlib.suppress(json.JSONDecodeError):
                    rows.append(json.loads(line))
        logs[i] = rows
    pub = {(i, r["seq"]): r["pub_mono_s"] for i, rows in logs.items() for r in rows
           if "pub_mono_s" in r}
    lat_ms = [1000.0 * (rx - pub[(int(s), seq)])
              for rows in logs.values() for r in rows
              for s, (seq, rx) in r.get("rx", {}).items() if (int(s), seq) in pub]
    side_ms = [1000.0 * (rx - pub[key]) for key, rx in run["side_rx"].items() if key in pub]
    late = [r["late_s"] for rows in logs.values() for r in rows]
    solve = [r["solve_ms"] for rows in logs.values() for r in rows]
    agents = run["report"].get("agents", {})
    misses = sum(a["deadline_misses"] for a in agents.values())
    steps = sum(a["steps"] for a in agents.values())
    rep = run["report"]
    return {
        "returncode": run["returncode"], "wall_s": rep.get("wall_s"),
        "steps": steps, "deadline_misses": misses,
        "miss_rate": misses / max(steps + misses, 1),
        "late_s_p50": _pct(late, 50), "late_s_p99": _pct(late, 99),
        "late_s_max": max(late) if late else float("nan"),
        "late_wall_ms_max": 1000.0 * max(late) / run["speedup"] if late else float("nan"),
        "solve_ms_p50": _pct(solve, 50), "solve_ms_p99": _pct(solve, 99),
        "latency_ms": {"n": len(lat_ms), "p50": _pct(lat_ms, 50), "p99": _pct(lat_ms, 99),
                       "max": max(lat_ms) if lat_ms else float("nan")},
        "side_latency_ms": {"n": len(side_ms), "p50": _pct(side_ms, 50),
                            "p99": _pct(side_ms, 99),
                            "max": max(side_ms) if side_ms else float("nan")},
        "separation_violations": rep.get("separation_violations"),
        "min_separation_m": rep.get("min_separation_m"),
        "fsm": [f"{t['from']}>{t['to']} {t['event']} ({t['t_s']:g})"
                for t in rep.get("fsm_timeline", [])],
        "dt_s": dt_s,
    }


def sim_baseline(tmp: Path) -> dict[str, Any]:
    out = tmp / "sim"
    subprocess.run([sys.executable, "-m", "formation_sitl_cli", "sim", str(PAPER), "--out",
                    str(out), "--no-figures"], cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    rep = json.loads((out / "report.json").read_text())
    return {"solve_ms_p50": rep["solve_ms"]["p50"], "solve_ms_p95": rep["solve_ms"]["p95"],
            "wall_s": rep.get("wall_s")}


def _fmt(x: float | None, spec: str = ".1f") -> str:
    return "-" if x is None or x != x else format(x, spec)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--speedups", default="1,5,10,15,20,25,30")
    ap.add_argument("--short-s", type=float, default=60.0,
                    help="scenario duration for speedups below 5 (default 60 s)")
    ap.add_argument("--stop-miss-rate", type=float, default=0.05,
                    help="stop after a speedup missing more than this share of steps")
    ap.add_argument("--out", type=Path, default=None, help="keep the runs here")
    ap.add_argument("--json", type=Path, default=None, help="write the results as JSON")
    args = ap.parse_args(argv)
    speedups = [float(s) for s in args.speedups.split(",")]
    sc = load_scenario(PAPER)
    ids = list(sc.ids)
    print(f"loadavg {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; scenario "
          f"{sc.name}, {len(ids)} UAVs, dt {sc.dt_s:g} s")
    with tempfile.TemporaryDirectory(prefix="bench_sitl_") as td:
        tmp = args.out or Path(td)
        tmp.mkdir(parents=True, exist_ok=True)
        base = sim_baseline(tmp)
        print(f"baseline sim (one process, same scenario): step time p50 "
              f"{base['solve_ms_p50']:.1f} ms, p95 {base['solve_ms_p95']:.1f} ms")
        results: dict[str, Any] = {"sim": base, "runs": {}}
        head = (f"{'speedup':>7} {'sim s':>5} {'wall s':>6} {'misses':>6} {'late p50':>8} "
                f"{'p99':>5} {'max':>5} {'step ms':>7} {'p99':>5}  {'mesh ms p50':>11} "
                f"{'p99':>6} {'max':>6}  {'idle sub p50':>12} {'p99':>6}  sep")
        print(head)
        for x in speedups:
            scen = _shortened(args.short_s, tmp) if x < 5 else PAPER
            out = tmp / f"up_x{x:g}"
            run = run_up(scen, x, out, ids)
            run["speedup"] = x
            r = analyse(out, ids, run, sc.dt_s)
            r["scenario_s"] = load_scenario(scen).duration_s
            results["runs"][f"{x:g}"] = r
            lat, side = r["latency_ms"], r["side_latency_ms"]
            print(f"{x:7g} {r['scenario_s']:5g} {_fmt(r['wall_s']):>6} {r['deadline_misses']:6d} "
                  f"{_fmt(r['late_s_p50'], '.2f'):>8} {_fmt(r['late_s_p99'], '.2f'):>5} "
                  f"{_fmt(r['late_s_max'], '.2f'):>5} {_fmt(r['solve_ms_p50']):>7} "
                  f"{_fmt(r['solve_ms_p99']):>5}  {_fmt(lat['p50'], '.2f'):>11} "
                  f"{_fmt(lat['p99'], '.2f'):>6} {_fmt(lat['max'], '.1f'):>6}  "
                  f"{_fmt(side['p50'], '.2f'):>12} {_fmt(side['p99'], '.2f'):>6}  "
                  f"{r['separation_violations']}", flush=True)
            if run["returncode"] != 0 or run.get("side_error"):
                print(f"        (up exit {run['returncode']}; side subscriber: "
                      f"{run.get('side_error') or 'ok'})")
            if r["miss_rate"] > args.stop_miss_rate:
                print(f"        stopping: {100 * r['miss_rate']:.1f} % of steps missed")
                break
        clean = [float(k) for k, r in results["runs"].items() if r["deadline_misses"] == 0]
        held = max(clean) if clean else None
        results["highest_speedup_without_misses"] = held
        print(f"highest speedup with zero deadline misses: {held if held else 'none'}"
              f" (runs: {', '.join(results['runs'])})")
        for k, r in results["runs"].items():
            print(f"  x{k}: FSM {' | '.join(r['fsm'])}")
        if args.json:
            args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
