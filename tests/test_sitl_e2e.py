"""End to end: `formation-sitl up` (the real SITL: zenoh router, ground station, lockstep
clock, one agent and one vehicle process per UAV) against `formation-sitl sim` and the bars
of issues 4, 5 and 8.

Lockstep `up` (the default) must give `sim`'s run bit for bit: the same report (wall-clock
measurements aside) and the same trajectories, also with two busy loops loading both cores,
and with loss and latency given in the scenario's [network] table. The runs: the paper
scenario (twice, once loaded); the lossy paper scenario (and its `sim`); UAV 3 blacked out
for 10 s and agent 5 killed by `--kill-agent`; agent 2 killed with SIGKILL from outside;
the real-time mode at 100x (late: exit 3); and a short threat-free copy driven by `gcs send
dissolve` / `gcs send form` at a capped pace. One SITL at a time (the machine has 2 cores).
Every run gets free ports chosen at test time, is waited for by polling its files and its
process (never by sleeping a fixed time), and is checked for processes or ports left behind.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from foxglove_client import FoxgloveClient, read_mcap
from proc_support import alive, all_pids, children_of, proc_cmdline
from pymavlink import mavutil
from test_foxglove import assert_run_mcap, without_wall_clock

from formation_core.scenario import load_scenario
from gcs.tlog import iter_tlog
from launcher.up import port_free
from vehicle_sim.testing import free_port_block, free_tcp_port, free_udp_port
from wire.foxglove_topics import topics_of
from wire.rundir import RUN_FACT_KEYS
from wire.runfile import load_record

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
SCENARIO = load_scenario(PAPER)
IDS = list(SCENARIO.ids)
DT = SCENARIO.dt_s
PLAN_TIMEOUT_S = SCENARIO.fsm.plan_timeout_s  # 5 s: silent this long = gone (I6)
COMMANDS_SPEEDUP = 5.0  # the dissolve/form run is paced so that a test can follow it
STATE = {"S1": 1, "S2": 2, "S3": 3, "S4": 4, "S5": 5}
# report fields that measure the host (wall time, solver time, process bookkeeping)
WALL_CLOCK_KEYS = RUN_FACT_KEYS  # up = sim in every other key

BLACKOUT_ID, BLACKOUT_START_S, BLACKOUT_END_S = 3, 80.0, 90.0  # in S3, away from I3/I7
KILL_ID, KILL_AT_S = 5, 140.0  # in S3 again, before the ADR is sensed (~155 s)
DROPOUT_DURATION_S = 160.0  # the paper's first 160 s: 20 s after the kill, its failsafe too
SIGKILL_ID, SIGKILL_AT_S = 2, 80.0
SIGKILL_DURATION_S = 120.0  # 40 s after the kill: the leave, the failsafe, the others go on
GUIDED, FAILSAFE = 15, 9  # vehicle custom_mode (docs/WIRE.md)
AGENT_COMPID = 191
FSM_TEXT = re.compile(r"FSM (S[1-5])>(S[1-5]) I(\d) t=([0-9.]+)")


# --------------------------------------------------------------------------- ports


@dataclass(frozen=True)
class Ports:
    gcs: int
    relay: int
    api_base: int
    zenoh: int

    @classmethod
    def pick(cls, n: int) -> Ports:
        while True:
            gcs, relay = free_udp_port(), free_udp_port()
            if gcs != relay:
                return cls(gcs, relay, free_port_block(n), free_tcp_port())

    def args(self) -> list[str]:
        return ["--gcs-port", str(self.gcs), "--relay-port", str(self.relay),
                "--api-base-port", str(self.api_base), "--zenoh-port", str(self.zenoh)]

    def busy(self, n: int) -> list[str]:
        out = [f"udp {p}" for p in (self.gcs, self.relay, *range(self.api_base,
                                                                  self.api_base + n))
               if not port_free(p)]
        if not port_free(self.zenoh, socket.SOCK_STREAM):
            out.append(f"tcp {self.zenoh}")
        return out


# --------------------------------------------------------------------------- /proc


def _processes_matching(markers: list[str], exclude: set[int]) -> list[tuple[int, str]]:
    """Live formation_sitl_cli processes whose command line holds one of the markers."""
    out = []
    for p in all_pids():
        if p in exclude or not alive(p):
            continue
        cmd = proc_cmdline(p)
        if "formation_sitl_cli" in cmd and any(m in cmd for m in markers):
            out.append((p, cmd[:160]))
    return out


# --------------------------------------------------------------------------- runs


def wait_until(pred: Callable[[], Any], timeout_s: float, what: str,
               proc: subprocess.Popen | None = None, poll_s: float = 0.2) -> Any:
    """Poll `pred` until truthy; fail after timeout_s, or early if `proc` exits first."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = pred()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"{what}: `up` exited ({proc.returncode}) first")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(poll_s)


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """The complete lines of an agent's step log (the last one may still be half written)."""
    out = []
    with contextlib.suppress(OSError):
        for line in path.read_text(encoding="utf-8").splitlines():
            with contextlib.suppress(json.JSONDecodeError):
                out.append(json.loads(line))
    return out


def read_snapshot(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None


@dataclass
class SitlRun:
    out: Path
    ports: Ports
    proc: subprocess.Popen
    n: int
    wall0: float = field(default_factory=time.monotonic)
    children: set[int] = field(default_factory=set)
    live_snapshots: list[dict[str, Any]] = field(default_factory=list)
    returncode: int | None = None
    wall_s: float = math.nan
    leftovers: list[tuple[int, str]] = field(default_factory=list)
    busy_ports: list[str] = field(default_factory=list)
    notes: dict[str, Any] = field(default_factory=dict)

    # while running ------------------------------------------------------------

    def poll(self) -> bool:
        """Record up's children and the live snapshot; True while up runs."""
        running = self.proc.poll() is None
        if running:
            self.children |= children_of(self.proc.pid)
            snap = read_snapshot(self.out / "gcs_snapshot.json")
            if snap is not None and snap.get("uavs"):
                self.live_snapshots.append({
                    "wall_s": time.monotonic() - self.wall0,
                    "uavs": [{k: u.get(k) for k in ("id", "fsm_state", "fsm", "link",
                                                     "sim_time_s")} for u in snap["uavs"]]})
        return running

    def wait_for(self, pred: Callable[[], Any], timeout_s: float, what: str) -> Any:
        def check() -> Any:
            self.poll()
            return pred()
        return wait_until(check, timeout_s, what, self.proc)

    def jsonl(self, vid: int) -> list[dict[str, Any]]:
        return read_jsonl(self.out / "logs" / f"agent{vid}.jsonl")

    def fsm_now(self) -> dict[int, int | None]:
        out: dict[int, int | None] = {}
        for vid in IDS:
            rows = self.jsonl(vid)
            out[vid] = rows[-1]["fsm"] if rows else None
        return out

    def finish(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while self.poll():
            if time.monotonic() > deadline:
                self.kill()
                raise AssertionError(f"`up` did not finish within {timeout_s:g} s")
            time.sleep(0.25)
        self.returncode = self.proc.returncode
        self.wall_s = time.monotonic() - self.wall0
        # what `up` left behind: its own children, or anything else of this run
        markers = [str(self.out), f"127.0.0.1:{self.ports.gcs}"]
        left = {p for p in self.children if alive(p) and "formation_sitl_cli" in
                proc_cmdline(p)}
        self.leftovers = sorted({*((p, proc_cmdline(p)[:160]) for p in left),
                                 *_processes_matching(markers, {os.getpid()})})
        self.busy_ports = self.ports.busy(self.n)

    def kill(self) -> None:
        """Finalizer: stop up's process group and anything of this run still alive."""
        if self.proc.poll() is None:
            for sig, wait in ((signal.SIGTERM, 15), (signal.SIGKILL, 5)):
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, sig)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self.proc.wait(wait)
                    break
        markers = [str(self.out), f"127.0.0.1:{self.ports.gcs}"]
        for pid, _ in _processes_matching(markers, {os.getpid()}):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)

    # afterwards -------------------------------------------------------------------

    @property
    def report(self) -> dict[str, Any]:
        return json.loads((self.out / "report.json").read_text())

    def stderr(self) -> str:
        return (self.out.parent / f"{self.out.name}.stderr").read_text(errors="replace")


