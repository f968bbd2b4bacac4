"""`formation-sitl up` leaves no process and no bound port behind, however it ends.

Each run is a real `formation-sitl up` subprocess on a 2-UAV copy of scenarios/paper.toml
(UAVs 1 and 2 only), on ports picked free for the run (`--gcs-port`, `--relay-port`, a
consecutive `--api-base-port` block, `--zenoh-port`), at `--speedup 5`, `--no-figures`.
Ends covered: the scenario's end, SIGINT to `up` (and Ctrl-C at a terminal: SIGINT to the
whole process group), SIGTERM, a port already taken (exit 2 before anything starts), an
agent that dies at start-up, a bad scenario file and bad flags (exit 2, one line).

After `up` has exited: no process whose /proc/<pid>/cmdline names the run's directory or
one of its ports exists, and every port can be bound again (UDP; the zenoh TCP port with
SO_REUSEADDR, as a listener would).

What `up` guarantees about report.json, and so what is asserted: it is written after the
children are stopped on the scenario's end (exit 0) and on SIGINT/SIGTERM (exit 1, every
child's exit status in "processes"); not when start-up fails (exit 1, one line naming the
child and its log) nor on a refused configuration (exit 2, nothing created), nor after a
second Ctrl-C while stopping.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import pytest

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "scenarios" / "paper.toml"
N_UAV = 2
T = TypeVar("T")


def _wait(predicate: Callable[[], T], timeout_s: float, what: str) -> T:
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.05)


def _scenario(path: Path, duration_s: float) -> Path:
    """scenarios/paper.toml with the first N_UAV vehicles and the given duration."""
    text = PAPER.read_text(encoding="utf-8")
    text, n = re.subn(r"(?m)^duration_s = 200\.0", f"duration_s = {duration_s:.1f}", text)
    assert n == 1
    blocks = list(re.finditer(r"\[\[vehicles\]\][^\[]*", text))
    assert len(blocks) == 5
    for m in reversed(blocks[N_UAV:]):
        text = text[:m.start()] + text[m.end():]
    path.write_text(text, encoding="utf-8")
    return path


def _bindable(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        if kind == socket.SOCK_STREAM:  # a listener rebinding over TIME_WAIT, as zenoh does
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
            if kind == socket.SOCK_STREAM:
                s.listen()
        except OSError:
            return False
    return True


def _free_ports() -> dict[str, int]:
    """Distinct free ports: gcs, relay (UDP), api block of N_UAV (UDP), zenoh (TCP)."""
    taken: set[int] = set()

    def pick(kind: int, block: int = 1) -> int:
        for _ in range(200):
            with socket.socket(socket.AF_INET, kind) as s:
                s.bind(("127.0.0.1", 0))
                port = s.getsockname()[1]
            span = set(range(port, port + block))
            if (port + block < 65536 and not span & taken
                    and all(_bindable(p, kind) for p in span)):
                taken.update(span)
                return port
        raise AssertionError("no free port block")

    return {"gcs": pick(socket.SOCK_DGRAM), "relay": pick(socket.SOCK_DGRAM),
            "api": pick(socket.SOCK_DGRAM, N_UAV), "zenoh": pick(socket.SOCK_STREAM)}


@dataclass
class Up:
    root: Path
    scenario: Path
    out: Path
    ports: dict[str, int]
    proc: subprocess.Popen[bytes] | None = None

    @property
    def udp_ports(self) -> list[int]:
        api = self.ports["api"]
        return [self.ports["gcs"], self.ports["relay"], *range(api, api + N_UAV)]

    def argv(self, *extra: str) -> list[str]:
        p = self.ports
        return [sys.executable, "-m", "formation_sitl_cli", "up", str(self.scenario),
                "--out", str(self.out), "--speedup", "5", "--no-figures",
                "--gcs-port", str(p["gcs"]), "--relay-port", str(p["relay"]),
                "--api-base-port", str(p["api"]), "--zenoh-port", str(p["zenoh"]), *extra]

    def start(self, *extra: str, sigint_ignored: bool = False) -> subprocess.Popen[bytes]:
        def as_background_job() -> None:  # what a non-interactive shell does for `cmd &`
            signal.signal(signal.SIGINT, signal.SIG_IGN)

        with (self.root / "up.stdout").open("wb") as so, \
                (self.root / "up.stderr").open("wb") as se:
            # its own session: a "terminal Ctrl-C" can go to its group and nothing else
            self.proc = subprocess.Popen(self.argv(*extra), stdout=so, stderr=se,
                                         stdin=subprocess.DEVNULL, cwd=REPO,
                                         start_new_session=True,
                                         preexec_fn=as_background_job if sigint_ignored else None)
        return self.proc

    def run(self, *extra: str, timeout_s: float = 30.0) -> int:
        return self.start(*extra).wait(timeout=timeout_s)

    @property
    def stdout(self) -> str:
        return (self.root / "up.stdout").read_text(encoding="utf-8", errors="replace")

    @property
    def stderr(self) -> str:
        return (self.root / "up.stderr").read_text(encoding="utf-8", errors="replace")

    def needles(self) -> list[str]:
        return [str(self.root), *(f"127.0.0.1:{p}" for p in (*self.udp_ports,
                                                             self.ports["zenoh"]))]

    def processes(self) -> dict[int, str]:
        """Every process (but this one) whose command line names the run's dir or ports."""
        found = {}
        needles = self.needles()
        for entry in os.listdir("/proc"):
            if not entry.isdigit() or int(entry) == os.getpid():
                continue
            with contextlib.suppress(OSError):
                raw = Path(f"/proc/{entry}/cmdline").read_bytes()
                cmd = raw.replace(b"\0", b" ").decode(errors="replace")
                if any(n in cmd for n in needles):
                    found[int(entry)] = cmd
        return found

    def busy_ports(self) -> list[str]:
        busy = [f"udp {p}" for p in self.udp_ports if not _bindable(p, socket.SOCK_DGRAM)]
        if not _bindable(self.ports["zenoh"], socket.SOCK_STREAM):
            busy.append(f"tcp {self.ports['zenoh']}")
        return busy

    def assert_nothing_left(self) -> None:
        assert self.proc is not None and self.proc.returncode is not None
        left = self.processes()
        assert not left, f"processes left behind by up: {left}"
        assert not self.busy_ports(), f"ports still bound after up: {self.busy_ports()}"

    def report(self) -> dict:
        return json.loads((self.out / "report.json").read_text(encoding="utf-8"))

    def wait_running(self) -> None:
        """Until both agents have their vehicle in GUIDED: every child is up."""
        def ready() -> bool:
            assert self.proc is not None
            assert self.proc.poll() is None, f"up exited early: {self.stderr}"
            for vid in range(1, N_UAV + 1):
                with contextlib.suppress(OSError):
                    log = (self.out / "logs" / f"agent{vid}.log").read_text(errors="replace")
                    if "vehicle in GUIDED" in log:
                        continue
                return False
            return True

        _wait(ready, 90.0, "both agents to fly their vehicle")