def start_up(scenario: Path, out: Path, *extra: str, n: int = len(IDS)) -> SitlRun:
    """`formation-sitl up` in the background with free ports (a port taken between the
    choice and up's own check is retried with new ports)."""
    for _ in range(3):
        ports = Ports.pick(n)
        out.mkdir(parents=True, exist_ok=True)
        err = (out.parent / f"{out.name}.stderr").open("w")
        proc = subprocess.Popen(
            [sys.executable, "-m", "formation_sitl_cli", "up", str(scenario), "--out", str(out),
             "--no-figures", *ports.args(), *extra],
            cwd=ROOT, stdin=subprocess.DEVNULL, stdout=err, stderr=subprocess.STDOUT,
            start_new_session=True)
        err.close()
        run = SitlRun(out, ports, proc, n)
        with contextlib.suppress(subprocess.TimeoutExpired):
            if proc.wait(1.0) == 2 and "ports in use" in run.stderr():
                continue
        return run
    raise AssertionError(f"`up` kept finding its ports taken: {run.stderr()}")


# lockstep runs as fast as the host allows: the limits are for a host many times slower
RUN_TIMEOUT_S = 1500.0
pytestmark = pytest.mark.timeout(2 * RUN_TIMEOUT_S)


def run_to_end(scenario: Path, out: Path, *extra: str) -> SitlRun:
    run = start_up(scenario, out, *extra)
    try:
        run.finish(timeout_s=RUN_TIMEOUT_S)
    finally:
        run.kill()
    return run


@contextlib.contextmanager
def busy_loops(n: int = 2) -> Iterator[None]:
    """`n` processes spinning on the CPU (the machine has 2 cores): a loaded host."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield
    finally:
        for p in procs:
            p.kill()
            p.wait()


def paper_until(path: Path, duration_s: float) -> Path:
    """The paper scenario cut at `duration_s`: for a run whose tests need only its start."""
    path.write_text(re.sub(r"(?m)^duration_s = .*$", f"duration_s = {duration_s:.1f}",
                           PAPER.read_text()))
    assert load_scenario(path).duration_s == duration_s
    return path


CRASH_ID, CRASH_AT_S = 5, 100.0  # the lossy run's scenario fault (agent_crash), in S3
LOSSY_DURATION_S = 125.0


def lossy_scenario(path: Path) -> Path:
    """The paper scenario with 30 % loss and 100 ms latency on every link ([network]), and
    agent 5 crashing at 100 s (a scenario event: the clock enacts it, as `sim` does)."""
    # to 125 s: the crash (between the detour and the ADR's task) and 25 s of its aftermath;
    # the whole mission is run_paper's
    text = paper_until(path, LOSSY_DURATION_S).read_text()
    path.write_text(text + "\n[network]\nloss = 0.3\nlatency_ms = 100.0\n"
                    f'\n[[events]]\nt_s = {CRASH_AT_S}\nevent = "agent_crash"\nid = {CRASH_ID}\n')
    sc = load_scenario(path)
    assert sc.network.loss == 0.3 and sc.network.latency_ms == 100.0
    assert sc.duration_s == LOSSY_DURATION_S
    return path


def run_sim(scenario: Path, out: Path) -> dict[str, Any]:
    p = subprocess.run([sys.executable, "-m", "formation_sitl_cli", "sim", str(scenario),
                        "--out", str(out), "--no-figures"], cwd=ROOT, timeout=RUN_TIMEOUT_S,
                       stdout=subprocess.DEVNULL)
    assert p.returncode in (0, 4), p.returncode
    return {"report": json.loads((out / "report.json").read_text()),
            "record": load_record(out / "trajectories.npz"), "returncode": p.returncode}


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def sim_paper(sim_paper_out: Path) -> dict[str, Any]:
    """`sim paper` (conftest.py: the run test_sim checks, made once for both)."""
    return {"report": json.loads((sim_paper_out / "report.json").read_text()),
            "record": load_record(sim_paper_out / "trajectories.npz"), "returncode": 0}


# what the test reads from the live page, every half second of the run
MAP_SAMPLE_JS = """(() => {
  const f = window.fsitl && window.fsitl.frame;
  if (!f) return null;
  const q = (sel) => [...document.querySelectorAll(sel)];
  return {
    t_s: f.t_s, received: window.fsitl.received,
    rows: q("#uav-table tbody tr").map((r) => [r.querySelector(".id").textContent,
                                               r.querySelector(".fsm").textContent]),
    plans: q("polyline.plan").map((p) => [Number(p.dataset.uav), Number(p.dataset.points),
                                          p.getAttribute("points").trim().split(/\\s+/).length]),
    nfz: q("#zones .nfz").length, nfz_circles: q("#zones circle").length,
    radars: q("#radars circle").map((c) => c.dataset.radar),
    timeline: q("#timeline li").length, jams: q("line.jam").length,
    links: q("#links line").length,
  };
})()"""


def _http_get(url: str) -> bytes | None:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.read()
    except OSError:
        return None


def watch_map(run: SitlRun, port: int) -> dict[str, Any]:
    """While `run` goes: the map open in headless Chromium (sampled every 0.5 s, one
    screenshot mid-run next to the run) and an event stream that reads nothing at all."""
    url = f"http://127.0.0.1:{port}/"
    run.wait_for(lambda: _http_get(url + "scene.json"), RUN_TIMEOUT_S, "the map's page")
    notes: dict[str, Any] = {"samples": [], "screenshot": None, "browser": False}
    stalled = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # fills in a frame or two
    stalled.connect(("127.0.0.1", port))
    stalled.sendall(b"GET /events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
    try:
        if shutil.which("chromium") is None and not os.environ.get("CI"):
            while run.poll():
                time.sleep(0.5)
            return notes
        from browser import Browser

        with Browser() as b:
            notes["browser"] = True
            b.open(url)
            while run.poll():
                sample = b.evaluate(MAP_SAMPLE_JS)
                if sample:
                    notes["samples"].append(sample)
                    if notes["screenshot"] is None and (sample["t_s"] or 0) >= 110:
                        notes["screenshot"] = str(b.screenshot(run.out / "live_map.png"))
                time.sleep(0.5)
    finally:
        stalled.close()
    return notes


@contextlib.contextmanager
def foxglove_clients(port: int) -> Iterator[dict[str, Any]]:
    """During the run: a Foxglove client (tests/foxglove_client.py, to the protocol's spec)
    on a position and a plan topic, and one that subscribes to every topic and then never
    reads again."""
    url = f"ws://127.0.0.1:{port}"
    reader = FoxgloveClient(url, ["/uav1/fix", "/uav1/plan"]).start()
    stalled = FoxgloveClient(url, topics_of(IDS), stalled=True).start()
    got: dict[str, Any] = {}
    try:
        yield got
    finally:
        got["subscribed"] = reader.subscribed.is_set() and stalled.subscribed.is_set()
        got["reader"], got["stalled"] = reader.stop(), stalled.stop()


@pytest.fixture(scope="module")
def run_paper(tmp_path_factory: pytest.TempPathFactory) -> SitlRun:
    """The paper run, watched the whole time: the live map in a browser and a stalled event
    stream (a browser that reads nothing), a Foxglove client and a stalled one. The tests
    below hold it to `sim`'s run bit for bit all the same."""
    http_port, fox_port = free_tcp_port(), free_tcp_port()
    run = start_up(PAPER, tmp_path_factory.mktemp("up_paper") / "run",
                   "--http", f"127.0.0.1:{http_port}", "--foxglove", f"127.0.0.1:{fox_port}")
    try:
        with foxglove_clients(fox_port) as fox:
            run.notes["map"] = watch_map(run, http_port)
        run.notes["foxglove"] = fox
        run.notes["http_port"] = http_port
        run.finish(timeout_s=RUN_TIMEOUT_S)
    finally:
        run.kill()
    return run


LOADED_DURATION_S = 85.0  # through the EWR task, the detour (to 76 s) and the re-forming


@pytest.fixture(scope="module")
def run_paper_loaded(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The paper's first 85 s, `up` with two busy loops on both cores, and `sim` of it."""
    base = tmp_path_factory.mktemp("up_paper_loaded")
    short = paper_until(base / f"paper{LOADED_DURATION_S:g}.toml", LOADED_DURATION_S)
    with busy_loops(2):
        up = run_to_end(short, base / "run")
    return {"up": up, "sim": run_sim(short, base / "sim")}


@pytest.fixture(scope="module")
def lossy(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    base = tmp_path_factory.mktemp("lossy")
    scenario = lossy_scenario(base / "lossy.toml")
    return {"sim": run_sim(scenario, base / "sim"), "up": run_to_end(scenario, base / "up")}


@pytest.fixture(scope="module")
def run_dropout(tmp_path_factory: pytest.TempPathFactory) -> SitlRun:
    base = tmp_path_factory.mktemp("up_dropout")
    return run_to_end(
        paper_until(base / "paper160.toml", DROPOUT_DURATION_S), base / "run",
        "--blackout", f"{BLACKOUT_ID}:{BLACKOUT_START_S:g}:{BLACKOUT_END_S:g}",
        "--kill-agent", f"{KILL_ID}@{KILL_AT_S:g}")


def _agent_pid(run: SitlRun, vid: int) -> int:
    for pid in run.children:
        cmd = proc_cmdline(pid)
        if " agent " in f" {cmd} " and f"--id {vid} " in f"{cmd} ":
            return pid
    raise AssertionError(f"no agent {vid} among up's children")


@pytest.fixture(scope="module")
def run_sigkill(tmp_path_factory: pytest.TempPathFactory) -> SitlRun:
    """Agent 2 killed with SIGKILL from outside (not by `up`) once it has acted at 80 s."""
    base = tmp_path_factory.mktemp("up_sigkill")
    run = start_up(paper_until(base / "paper120.toml", SIGKILL_DURATION_S), base / "run")
    try:
        def at_kill_time() -> bool:
            rows = run.jsonl(SIGKILL_ID)
            return bool(rows) and rows[-1]["t_s"] >= SIGKILL_AT_S
        run.wait_for(at_kill_time, RUN_TIMEOUT_S, f"agent {SIGKILL_ID} at {SIGKILL_AT_S} s")
        os.kill(_agent_pid(run, SIGKILL_ID), signal.SIGKILL)
        run.notes["killed_after_t_s"] = run.jsonl(SIGKILL_ID)[-1]["t_s"]
        run.finish(timeout_s=RUN_TIMEOUT_S)
    finally:
        run.kill()
    return run


@pytest.fixture(scope="module")
def run_realtime_late(tmp_path_factory: pytest.TempPathFactory) -> SitlRun:
    return run_to_end(PAPER, tmp_path_factory.mktemp("up_realtime") / "run", "--realtime",
                      "--speedup", "100")


def calm_scenario(path: Path, duration_s: float) -> Path:
    """The paper scenario without threats, shortened: S3 at ~25 s, nothing else happens.
    (With the paper's radars, `dissolve` clears the jammer roles, so `form` is followed by
    S2 -I7-> S4 -I2-> S3 rather than S2 -I2-> S3.)"""
    lines, skip = [], False
    for line in PAPER.read_text().splitlines():
        head = line.strip()
        if head.startswith("["):
            skip = head.startswith("[[threats.")
        if not skip:
            lines.append(line)
    text = re.sub(r"(?m)^duration_s = .*$", f"duration_s = {duration_s:.1f}",
                  "\n".join(lines) + "\n")
    path.write_text(text)
    sc = load_scenario(path)
    assert sc.duration_s == duration_s and not (sc.ewr or sc.adr or sc.nfz)
    return path


def gcs_send(action: str, relay: int) -> tuple[int, str, float]:
    """`formation-sitl gcs send ACTION` through the run's ground-station relay."""
    t0 = time.monotonic()
    p = subprocess.run(
        [sys.executable, "-m", "formation_sitl_cli", "gcs", "send", action, "--listen",
         f"udpout:127.0.0.1:{relay}", "--target", "all", "--scenario", str(PAPER),
         "--timeout", "5", "--discover", "5"],
        cwd=ROOT, capture_output=True, text=True, timeout=60)
    return p.returncode, p.stdout + p.stderr, time.monotonic() - t0


@pytest.fixture(scope="module")
def run_commands(tmp_path_factory: pytest.TempPathFactory) -> SitlRun:
    """dissolve once the formation holds S3, form once every agent is back in S1 (lockstep
    capped at 5x: a script's pace; each `gcs send` takes ~1.5 s of wall, 7 s simulated)."""
    base = tmp_path_factory.mktemp("up_commands")
    # long enough for two commands sent at a script's (wall-clock) moments on a loaded host
    duration = 170.0
    run = start_up(calm_scenario(base / "calm.toml", duration), base / "run",
                   "--speedup", f"{COMMANDS_SPEEDUP:g}")
    try:
        def everyone_in(state: int) -> bool:
            return all(s == state for s in run.fsm_now().values())

        def latest_t() -> float:
            return max((r[-1]["t_s"] for r in map(run.jsonl, IDS) if r), default=-1.0)

        run.wait_for(lambda: everyone_in(3), RUN_TIMEOUT_S, "every agent in S3")
        # each agent's step that was seen in S3 (an agent may adopt S3 a step after another)
        run.notes["seen_in_s3_t_s"] = {vid: run.jsonl(vid)[-1]["t_s"] for vid in IDS}
        run.notes["dissolve_sent_t_s"] = latest_t()
        run.notes["dissolve"] = gcs_send("dissolve", run.ports.relay)
        run.wait_for(lambda: everyone_in(1), RUN_TIMEOUT_S, "every agent in S1 after dissolve")
        run.notes["form_sent_t_s"] = latest_t()
        run.notes["form"] = gcs_send("form", run.ports.relay)
        run.finish(timeout_s=RUN_TIMEOUT_S)
    finally:
        run.kill()
    return run


# --------------------------------------------------------------------------- helpers


def sim_times(tlog: Path) -> Iterator[tuple[float | None, Any]]:
    """(latest simulated time of the sender's system, message) for every tlog record."""
    t_of: dict[int, float] = {}
    for _, m in iter_tlog(tlog):
        sysid = m.get_srcSystem()
        tb = getattr(m, "time_boot_ms", None)
        if tb is not None:
            t_of[sysid] = tb / 1000.0
        yield t_of.get(sysid), m


def same_run(a: dict[str, Any], b: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """The report fields (host measurements aside) in which two runs differ; of the
    agents', the mesh counters of what was sent and heard (not the liveliness samples:
    `sim` has no tokens)."""
    keys = (set(a) | set(b)) - WALL_CLOCK_KEYS
    out = {k: (a.get(k), b.get(k)) for k in sorted(keys) if a.get(k) != b.get(k)}
    mesh_a, mesh_b = _mesh_counters(a), _mesh_counters(b)
    if mesh_a != mesh_b:
        out["agents.mesh"] = (mesh_a, mesh_b)
    return out


def _mesh_counters(report: dict[str, Any]) -> dict[str, dict[str, int]]:
    skip = {"liveliness_put", "liveliness_delete", "callback_errors"}
    return {i: {k: n for k, n in a["mesh"].items() if k not in skip}
            for i, a in report.get("agents", {}).items()}


def assert_same_record(a_path: Path, b: Any) -> None:
    a = load_record(a_path)
    for name in ("t_s", "ids", "states", "commands", "desired", "fsm_state", "jammer",
                 "agree", "alive", "reference"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape and np.array_equal(x, y, equal_nan=True), \
            f"{name}: max difference {np.nanmax(np.abs(x.astype(float) - y)):g}"
    assert a.transitions == b.transitions
    assert a.solve_cost == b.solve_cost and a.solve_violation == b.solve_violation


# --------------------------------------------------------------------------- issue 8


def test_lockstep_up_is_sim_bit_for_bit(run_paper, sim_paper) -> None:
    assert run_paper.returncode == 0, run_paper.stderr()
    rep, sim = run_paper.report, sim_paper["report"]
    assert rep["mode"] == "sitl" and rep["lockstep"] is True and rep["deaths"] == []
    assert same_run(rep, sim) == {}
    assert_same_record(run_paper.out / "trajectories.npz", sim_paper["record"])
    for key in ("separation_violations", "nfz_incursions", "radar_detections",
                "disconnected_steps", "comm_violations"):
        assert rep[key] == 0, key
    # the mission happened: form, detour around the no-fly zone, re-form, jam the radars
    pairs = [(tr["from"], tr["to"]) for tr in rep["fsm_timeline"]]
    assert ("S3", "S4") in pairs and ("S5", "S2") in pairs, pairs
    first = rep["fsm_timeline"][0]
    assert (first["t_s"], first["from"], first["to"], first["event"]) == (0.0, "S1", "S2", "I1")


def test_lockstep_up_gives_the_same_run_on_a_loaded_host(run_paper, run_paper_loaded) -> None:
    """Two busy loops on both cores: `up` still gives `sim`'s run bit for bit (and the idle
    `up` is `sim`'s too: test_lockstep_up_is_sim_bit_for_bit)."""
    up, sim = run_paper_loaded["up"], run_paper_loaded["sim"]
    assert up.returncode == sim["returncode"] == 0, up.stderr()
    assert same_run(up.report, sim["report"]) == {}
    assert_same_record(up.out / "trajectories.npz", sim["record"])
    timeline = [t["to"] for t in up.report["fsm_timeline"]]
    assert {"S3", "S4", "S5"} <= set(timeline), timeline  # it got through the eventful part
    # wall time is what the load changed; the run did not
    a, b = run_paper.report, up.report
    print(f"up wall: idle {a['wall_s']} s for 200 s, two busy loops {b['wall_s']} s for "
          f"{LOADED_DURATION_S:g} s; clock step p50 {a['clock']['step_wall_ms']['p50']:.0f} / "
          f"{b['clock']['step_wall_ms']['p50']:.0f} ms")


def test_lockstep_up_with_loss_and_latency_is_sim_bit_for_bit(lossy) -> None:
    up, sim = lossy["up"], lossy["sim"]
    rep = up.report
    assert up.returncode == sim["returncode"], up.stderr()
    assert same_run(rep, sim["report"]) == {}
    assert_same_record(up.out / "trajectories.npz", sim["record"])
    radio = [a["radio"] for a in rep["agents"].values()]
    got = sum(r["admitted"] + r["loss"] for r in radio)
    assert 0.2 < sum(r["loss"] for r in radio) / got < 0.4, "the loss was applied"
    assert all(a["mesh"]["delayed"] > 0 for a in rep["agents"].values()), "latency applied"
    assert rep["separation_violations_nonmember"] == 0
    assert rep["radio"] == sim["report"]["radio"]  # the same plans lost, link by link
    # the scenario's agent_crash: the same step in both, asked for (not a crash of the run)
    assert sim["report"]["deaths"] == [{"uav": CRASH_ID, "process": f"agent{CRASH_ID}",
                                        "k": round(CRASH_AT_S), "at_sim_s": CRASH_AT_S,
                                        "reason": "agent_crash"}]
    (death,) = rep["deaths"]
    assert death["process"] == f"agent{CRASH_ID}" and death["at_sim_s"] == CRASH_AT_S
    assert death["killed_by"] == "scenario agent_crash" and "error" not in rep
    assert rep["agents"][str(CRASH_ID)]["lockstep"]["stopped_by_clock_at_step"] == CRASH_AT_S
    print("loss 0.3, latency 100 ms:", {k: rep[k] for k in (
        "separation_violations", "nfz_incursions", "min_separation_m", "agreement")})
    assert rep["separation_violations"] == 0 and rep["nfz_incursions"] == 0


def test_lockstep_agents_never_miss_a_step_and_vehicles_never_fail_safe(run_paper) -> None:
    agents = run_paper.report["agents"]
    assert sorted(map(int, agents)) == IDS, "every agent's exit summary"
    for vid, a in agents.items():
        assert a["steps"] == SCENARIO.steps, (vid, a["steps"])
        assert a["deadline_misses"] == 0 and a["late_s_max"] == 0.0, (vid, a)
        assert a["lockstep"]["manifest_timeouts"] == 0
    failsafes = {v: c.get("failsafe") for v, c in run_paper.report["vehicle_counters"].items()}
    assert sorted(map(int, failsafes)) == IDS and all(n == 0 for n in failsafes.values()), \
        failsafes


def test_up_shows_progress_and_ends_with_the_safety_summary(run_paper) -> None:
    out = run_paper.stderr()  # stdout and stderr of `up`
    progress = re.findall(r"t = (\d+)/200 s  ((?:UAV\d S\d ?)+)", out)
    assert len(progress) >= 5, out[-2000:]
    assert len({t for t, _ in progress}) == len(progress) and \
        len({states for _, states in progress}) >= 2, progress
    assert re.search(r"paper: 5 UAVs, 200 s, rqpso; min separation \d+ m, separation "
                     r"violations 0, NFZ 0, radar 0, comm 0, disconnected 0", out), out[-1500:]


def test_up_in_a_terminal_shows_a_live_table_of_time_and_fsm_states(tmp_path: Path) -> None:
    """What a person sees: `up` on a terminal (a pty) redraws a table - simulated time and
    every UAV's FSM state - as the run goes, then prints the safety summary."""
    import pty

    scenario = calm_scenario(tmp_path / "calm.toml", 40.0)
    ports = Ports.pick(len(IDS))
    master, slave = pty.openpty()
    proc = subprocess.Popen(
        [sys.executable, "-m", "formation_sitl_cli", "up", str(scenario), "--out",
         str(tmp_path / "run"), "--no-figures", "--speedup", "10", *ports.args()],
        cwd=ROOT, stdin=subprocess.DEVNULL, stdout=slave, stderr=slave,
        start_new_session=True, env={**os.environ, "COLUMNS": "120"})
    os.close(slave)
    chunks = []
    try:
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:  # the pty closes with the last writer
                break
            if not data:
                break
            chunks.append(data)
        proc.wait(RUN_TIMEOUT_S)
    finally:
        os.close(master)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    text = b"".join(chunks).decode(errors="replace")
    assert proc.returncode == 0, text[-2000:]
    times = [int(t) for t in re.findall(r"t = (\d+) / 40 s simulated", text)]
    assert len(set(times)) >= 3 and times == sorted(times), times
    assert re.search(r"UAV1 .*S2", text) and re.search(r"UAV5 .*S3", text), text[-3000:]
    assert "calm: 5 UAVs, 40 s" in text or ": 5 UAVs, 40 s, rqpso; min separation" in text


def test_sigkilled_agent_is_a_death_and_the_run_goes_on(run_sigkill) -> None:
    run = run_sigkill
    rep = run.report
    steps = round(SIGKILL_DURATION_S / DT)
    assert run.returncode == 1, run.stderr()
    assert rep["duration_s"] == SIGKILL_DURATION_S
    deaths = [d for d in rep["deaths"] if d["process"] == f"agent{SIGKILL_ID}"]
    assert deaths and deaths[0]["returncode"] == -signal.SIGKILL, rep["deaths"]
    assert deaths[0]["seen_by_clock"] == "liveliness"
    assert SIGKILL_AT_S <= deaths[0]["at_sim_s"] <= run.notes["killed_after_t_s"] + 2 * DT
    assert f"agent{SIGKILL_ID}" in rep["error"]
    assert rep["clock"]["done"] is True and rep["clock"]["steps"] == steps
    # the others see it leave (I6), unless the leave falls inside a detour (S5: the paper's
    # since issue 27 at 39-87 s), where it is handled without a transition
    before = [tr for tr in rep["fsm_timeline"] if tr["t_s"] <= deaths[0]["at_sim_s"]]
    in_detour = bool(before) and before[-1]["to"] == "S5"
    assert in_detour or any(tr["event"] == "I6" and tr["t_s"] >= SIGKILL_AT_S
                            for tr in rep["fsm_timeline"]), rep["fsm_timeline"]
    for vid in (i for i in IDS if i != SIGKILL_ID):
        assert rep["agents"][str(vid)]["steps"] == steps
    # issue 14: nobody comes near it, member or not; its vehicle is counted to the end
    assert rep["separation_violations"] == 0 and rep["nfz_incursions"] == 0
    rec = load_record(run.out / "trajectories.npz")
    col = IDS.index(SIGKILL_ID)
    assert rec.alive[:, col].all() and not rec.acting[-2, col]
    # its vehicle: GUIDED, then FAILSAFE within the 1 s timeout (simulated) until the end
    modes = [(t, m.custom_mode) for t, m in sim_times(run.out / "run.tlog")
             if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == SIGKILL_ID
             and m.get_srcComponent() == 1 and t is not None]
    fs = [t for t, m in modes if m == FAILSAFE]
    assert fs and SIGKILL_AT_S < fs[0] <= deaths[0]["at_sim_s"] + 2.0, fs[:3]
    assert all(m == FAILSAFE for t, m in modes if t >= fs[0])
    assert rep["vehicle_counters"][str(SIGKILL_ID)]["failsafe"] == 1


def test_realtime_at_100x_is_late_and_says_so(run_realtime_late) -> None:
    run = run_realtime_late
    rep = run.report
    assert run.returncode == 3, run.stderr()
    assert rep["lockstep"] is False and rep["realtime_valid"] is False
    assert rep["realtime_late"]["deadline_misses"] > 0
    err = run.stderr()
    assert "REAL-TIME RUN INVALID" in err and "missed deadline" in err, err[-1500:]
    misses = sum(a["deadline_misses"] for a in rep["agents"].values())
    assert misses == rep["realtime_late"]["deadline_misses"]


def test_agents_agree_on_state_and_jammers_within_two_steps(run_paper) -> None:
    assert run_paper.report["agreement"]["max_disagreement_steps"] <= 2
    logs = {vid: {r["t_s"]: r for r in run_paper.jsonl(vid)} for vid in IDS}
    times = sorted(set.intersection(*(set(rows) for rows in logs.values())))
    assert len(times) == SCENARIO.steps
    longest = run = 0
    for t in times:
        views = {(logs[v][t]["fsm"], tuple(map(tuple, logs[v][t]["jammers"]))) for v in IDS}
        run = run + 1 if len(views) > 1 else 0
        longest = max(longest, run)
    assert longest <= 2
    # agreement is about something: the roles were assigned and the state changed
    assert any(logs[IDS[0]][t]["jammers"] for t in times)
    assert len({logs[IDS[0]][t]["fsm"] for t in times}) >= 3


def _members_over_time(rows: list[dict[str, Any]]) -> list[tuple[float, list[int]]]:
    return [(r["t_s"], r["members"]) for r in rows]


def test_blacked_out_agent_leaves_and_rejoins_the_others(run_dropout) -> None:
    assert run_dropout.returncode == 0, run_dropout.stderr()
    assert run_dropout.report["network"]["blackouts"] == [
        f"{BLACKOUT_ID}:{BLACKOUT_START_S:g}:{BLACKOUT_END_S:g}"]
    t_leave_max = BLACKOUT_START_S + PLAN_TIMEOUT_S + 3 * DT
    for vid in (i for i in IDS if i != BLACKOUT_ID):
        rows = run_dropout.jsonl(vid)
        by_t = {r["t_s"]: r for r in rows}
        before = [r for r in rows if BLACKOUT_START_S - 10 <= r["t_s"] < BLACKOUT_START_S]
        assert before and all(BLACKOUT_ID in r["members"] for r in before)
        # leave: the first step without UAV 3 raised I6, within plan_timeout + margin
        gone = next(r for r in rows if r["t_s"] > BLACKOUT_START_S
                    and BLACKOUT_ID not in r["members"])
        assert gone["t_s"] <= t_leave_max, (vid, gone["t_s"])
        assert any(ev == 6 for _, _, ev in gone["steps"]), (vid, gone)
        # while it is gone the formation is re-planned without it (a new view: epoch up)
        assert gone["epoch"] > by_t[BLACKOUT_START_S - DT]["epoch"]
        # rejoin: back in members soon after the blackout ends, by I5, re-planned again
        back = next(r for r in rows if r["t_s"] > gone["t_s"] and BLACKOUT_ID in r["members"])
        assert BLACKOUT_END_S <= back["t_s"] <= BLACKOUT_END_S + 3 * DT, (vid, back["t_s"])
        assert any(ev == 5 for _, _, ev in back["steps"]), (vid, back)
        assert back["epoch"] > gone["epoch"]
        counts = [len(m) for t, m in _members_over_time(rows)
                  if BLACKOUT_START_S - 5 <= t <= BLACKOUT_END_S + 5]
        assert counts[0] == len(IDS) and min(counts) < len(IDS) and counts[-1] == len(IDS)
    rows3 = run_dropout.jsonl(BLACKOUT_ID)
    alone = [r for r in rows3 if BLACKOUT_START_S < r["t_s"] < BLACKOUT_END_S
             and r["members"] == [BLACKOUT_ID]]
    assert alone, "UAV 3 alone during its blackout"
    assert any(r["t_s"] >= BLACKOUT_END_S and len(r["members"]) == len(IDS) for r in rows3)


def test_killed_agent_is_reported_and_its_vehicle_fails_safe(run_dropout) -> None:
    rep = run_dropout.report
    assert run_dropout.returncode == 0, run_dropout.stderr()  # asked for: not a crash
    deaths = [d for d in rep["deaths"] if d["process"] == f"agent{KILL_ID}"]
    assert deaths and deaths[0]["at_sim_s"] == KILL_AT_S, rep["deaths"]
    assert [d["process"] for d in rep["deaths"]] == [f"agent{KILL_ID}"], "no other death"
    assert rep["processes"][f"agent{KILL_ID}"] == -signal.SIGKILL
    assert rep["processes"][f"vehicle{KILL_ID}"] == 0
    assert str(KILL_ID) not in rep["agents"], "a killed agent prints no exit summary"
    assert rep["duration_s"] == DROPOUT_DURATION_S
    modes = [(t, m.custom_mode) for t, m in sim_times(run_dropout.out / "run.tlog")
             if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == KILL_ID
             and m.get_srcComponent() == 1 and t is not None]
    assert any(m == GUIDED for t, m in modes if KILL_AT_S - 10 < t < KILL_AT_S)
    fs = [t for t, m in modes if m == FAILSAFE and t > KILL_AT_S]
    assert fs, "vehicle 5 never reported FAILSAFE after its agent died"
    assert fs[0] <= KILL_AT_S + 4.0, fs[0]
    assert all(m == FAILSAFE for t, m in modes if t >= fs[0]), "FAILSAFE until the end"
    for vid in (i for i in IDS if i != KILL_ID):
        rows = [r for r in run_dropout.jsonl(vid) if r["t_s"] > KILL_AT_S]
        gone = next(r for r in rows if KILL_ID not in r["members"])
        assert gone["t_s"] <= KILL_AT_S + 3 * DT, (vid, gone["t_s"])  # liveliness: at once
        assert any(ev == 6 for _, _, ev in gone["steps"]), (vid, gone)
        assert all(KILL_ID not in r["members"] for r in rows if r["t_s"] >= gone["t_s"])
        assert sorted(gone["members"]) == [i for i in IDS if i != KILL_ID]


# --------------------------------------------------------------------------- issue 5


def test_live_view_lists_every_uav_with_its_fsm_state(run_paper) -> None:
    live = run_paper.live_snapshots
    assert live, "no ground-station snapshot was written during the run"
    full = [s for s in live if sorted(u["id"] for u in s["uavs"]) == IDS
            and all(u["fsm_state"] in range(1, 6) for u in s["uavs"])]
    assert full, f"no live snapshot with FSM states for UAVs {IDS}: {live[-1]}"
    assert any(all(u["fsm_state"] == 3 and u["link"] == "OK" for u in s["uavs"])
               for s in full)
    final = read_snapshot(run_paper.out / "gcs_snapshot.json")
    assert final is not None and sorted(u["id"] for u in final["uavs"]) == IDS
    assert all(u["fsm"] in STATE for u in final["uavs"])


def test_tlog_holds_heartbeats_positions_and_fsm_transitions(run_paper) -> None:
    tlog = run_paper.out / "run.tlog"
    conn = mavutil.mavlink_connection(str(tlog), dialect="common")
    heartbeats: set[int] = set()
    positions: dict[int, int] = {}
    texts: list[tuple[int, str]] = []
    try:
        while True:
            m = conn.recv_match(type=["HEARTBEAT", "GLOBAL_POSITION_INT", "STATUSTEXT"])
            if m is None:
                break
            sysid, compid, kind = m.get_srcSystem(), m.get_srcComponent(), m.get_type()
            if kind == "HEARTBEAT" and compid == 1:
                heartbeats.add(sysid)
            elif kind == "GLOBAL_POSITION_INT" and compid == 1:
                positions[sysid] = positions.get(sysid, 0) + 1
            elif kind == "STATUSTEXT" and compid == AGENT_COMPID:
                texts.append((sysid, m.text))
    finally:
        conn.close()
    assert sorted(heartbeats) == IDS
    assert sorted(positions) == IDS
    # GLOBAL_POSITION_INT at 10 Hz simulated, for the 200 s (lockstep sends every sample)
    assert all(n >= 0.9 * 10 * SCENARIO.duration_s for n in positions.values()), positions
    fsm = [(s, *FSM_TEXT.match(t).groups()) for s, t in texts if FSM_TEXT.match(t)]
    assert {s for s, *_ in fsm} == set(IDS), "every agent reports its transitions"
    pairs = {(a, b, f"I{e}") for _, a, b, e, _ in fsm}
    for tr in run_paper.report["fsm_timeline"]:
        assert (tr["from"], tr["to"], tr["event"]) in pairs, tr


def test_plot_makes_the_figures_and_summary_from_the_tlog(run_paper, tmp_path) -> None:
    p = subprocess.run(
        [sys.executable, "-m", "formation_sitl_cli", "plot", str(run_paper.out / "run.tlog"),
         "--scenario", str(PAPER), "--out", str(tmp_path)],
        cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    for name in ("map.png", "speed_cmd.png", "heading_cmd.png", "tracking.png",
                 "distances.png"):
        data = (tmp_path / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name
    summary = (tmp_path / "summary.md").read_text()
    assert "paper" in summary and "S3" in summary


# --------------------------------------------------------------------------- issue 12


def test_agents_sharing_one_process_give_sims_run(tmp_path: Path) -> None:
    """`up --agents-per-process 5`: one agent process hosts all five (`agent --count 5`),
    each its own MAVLink link, all on one zenoh session; the run is still `sim`'s bit for
    bit, mesh counters included."""
    # through the EWR task and into the detour
    short = paper_until(tmp_path / "paper45.toml", 45.0)
    sim = run_sim(short, tmp_path / "sim")
    run = run_to_end(short, tmp_path / "up", "--agents-per-process", "5")
    assert run.returncode == sim["returncode"], run.stderr()
    logs = run.out / "logs"
    assert (logs / "agents1-5.log").exists() and not list(logs.glob("agent[0-9].log"))
    rep = run.report
    assert sorted(map(int, rep["agents"])) == IDS  # every agent's exit summary
    assert all(a["steps"] == 45 for a in rep["agents"].values())
    # the one hub's counters, in each agent's summary: the vehicles' step broadcasts came
    # over zenoh (no plan did: all five senders share the process), none was dropped
    hubs = [a["mesh_hub"] for a in rep["agents"].values()]
    assert all(h["traffic_samples"] > 0 and h["callback_errors"] == 0 for h in hubs), hubs
    assert all(h["ticks"] >= 45 for h in hubs), hubs
    assert same_run(rep, sim["report"]) == {}
    assert_same_record(run.out / "trajectories.npz", sim["record"])
    assert run.leftovers == [] and run.busy_ports == []
    print(f"agents per process 5: wall {rep['wall_s']} s")


def test_vehicles_sharing_a_process_give_sims_run_and_the_gcs_sees_no_difference(
        tmp_path: Path) -> None:
    """`up --vehicles-per-process 3` (issue 24): vehicles 1-3 in one process, 4-5 in another
    (`vehicle --count K`), each with its own system id, API port and GCS link; the run is
    `sim`'s bit for bit, and every vehicle streams on the same time grid as alone."""
    short = paper_until(tmp_path / "paper45.toml", 45.0)
    sim = run_sim(short, tmp_path / "sim")
    run = run_to_end(short, tmp_path / "up", "--vehicles-per-process", "3")
    assert run.returncode == sim["returncode"], run.stderr()
    logs = run.out / "logs"
    assert (logs / "vehicles1-3.log").exists() and (logs / "vehicles4-5.log").exists()
    assert not list(logs.glob("vehicle[0-9].log"))
    rep = run.report
    assert rep["layout"]["vehicle_processes"] == 2 and rep["layout"]["agent_processes"] == 5
    assert sorted(map(int, rep["vehicle_counters"])) == IDS  # each vehicle's exit counters
    assert same_run(rep, sim["report"]) == {}
    assert_same_record(run.out / "trajectories.npz", sim["record"])
    grid: dict[int, set[int]] = {}
    for _, m in iter_tlog(run.out / "run.tlog"):
        if m.get_type() == "GLOBAL_POSITION_INT":
            grid.setdefault(m.get_srcSystem(), set()).add(m.time_boot_ms)
    assert sorted(grid) == IDS
    assert all(grid[v] == grid[1] for v in IDS), {v: min(grid[v]) for v in IDS}
    assert run.leftovers == [] and run.busy_ports == []


def test_a_killed_agent_has_a_process_of_its_own_among_grouped_agents(tmp_path: Path) -> None:
    """`--agents-per-process 5 --kill-agent 2@T` (issue 24): agent 2 alone in its process
    (agents 1, 2, 3-5), so the kill ends it and no other agent."""
    short = paper_until(tmp_path / "paper30.toml", 30.0)
    run = run_to_end(short, tmp_path / "up", "--agents-per-process", "5",
                     "--kill-agent", "2@20")
    assert run.returncode == 0, run.stderr()
    rep = run.report
    assert [d["process"] for d in rep["deaths"]] == ["agent2"], rep["deaths"]
    assert rep["processes"]["agent2"] == -signal.SIGKILL
    assert rep["processes"]["agent1"] == 0 and rep["processes"]["agents3-5"] == 0
    assert sorted(map(int, rep["agents"])) == [1, 3, 4, 5]  # each exit summary but 2's
    assert all(a["steps"] == 30 for a in rep["agents"].values())
    assert rep["layout"]["agent_processes"] == 3
    assert run.leftovers == [] and run.busy_ports == []


# --------------------------------------------------------------------------- issue 13


def test_the_live_map_shows_every_uav_its_plan_the_threats_and_fsm_changes(run_paper) -> None:
    notes = run_paper.notes["map"]
    if not notes["browser"]:
        pytest.skip("chromium is not installed")
    samples = [x for x in notes["samples"] if x["t_s"] is not None]
    assert len(samples) >= 10, notes["samples"][-3:]
    times = [x["t_s"] for x in samples]
    assert times == sorted(times) and times[-1] >= 150.0, times[-5:]
    ids = [f"UAV{v}" for v in IDS]
    assert all([r[0] for r in x["rows"]] == ids for x in samples)
    # the states change as the run goes: the table went through S2, S3 and S4 or S5
    seen = [tuple(r[1] for r in x["rows"]) for x in samples]
    changes = sum(a != b for a, b in itertools.pairwise(seen))
    states = {st for row in seen for st in row}
    assert {"S2", "S3"} <= states and states & {"S4", "S5"} and changes >= 2, (states, changes)
    assert samples[-1]["timeline"] >= 5  # the transitions list grew with the run
    # plans: one per UAV once they fly, each with N + 1 points
    n_points = SCENARIO.dmpc.horizon + 1
    late = [x for x in samples if x["t_s"] >= 30.0]
    assert late and all(sorted(u for u, _, _ in x["plans"]) == IDS for x in late)
    assert all(k == n_points and m == n_points for x in late for _, k, m in x["plans"])
    # the scene: every no-fly zone (polygon and enclosing circle) and every radar's range
    first = samples[0]
    assert first["nfz"] >= len(SCENARIO.nfz) and first["nfz_circles"] == len(SCENARIO.nfz)
    assert first["radars"] == [f"ewr{k}" for k in range(len(SCENARIO.ewr))] + [
        f"adr{k}" for k in range(len(SCENARIO.adr))]
    assert any(x["jams"] >= 1 for x in samples), "a jammer line during an S4"
    # the map draws each UAV at its newest telemetry: on a loaded host those are of different
    # moments, and the jamming layouts keep pairs near d_com (idle: 5-10 links at every
    # sample; CI under load saw fewer than 4 in one)
    links = sorted(x["links"] for x in late)
    good = sum(n >= len(IDS) - 1 for n in links)
    assert good >= 0.8 * len(late) and links[0] >= 1, ("the radio links of a formation", links)
    shot = Path(notes["screenshot"])
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 20_000
    print(f"map: {len(samples)} samples, t {times[0]:.0f}-{times[-1]:.0f} s, states {states},"
          f" {samples[-1]['received']} frames received; screenshot {shot}")


def test_a_stalled_browser_loses_the_tlog_nothing(run_paper) -> None:
    """Every agent's FSM value and plan of every step is in the tlog of the run that had a
    stream reading nothing and a Foxglove client that stopped reading (and its report is
    `sim`'s: test_lockstep_up_is_sim_bit_for_bit)."""
    fox = run_paper.notes["foxglove"]
    assert fox["subscribed"] and fox["stalled"].error is None, fox["stalled"].error
    fsm: dict[int, set[int]] = {v: set() for v in IDS}
    plans: dict[int, set[int]] = {v: set() for v in IDS}
    for _, m in iter_tlog(run_paper.out / "run.tlog"):
        if m.get_srcComponent() != AGENT_COMPID:
            continue
        kind = m.get_type()
        if kind == "NAMED_VALUE_INT" and m.name == "FSM":
            fsm[m.get_srcSystem()].add(m.time_boot_ms)
        elif kind == "DEBUG_FLOAT_ARRAY" and m.name == "PLAN":
            plans[m.get_srcSystem()].add(round(m.time_usec / 1000))
    steps = {round(k * DT * 1000) for k in range(SCENARIO.steps)}
    for vid in IDS:
        assert steps <= fsm[vid], (vid, sorted(steps - fsm[vid])[:5])
        assert steps <= plans[vid], (vid, sorted(steps - plans[vid])[:5])


def test_lockstep_up_writes_sims_run_mcap(run_paper, sim_paper_out) -> None:
    """run.mcap of lockstep `up` (its clock's record) and of `sim`: every documented topic,
    one position per UAV per sample at its simulated time, the same messages (topic, log
    time, payload) but the solve times' payloads (wall clock)."""
    assert run_paper.returncode == 0, run_paper.stderr()
    record = load_record(run_paper.out / "trajectories.npz")
    up = assert_run_mcap(run_paper.out / "run.mcap", record)
    sim = read_mcap(sim_paper_out / "run.mcap")[1]
    assert len(up) == len(sim)
    assert without_wall_clock(up) == without_wall_clock(sim)


def test_the_tlog_gives_the_records_plans_and_links_for_a_real_time_runs_mcap(run_paper,
                                                                             ) -> None:
    """A real-time `up` writes its record (and run.mcap) from the tlog: its PLAN and HEARD
    arrays give the clock's plans (float32 on the wire) and whose plans each agent used."""
    from gcs.tlog import record_from_tlog

    clock = load_record(run_paper.out / "trajectories.npz")
    tlog = record_from_tlog(run_paper.out / "run.tlog", SCENARIO)
    assert tlog.plans is not None and clock.plans is not None and tlog.heard is not None
    T = min(len(tlog.t_s), len(clock.t_s)) - 1  # the last sample has no plan
    assert np.allclose(tlog.plans[:T], clock.plans[:T], atol=0.05, equal_nan=False)
    assert (tlog.heard[:T] == clock.heard[:T]).all()


def test_a_foxglove_client_follows_up_in_simulated_time(run_paper) -> None:
    """The live stream of `up --foxglove`: the channels advertised, the server's time
    capability, and a position and a plan topic whose messages come in simulated time."""
    assert re.search(r"Foxglove at ws://127\.0\.0\.1:\d+", run_paper.stderr())
    got = run_paper.notes["foxglove"]["reader"]
    assert got.error is None, got.error
    assert "time" in got.server_info["capabilities"]
    assert set(topics_of(IDS)) <= set(got.channels)
    assert got.channels["/uav1/fix"]["schemaName"] == "foxglove.LocationFix"
    fixes = [ns for t, ns, _ in got.messages if t == "/uav1/fix"]
    plans = [ns for t, ns, _ in got.messages if t == "/uav1/plan"]
    assert len(fixes) > 20 and len(plans) > 20, (len(fixes), len(plans))
    assert fixes == sorted(set(fixes))  # one sample per step, simulated time advancing
    assert fixes[-1] - fixes[0] >= 100e9  # it followed most of the 200 s
    assert all(ns % round(DT * 1e9) == 0 for ns in fixes)  # at control times
    assert got.times_ns == sorted(got.times_ns) and got.times_ns[-1] >= fixes[-1]


def _replay(run: Path, *extra: str) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "formation_sitl_cli", "plot", str(run), "--http",
         "127.0.0.1:0", "--duration", "300", *extra],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    m = re.search(r"at (http://\S+)", line)
    assert m, line + proc.stdout.read() if proc.poll() is not None else line
    return proc, m.group(1)


def test_replay_shows_the_positions_of_the_run_at_a_given_time(run_paper, tmp_path) -> None:
    """The replay page at t, from the run directory and from its tlog alone, against
    trajectories.npz: within 1 m."""
    from browser import chromium_or_skip

    chromium_or_skip()
    from browser import Browser

    record = load_record(run_paper.out / "trajectories.npz")
    tlog_only = tmp_path / "tlog_only"
    tlog_only.mkdir()
    shutil.copy(run_paper.out / "run.tlog", tlog_only / "run.tlog")
    shutil.copy(run_paper.out / "scenario.toml", tlog_only / "scenario.toml")
    with Browser() as b:
        for source in (run_paper.out, tlog_only):
            proc, url = _replay(source)
            try:
                for t in (40.0, 123.0):
                    b.open(f"{url}#t={t:g}")
                    b.wait_for(f"window.fsitl && window.fsitl.frame && "
                               f"window.fsitl.frame.t_s === {t:g}")
                    rows = b.evaluate(
                        "[...document.querySelectorAll('#uav-table tbody tr')].map((r) => "
                        "[r.querySelector('.id').textContent, "
                        "Number(r.querySelector('.north').textContent), "
                        "Number(r.querySelector('.east').textContent)])")
                    k = int(np.flatnonzero(np.isclose(record.t_s, t))[0])
                    for j, vid in enumerate(IDS):
                        name, n, e = rows[j]
                        assert name == f"UAV{vid}"
                        err = math.hypot(n - record.states[k, j, 0], e - record.states[k, j, 1])
                        assert err <= 1.0, (source.name, t, vid, err)
                    plans = b.evaluate("document.querySelectorAll('polyline.plan').length")
                    assert plans == len(IDS), "the replay draws each step's plans from the tlog"
            finally:
                proc.terminate()
                proc.wait(10)
                assert proc.stdout is not None
                proc.stdout.close()


def test_dissolve_and_form_during_a_run_go_s3_s1_s2_s3(run_commands) -> None:
    notes = run_commands.notes
    for action in ("dissolve", "form"):
        rc, out, _wall = notes[action]
        assert rc == 0, f"gcs send {action}: {out}"
        assert f"acknowledged by {len(IDS)}/{len(IDS)}" in out, out
    rep = run_commands.report
    # exit 0 for a clean run, 4 when a safety count is non-zero (re-forming from free flight
    # after `dissolve` can bring two UAVs within d_safe: measured, and said by the exit)
    safety = {k: rep[k] for k in ("separation_violations", "nfz_incursions", "radar_detections",
                                  "comm_violations", "disconnected_steps")}
    print("dissolve/form:", safety, "min separation", rep["min_separation_m"])
    assert run_commands.returncode == (4 if any(safety.values()) else 0), run_commands.stderr()
    tl = [(tr["t_s"], tr["from"], tr["to"], tr["event"])
          for tr in run_commands.report["fsm_timeline"]]
    t_dissolve, t_form = notes["dissolve_sent_t_s"], notes["form_sent_t_s"]
    first_s3 = next(t for t, a, b, e in tl if (a, b, e) == ("S2", "S3", "I2"))
    assert first_s3 <= t_dissolve
    dissolved = [t for t, a, b, e in tl if (a, b, e) == ("S3", "S1", "I9")]
    assert dissolved and t_dissolve <= dissolved[0] <= t_form, tl
    formed = [t for t, a, b, e in tl if (a, b, e) == ("S1", "S2", "I1") and t > dissolved[0]]
    assert formed and formed[0] >= t_form, tl
    again = [t for t, a, b, e in tl if (a, b, e) == ("S2", "S3", "I2") and t > formed[0]]
    assert again, f"the formation did not re-form after `form`: {tl}"
    for vid in IDS:
        t_seen = notes["seen_in_s3_t_s"][vid]
        states = [r["fsm"] for r in run_commands.jsonl(vid) if r["t_s"] >= t_seen]
        trip = [s for k, s in enumerate(states) if k == 0 or s != states[k - 1]]
        assert trip == [3, 1, 2, 3], (vid, trip)
    # capped: the run took at least its simulated time / the cap of wall
    assert run_commands.report["wall_s"] >= 170.0 / COMMANDS_SPEEDUP


# --------------------------------------------------------------------------- hygiene


@pytest.mark.parametrize("name", ["run_paper", "run_paper_loaded", "run_dropout",
                                  "run_sigkill", "run_realtime_late", "run_commands"])
def test_up_leaves_no_process_or_port_behind(name, request) -> None:
    run = request.getfixturevalue(name)
    run: SitlRun = run["up"] if isinstance(run, dict) else run
    assert run.returncode is not None
    assert len(run.children) >= 2 * len(IDS) + 1, "saw up's children while it ran"
    assert run.leftovers == [], f"left behind by `up`: {run.leftovers}"
    assert run.busy_ports == [], f"ports still in use after `up`: {run.busy_ports}"


# --------------------------------------------------------------------------- issue 25


def test_signed_up_is_sims_run_and_an_unsigned_command_is_refused_by_every_vehicle(
        tmp_path: Path) -> None:
    """`up --signing-key K`: the vehicles, the agents and the ground station sign every
    frame with K and the run is `sim`'s bit for bit. A `gcs send dissolve` without the key,
    sent mid-run through the relay, is refused and counted (`unsigned`) by every vehicle:
    no agent answers it and the run does not change (a dissolve taken would leave S3)."""
    key = tmp_path / "signing.key"
    key.write_text("formation secret\n")  # a passphrase: its SHA-256 is the key
    short = paper_until(tmp_path / "paper100.toml", 100.0)
    sim = run_sim(short, tmp_path / "sim")
    run = start_up(short, tmp_path / "up", "--signing-key", str(key), "--speedup", "5")
    try:
        run.wait_for(lambda: all(run.jsonl(v) for v in IDS), RUN_TIMEOUT_S, "every agent steps")
        rc, out, _ = gcs_send("dissolve", run.ports.relay)
        assert rc != 0 and "ACCEPTED" not in out, out
        done_t = max(r[-1]["t_s"] for r in map(run.jsonl, IDS))
        assert done_t < 100.0, "the run ended before the command went out: nothing tested"
        run.finish(timeout_s=RUN_TIMEOUT_S)
    finally:
        run.kill()
    rep = run.report
    assert run.returncode == sim["returncode"], run.stderr()
    assert rep["signing"] is True
    counters = rep["vehicle_counters"]
    assert all(counters[str(v)]["unsigned"] > 0 for v in IDS), counters
    assert all(counters[str(v)]["bad_signature"] == 0 == counters[str(v)]["replay"]
               for v in IDS), counters
    assert all(counters[str(v)]["sp_accepted"] > 0 for v in IDS)  # the agents' setpoints
    # what was refused, in the report and on the summary line
    unsigned = sum(counters[str(v)]["unsigned"] for v in IDS)
    assert rep["refused"]["mavlink"] == {"unsigned": unsigned}, rep["refused"]
    assert rep["refused"]["mesh"] == {} and rep["refused"]["total"] == unsigned
    assert f"REFUSED {unsigned} (MAVLink: unsigned {unsigned})" in run.stderr()
    assert same_run(rep, sim["report"]) == {}
    assert_same_record(run.out / "trajectories.npz", sim["record"])
    assert run.leftovers == [] and run.busy_ports == []


def _intruded_up(tmp_path: Path, *flags: str) -> tuple[SitlRun, dict[str, Any], dict]:
    """A 100 s paper `up` with tests/mesh_intruder.py on its router the whole run: the run,
    `sim`'s, and the intruder's last line."""
    short = paper_until(tmp_path / "paper100.toml", 100.0)
    sim = run_sim(short, tmp_path / "sim")
    run = start_up(short, tmp_path / "up", "--speedup", "5", *flags)
    plain = "--insecure-mesh" in flags
    intruder = subprocess.Popen(
        [sys.executable, str(ROOT / "tests" / "mesh_intruder.py"), "--endpoint",
         f"{'tcp' if plain else 'tls'}/127.0.0.1:{run.ports.zenoh}",
         "--keys", str(run.out / "keys"), "--formation", load_scenario(short).name,
         *(["--plain"] if plain else [])],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    try:
        run.finish(timeout_s=RUN_TIMEOUT_S)
    finally:
        intruder.terminate()
        out, _ = intruder.communicate(timeout=30)
        run.kill()
    done = [json.loads(x) for x in out.splitlines() if x.startswith('{"event": "done"')]
    assert done and done[0]["forged"] > 10, out  # it heard UAV 3 and forged all the while
    return run, sim, done[0]


def test_default_up_keeps_intruders_out_and_stays_sims_run(tmp_path: Path) -> None:
    """Default `up` (mutual TLS, access control on its router), with two intruders on the
    router the whole run (tests/mesh_intruder.py): one without a certificate does not
    connect; one holding UAV 2's certificate hears UAV 3's plans but its forgeries on UAV 3's
    key, on the clock's tick and on UAV 3's token are denied by the router, and its
    forgeries on UAV 2's own key naming UAV 3 are dropped by every agent that hears them and
    counted in report.json's "refused". The run is `sim`'s bit for bit."""
    run, sim, intruder = _intruded_up(tmp_path)
    assert intruder["no_cert"] == "refused", intruder
    rep = run.report
    assert run.returncode == sim["returncode"], run.stderr()
    assert rep["mesh_security"]["mode"] == "mtls" and rep["mesh_security"]["tls"] is True
    mismatch = sum(a["mesh"]["dropped_key_mismatch"] for a in rep["agents"].values())
    assert mismatch > 0, rep["agents"]
    assert rep["refused"]["mesh"].get("dropped_key_mismatch") == mismatch, rep["refused"]
    assert f"REFUSED {rep['refused']['total']}" in run.stderr()
    # UAV 3's forged plans never arrived as newer ones (the issue's 87 'restarts')
    assert all(a["mesh"].get("restarts", 0) == 0 for a in rep["agents"].values())
    diff = same_run(rep, sim["report"])
    mesh_up, mesh_sim = diff.pop("agents.mesh", ({}, {}))
    for i, m in mesh_up.items():  # the refused forgeries aside, each agent heard sim's plans
        n = m.pop("dropped_key_mismatch")
        m["received"] -= n
        m["decoded"] -= n
        assert mesh_sim[i].pop("dropped_key_mismatch") == 0
    assert diff == {} and mesh_up == mesh_sim
    assert_same_record(run.out / "trajectories.npz", sim["record"])
    assert run.leftovers == [] and run.busy_ports == []


def test_the_same_forger_on_an_insecure_mesh_changes_the_run(tmp_path: Path) -> None:
    """The control: with --insecure-mesh (loudly warned, recorded) the same forger, without
    any certificate, gets UAV 3's forged plans taken (restarts counted) and the run is no
    longer `sim`'s: what the certificates and the router's rules stop above."""
    run, sim, _ = _intruded_up(tmp_path, "--insecure-mesh")
    rep = run.report
    assert rep["mesh_security"] == {"mode": "insecure", "tls": False, "access_control": False}
    assert "WARNING: --insecure-mesh" in run.stderr()
    assert "; INSECURE MESH (plain TCP, no access control) -> " in run.stderr()  # the summary
    assert not (run.out / "keys").exists()
    assert sum(a["mesh"].get("restarts", 0) for a in rep["agents"].values()) > 0
    assert same_run(rep, sim["report"]) != {}
    assert run.leftovers == [] and run.busy_ports == []