@pytest.fixture
def up(tmp_path: Path) -> Iterator[Up]:
    run = Up(root=tmp_path, scenario=_scenario(tmp_path / "two.toml", 60.0),
             out=tmp_path / "out", ports=_free_ports())
    try:
        yield run
    finally:
        if run.proc is not None and run.proc.poll() is None:
            run.proc.kill()  # its children follow (PR_SET_PDEATHSIG); and are reaped below
            run.proc.wait(timeout=10)
        with contextlib.suppress(AssertionError):
            _wait(lambda: not run.processes(), 10.0, "children of a killed up to exit")
        for pid in run.processes():  # only processes naming this test's own directory/ports
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


@pytest.fixture(scope="module", autouse=True)
def _compiled_solver() -> None:
    """Compile (or load from numba's cache) the solver once, before `up` needs it."""
    from formation_core.scenario import load_scenario
    from onboard.agent import warmup

    warmup(load_scenario(PAPER))


def _stderr_lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


def test_normal_end_stops_everything_and_writes_the_report(up: Up) -> None:
    path = _scenario(up.scenario, 20.0)
    text, n = re.subn(r"(?m)^seed = \d+", "seed = 4242", path.read_text(encoding="utf-8"))
    assert n == 1
    path.write_text(text, encoding="utf-8")
    rc = up.run(timeout_s=120.0)
    assert rc == 0, up.stderr
    up.assert_nothing_left()
    report = up.report()
    assert report["mode"] == "sitl" and report["vehicles"] == N_UAV
    assert report["seed"] == 4242  # the scenario's: the agents' random streams
    assert report["interrupted"] is False
    assert report["deaths"] == [], report["deaths"]
    names = {"gcs", "clock", "router",
             *(f"{k}{i}" for k in ("agent", "vehicle") for i in range(1, N_UAV + 1))}
    assert set(report["processes"]) == names
    # a clean end is clean for every child: none was killed by a signal
    assert all(rc == 0 for rc in report["processes"].values()), report["processes"]
    assert report["fsm_timeline"][0]["event"] == "I1"
    assert (up.out / "run.tlog").stat().st_size > 0
    assert "done in" in up.stdout
    # each vehicle's exit counters, from its log's exit line
    counters = report["vehicle_counters"]
    assert set(counters) == {str(i) for i in range(1, N_UAV + 1)}, counters
    for c in counters.values():
        assert c["sp_accepted"] > 0 and c["bad_crc"] == 0 and "failsafe" in c, c


@pytest.mark.parametrize("how", ["sigint", "ctrl-c-group", "sigterm", "sigint-background-job"])
def test_interrupt_mid_run_stops_everything(up: Up, how: str) -> None:
    proc = up.start(sigint_ignored=how == "sigint-background-job")
    up.wait_running()
    running = up.processes()
    # the scan sees the run: up, the ground station, the clock, the router, every agent and
    # vehicle
    assert len(running) >= 1 + 1 + 1 + 1 + 2 * N_UAV, running
    t0 = time.monotonic()
    if how in ("sigint", "sigint-background-job"):
        proc.send_signal(signal.SIGINT)
    elif how == "ctrl-c-group":  # what a terminal does: SIGINT to the foreground group
        os.killpg(proc.pid, signal.SIGINT)
    else:
        proc.send_signal(signal.SIGTERM)
    rc = proc.wait(timeout=60.0)
    stop_s = time.monotonic() - t0
    # stopped before the scenario's end: exit as the shell reports that signal (130, 143)
    want = 128 + (signal.SIGTERM if how == "sigterm" else signal.SIGINT)
    assert rc == want, up.stderr
    assert "interrupted, stopping" in up.stderr
    up.assert_nothing_left()
    # every child was stopped and reaped by up: each exited cleanly on its signal; after a
    # terminal's Ctrl-C a child may already be shutting down on its own SIGINT when up's
    # SIGTERM comes (Python resets its handlers at exit): killed by that SIGTERM, then. Never
    # a crash, never SIGKILL (a child that ignored SIGTERM for 5 s).
    report = up.report()
    assert report["interrupted"] is True
    assert report["deaths"] == []
    assert len(report["processes"]) == 3 + 2 * N_UAV  # gcs, clock, router, agents, vehicles
    ok = {0, -signal.SIGTERM} if how == "ctrl-c-group" else {0}
    assert set(report["processes"].values()) <= ok, report["processes"]
    print(f"\n{how}: up exited {stop_s:.1f} s after the signal")


def test_second_ctrl_c_while_stopping_still_leaves_nothing(up: Up) -> None:
    """An impatient user: Ctrl-C twice. The second KeyboardInterrupt lands in up's stop
    (a traceback, no report.json, children not waited for), but nothing survives it for
    long: the children got the SIGINTs too, and die with their parent (PR_SET_PDEATHSIG)."""
    proc = up.start()
    up.wait_running()
    os.killpg(proc.pid, signal.SIGINT)
    time.sleep(0.05)  # the second press comes while the first is being handled
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGINT)
    proc.wait(timeout=60.0)
    _wait(lambda: not up.processes(), 10.0, "no process of the run left")
    assert not up.busy_ports(), up.busy_ports()


@pytest.mark.parametrize("which", ["zenoh", "gcs", "api"])
def test_a_port_in_use_exits_2_before_starting_anything(up: Up, which: str) -> None:
    port = up.ports[which] + (N_UAV - 1 if which == "api" else 0)  # api: the block's last
    kind = socket.SOCK_STREAM if which == "zenoh" else socket.SOCK_DGRAM
    with socket.socket(socket.AF_INET, kind) as holder:
        holder.bind(("127.0.0.1", port))
        if kind == socket.SOCK_STREAM:
            holder.listen()  # another zenoh router on the port
        rc = up.run(timeout_s=60.0)
        lines = _stderr_lines(up.stderr)
        assert rc == 2, up.stderr
        assert len(lines) == 1 and "ports in use" in lines[0] and str(port) in lines[0], lines
        assert {"zenoh": "--zenoh-port", "gcs": "--gcs-port",
                "api": "--api-base-port"}[which] in lines[0]
        assert not up.out.exists()  # nothing was started or written
        assert not up.processes()
    assert not up.busy_ports()


def test_an_agent_that_dies_at_start_up_stops_the_others(up: Up) -> None:
    # agent 2's jsonl log cannot be opened (a directory of that name): it exits at start-up
    (up.out / "logs" / "agent2.jsonl").mkdir(parents=True)
    rc = up.run(timeout_s=120.0)
    assert rc == 1, up.stderr
    lines = _stderr_lines(up.stderr)
    assert lines and "agent2 did not start" in lines[-1], lines
    assert str(up.out / "logs" / "agent2.log") in lines[-1]
    # the agent refuses it at start-up, in one line (no traceback)
    log = (up.out / "logs" / "agent2.log").read_text()
    assert "--log-jsonl" in log and "is a directory" in log and "Traceback" not in log, log
    # and the run still has its report, saying why
    report = up.report()
    assert "agent2 did not start" in report["error"], report.get("error")
    assert report["processes"]["agent2"] == 2, report["processes"]
    # the ground station and agent 1 had started: they were stopped; no vehicle was started
    assert (up.out / "logs" / "gcs.log").exists()
    assert "mesh open" in (up.out / "logs" / "agent1.log").read_text()
    assert not (up.out / "logs" / "vehicle1.log").exists()
    up.assert_nothing_left()


@pytest.mark.parametrize(("old", "new", "key"), [
    ("dt_s = 1.0 ", "dt_s = -1.0 ", "scenario.dt_s"),
    ("v_max_mps = 200.0", 'v_max_mps = "fast"', "limits.v_max_mps"),
    ("jam_m = 500.0 ", "jam_m = 500.0\njam_mm = 1.0 ", "threats.adr[0].jam_mm"),
])
def test_bad_scenario_file_exits_2_with_one_line_naming_the_key(
        up: Up, old: str, new: str, key: str) -> None:
    text = up.scenario.read_text(encoding="utf-8")
    assert text.count(old) == 1
    bad = up.root / "bad.toml"
    bad.write_text(text.replace(old, new), encoding="utf-8")
    up.scenario = bad
    rc = up.run(timeout_s=60.0)
    lines = _stderr_lines(up.stderr)
    assert rc == 2
    assert len(lines) == 1, lines
    assert lines[0].startswith("formation-sitl up: ") and "bad.toml" in lines[0]
    assert key in lines[0], lines
    assert up.stdout == ""
    assert not up.out.exists()
    up.assert_nothing_left()


@pytest.mark.parametrize(("flags", "key"), [
    (("--speedup", "0"), "--speedup"),
    (("--speedup", "abc"), "--speedup"),
    (("--loss", "2"), "--loss"),
    (("--kill-agent", "x"), "--kill-agent"),
    (("--no-such-flag",), "--no-such-flag"),
    (("--kill-agent", "3@1"), "--kill-agent"),  # the 2-UAV scenario has no UAV 3
    (("--blackout", "1:1:2:3"), "--blackout"),
    (("--gcs-url", "bogus"), "--gcs-url"),
    (("--gcs-port", "70000"), "--gcs-port"),
])
def test_bad_flag_exits_2_with_one_line_naming_it(up: Up, flags: tuple[str, ...],
                                                   key: str) -> None:
    rc = up.run(*flags, timeout_s=60.0)
    lines = _stderr_lines(up.stderr)
    assert rc == 2
    assert len(lines) == 1, lines
    assert lines[0].startswith("formation-sitl up: ") and key in lines[0], lines
    assert not up.out.exists()
    up.assert_nothing_left()
