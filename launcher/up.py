"""`formation-sitl up`: the real SITL on one machine, and `formation-sitl demo`.

Starts the solver warm-up and a zenoh router (`formation-sitl router`), the
recording ground station, the lockstep clock, one agent process and one vehicle process per
UAV — each as the same `formation-sitl ...` command a user would type — and supervises them: a
child that dies is reported, not hidden; everything is stopped on the scenario's end, on
Ctrl-C, on SIGTERM, on error and on timeout (children also get SIGTERM if this process dies,
via PR_SET_PDEATHSIG). Lockstep (the default): simulated time advances one control step at a
time when every live UAV has acted (clock/, docs/SITL.md), so the run is the same on any
host and at any load, and the same as `sim`. `--realtime`: the free-running SITL paced by the
wall clock, which measures its own lateness. Afterwards it writes DIR/report.json (same keys
as `sim`; from the clock's record in lockstep, from the ground station's tlog in real time),
DIR/run.tlog, DIR/trajectories.npz, per-process logs in DIR/logs/, and the figures.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from engine.outcome import finish_run
from formation_core.errors import ConfigError, ScenarioError
from formation_core.scenario import Scenario, load_scenario
from launcher import OneLineParser, out_problem, resolve_scenario, shipped_scenario
from launcher.live import LiveView
from wire.ports import MAX_UAVS, api_port
from wire.session import LOCKSTEP_LEASE_MS

WARMUP_TIMEOUT_S = 1800.0  # wall: the solver's first compilation on a cold cache
REPO = Path(__file__).resolve().parents[1]
PAPER = shipped_scenario("paper")
_PR_SET_PDEATHSIG = 1
AGENT_EXIT_GRACE_S = 3.0  # wall: agents stop themselves at the scenario's end
DEMO_SPEEDUP = 10.0
DEMO_OUT = Path("out/demo")
DEMO_HTTP = "127.0.0.1:8765"
GCS_STOP_GRACE_S = 40.0  # its drain takes at most 30 s


def _die_with_parent() -> None:  # runs in the child between fork and exec
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def _die_with_parent_niced() -> None:
    """For the recording ground station: it must never take CPU from the control loops
    (its socket buffer absorbs the delay), so it runs at a lower priority."""
    _die_with_parent()
    with contextlib.suppress(OSError):
        os.nice(10)


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    expected_exit: bool = False
    started_wall: float = 0.0
    background: bool = False  # lower CPU priority (the recording ground station)
    ready_lines: int = 1  # readiness lines it prints (an agent process hosting K agents: K)

    def start(self, env: dict[str, str]) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = self.log_path.open("w", encoding="utf-8")
        self.proc = subprocess.Popen(
            self.argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            env=env, preexec_fn=_die_with_parent_niced if self.background else _die_with_parent,
            cwd=str(REPO),
        )
        log.close()
        self.started_wall = time.monotonic()

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def stop(self, grace_s: float = 5.0) -> int | None:
        p = self.proc
        if p is None:
            return None
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(signal.SIGTERM)
            try:
                p.wait(grace_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    p.kill()
                p.wait(5.0)
        return p.returncode


@dataclass
class UpConfig:
    scenario_path: Path
    scenario: Scenario
    out: Path
    speedup: float | None = None  # lockstep: a cap (None: as fast as the CPU allows)
    realtime: bool = False  # wall-clock paced at `speedup` (default 1), the old free run
    allow_late: bool = False
    loss: float | None = None
    latency_ms: float | None = None
    blackouts: list[str] = field(default_factory=list)
    gcs: bool = True
    gcs_port: int = 14550
    relay_port: int = 14551  # the recording GCS's MAVLink relay: `gcs send` goes through it
    api_base_port: int | None = None  # None: wire.ports' layout (PX4's for UAVs 1-10)
    zenoh_port: int = 7447
    zenoh_connect: list[str] = field(default_factory=list)
    kill_agent: list[tuple[int, float]] = field(default_factory=list)
    figures: bool = True
    startup_timeout_s: float = 120.0
    extra_gcs_url: list[str] = field(default_factory=list)
    hang_grace_s: float = 60.0
    live: bool = False  # a live view in the terminal
    http: tuple[str, int] | None = None  # the ground station's browser map
    agents_per_process: int = 1  # `agent --count K`: K agents share one process (lockstep)
    argv: list[str] = field(default_factory=list)  # the command line, for provenance.json

    @property
    def pace(self) -> float:
        """Simulated s per wall s the run is paced at (lockstep: at most)."""
        if self.speedup is not None:
            return self.speedup
        return 1.0 if self.realtime else math.inf


def cli_argv(*args: str) -> list[str]:
    """The command a user would type (`formation-sitl ...`), run with this interpreter."""
    return [sys.executable, "-m", "formation_sitl_cli", *args]


def port_free(port: int, kind: int = socket.SOCK_DGRAM) -> bool:
    """True if `port` on 127.0.0.1 can be bound now (TCP: TIME_WAIT does not count)."""
    with socket.socket(socket.AF_INET, kind) as s:
        if kind == socket.SOCK_STREAM:  # a listener may rebind over TIME_WAIT, as zenoh does
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _wait_exit(children: Sequence[Child], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while any(ch.returncode is None for ch in children) and time.monotonic() < deadline:
        time.sleep(0.05)


def _ready_lines(path: Path, role: str) -> list[dict[str, Any]]:
    """The child's readiness lines in its log: JSON objects whose "ready" is `role` (an
    agent process hosting K agents prints K)."""
    out: list[dict[str, Any]] = []
    with contextlib.suppress(OSError):
        for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
            if line.startswith("{") and f'"ready": "{role}"' in line:
                with contextlib.suppress(ValueError):
                    obj = json.loads(line)
                    if isinstance(obj, dict) and obj.get("ready") == role:
                        out.append(obj)
    return out


def _ready_in(path: Path, role: str, lines: int = 1) -> bool:
    """The log holds the child's `lines` readiness lines."""
    return len(_ready_lines(path, role)) >= lines


def agent_groups(ids: Sequence[int], per_process: int) -> list[list[int]]:
    """The agents of each agent process: runs of consecutive ids (`agent --id I --count K`
    hosts I..I+K-1), at most `per_process` each."""
    groups: list[list[int]] = []
    for vid in sorted(ids):
        if groups and vid == groups[-1][-1] + 1 and len(groups[-1]) < per_process:
            groups[-1].append(vid)
        else:
            groups.append([vid])
    return groups


def _wait_ready(proc: Child, role: str, deadline: float, exits: bool = False) -> bool:
    """Wait for `proc`'s readiness line `{"ready": role, ...}` (the contract every command
    that up starts keeps, docs/SITL.md); with `exits`, also for its exit status 0."""
    while time.monotonic() < deadline:
        rc = proc.returncode
        if rc is not None:
            return exits and rc == 0 and _ready_in(proc.log_path, role, proc.ready_lines)
        if not exits and _ready_in(proc.log_path, role, proc.ready_lines):
            return True
        time.sleep(0.1)
    return False


class Launcher:
    def __init__(self, cfg: UpConfig) -> None:
        self.cfg = cfg
        self.children: list[Child] = []
        self.deaths: list[dict[str, Any]] = []
        # the signal that stopped the run early (SIGINT for Ctrl-C), for the shell's 128 + N
        self.stop_signal: int | None = None
        self.timed_out = False
        self.start_error: str | None = None
        self.logs = cfg.out / "logs"

    def _plan(self) -> tuple[list[Child], list[Child], Child | None, Child | None]:
        c = self.cfg
        sc = c.scenario
        scen = str(c.scenario_path)
        duration = f"{sc.duration_s:g}"
        zenoh = self.zenoh_endpoints
        agents, vehicles = [], []
        for group in agent_groups(sc.ids, c.agents_per_process):
            vid = group[0]
            api = api_port(vid, c.api_base_port)
            argv = ["agent", "--id", str(vid), "--scenario", scen, "--duration", duration]
            if len(group) == 1:
                argv += ["--mavlink-url", f"udpin:127.0.0.1:{api}",
                         "--log-jsonl", str(self.logs / f"agent{vid}.jsonl")]
            else:  # each agent's port as its own process would have it
                argv += ["--count", str(len(group)),
                         "--log-jsonl", str(self.logs / "agent{id}.jsonl")]
                if c.api_base_port is not None:
                    argv += ["--mavlink-url", f"udpin:127.0.0.1:{api}"]
            for ep in zenoh:
                argv += ["--zenoh-connect", ep]
            argv += ["--zenoh-mode", "client"]
            if not c.realtime:
                argv += ["--lockstep"]
            if c.loss is not None:
                argv += ["--loss", f"{c.loss:g}"]
            if c.latency_ms is not None:
                argv += ["--latency-ms", f"{c.latency_ms:g}"]
            for b in c.blackouts:
                argv += ["--blackout", b]
            name = f"agent{vid}" if len(group) == 1 else f"agents{vid}-{group[-1]}"
            agents.append(Child(name, cli_argv(*argv), self.logs / f"{name}.log",
                                ready_lines=len(group)))
        for vid in sc.ids:
            api = api_port(vid, c.api_base_port)
            vargv = ["vehicle", "--id", str(vid), "--scenario", scen,
                     "--gcs-url", f"udpout:127.0.0.1:{c.gcs_port}",
                     "--api-url", f"udpout:127.0.0.1:{api}", "--duration", duration]
            if c.realtime:
                vargv += ["--speedup", f"{c.pace:g}", "--epoch", "{epoch}"]
            else:
                vargv += ["--lockstep"]
                for ep in zenoh:
                    vargv += ["--zenoh-connect", ep]
            for url in c.extra_gcs_url:
                vargv += ["--gcs-url", url]
            vehicles.append(
                Child(f"vehicle{vid}", cli_argv(*vargv), self.logs / f"vehicle{vid}.log"))
        gcs = None
        if c.gcs:
            gcs = Child("gcs", cli_argv(
                "gcs", "--listen", f"udpin:127.0.0.1:{c.gcs_port}", "--tlog",
                str(c.out / "run.tlog"), "--scenario", scen, "--no-view",
                "--relay", f"udpin:127.0.0.1:{c.relay_port}",
                "--snapshot", str(c.out / "gcs_snapshot.json"),
                *(["--http", f"{c.http[0]}:{c.http[1]}"] if c.http else [])),
                self.logs / "gcs.log", background=True)
        clock = None
        if not c.realtime:
            cargv = ["clock", "--scenario", scen, "--out", str(c.out),
                     "--hang-grace-s", f"{c.hang_grace_s:g}"]
            if math.isfinite(c.pace):
                cargv += ["--speedup", f"{c.pace:g}"]
            for ep in zenoh:
                cargv += ["--zenoh-connect", ep]
            clock = Child("clock", cli_argv(*cargv), self.logs / "clock.log")
        return agents, vehicles, gcs, clock

    @property
    def zenoh_endpoints(self) -> list[str]:
        return self.cfg.zenoh_connect or [f"tcp/127.0.0.1:{self.cfg.zenoh_port}"]

    def run(self) -> int:
        c = self.cfg
        c.out.mkdir(parents=True, exist_ok=True)
        self.logs.mkdir(parents=True, exist_ok=True)
        for name in ("report.json", "trajectories.npz", "clock.json"):  # not a stale run's
            (c.out / name).unlink(missing_ok=True)
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        agents, vehicles, gcs, clock = self._plan()
        view = None
        wall0 = time.monotonic()
        try:
            deadline = time.monotonic() + c.startup_timeout_s
            # compile the solver once (numba caches it on disk), so the agents load it
            # instead of compiling it N times at once; meanwhile the router starts
            warm = Child("warmup", cli_argv("agent", "--warmup", "--scenario",
                                            str(c.scenario_path)), self.logs / "warmup.log")
            self._warm = warm
            warm.start(env)
            if not c.zenoh_connect:
                rargv = ["router", "--listen", f"tcp/127.0.0.1:{c.zenoh_port}"]
                if not c.realtime:  # a starved router must not take everyone's tokens
                    rargv += ["--lease-ms", str(LOCKSTEP_LEASE_MS)]
                router = Child("router", cli_argv(*rargv), self.logs / "router.log")
                self._start(router, env)
                if not _wait_ready(router, "router", deadline):
                    raise ConfigError(f"the zenoh router did not start (see {router.log_path})")
            # compiling on a cold cache may take minutes on a slow host: its own limit, and the
            # start-up timeout counts from when it is done
            if not _wait_ready(warm, "warmup", time.monotonic() + WARMUP_TIMEOUT_S, exits=True):
                warm.stop()
                raise ConfigError(f"the solver warm-up failed (see {warm.log_path})")
            deadline = time.monotonic() + c.startup_timeout_s
            if gcs is not None:
                self._start(gcs, env)
            # the recording ground station must be listening before the first vehicle
            # packet, or the tlog loses the start of the run
            if gcs is not None and not _wait_ready(gcs, "gcs", deadline):
                raise ConfigError(f"gcs did not start (see {gcs.log_path})")
            if gcs is not None and c.http is not None:
                url = _ready_lines(gcs.log_path, "gcs")[0].get("http")
                print(f"formation-sitl up: map at {url}", file=sys.stderr, flush=True)
            if clock is not None:
                # lockstep: nothing moves before the clock has seen every vehicle and agent
                # on the mesh; the vehicles start once every agent said it is ready, so an
                # agent that cannot start stops the run before any vehicle exists
                view = LiveView(c.scenario, self.zenoh_endpoints, live=c.live)
                self._start(clock, env)
                for a in agents:
                    self._start(a, env)
                for ch, role in ((clock, "clock"), *((a, "agent") for a in agents)):
                    if not _wait_ready(ch, role, deadline):
                        raise ConfigError(f"{ch.name} did not start (see {ch.log_path})")
                for v in vehicles:
                    self._start(v, env)
                self._supervise_lockstep(clock, vehicles, agents, view)
                _wait_exit([*agents, *vehicles], AGENT_EXIT_GRACE_S)
                return self._finish_after_stop(view, wall0)
            for a in agents:
                self._start(a, env)
            for a in agents:
                if not _wait_ready(a, "agent", deadline):
                    raise ConfigError(f"{a.name} did not start (see {a.log_path})")
            # one epoch for all vehicles: their simulated clocks (and so the agents') agree.
            # Every vehicle must be up before it (~0.7 s of CPU to start one, all at once on
            # a small machine): a vehicle that starts late begins at t > 0 without its agent
            epoch = time.time() + 1.5 + 0.5 * len(vehicles)
            for v in vehicles:
                v.argv = [a.replace("{epoch}", f"{epoch:.6f}") for a in v.argv]
                self._start(v, env)
            t_vehicles = time.monotonic() + (epoch - time.time())
            self._supervise(vehicles, agents, t_vehicles)
            # the agents end by themselves after their vehicle's last telemetry: let them
            # finish, or the SIGTERM lands in their interpreter's shutdown (handlers reset)
            # and a clean run reports them killed (-15)
            _wait_exit(agents, AGENT_EXIT_GRACE_S)
        except ConfigError as exc:  # a child did not start: stop the others, still report
            self.start_error = str(exc)
        except KeyboardInterrupt:
            print("formation-sitl up: interrupted, stopping", file=sys.stderr)
            if self.stop_signal is None:  # Python's own handler (run() called directly)
                self.stop_signal = signal.SIGINT
        finally:
            if not self._stopped:
                self._stop(view)
        return self._finish(time.monotonic() - wall0)

    _stopped = False
    _warm: Child | None = None

    def _stop(self, view: LiveView | None) -> None:
        # a second Ctrl-C must not cut the stop short: children are still being stopped
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
        self._stopped = True
        if view is not None:
            view.close()
        if self._warm is not None:  # a start-up cut short while it compiles
            self._warm.stop()
        self._stop_all()  # the router among them, last

    def _finish_after_stop(self, view: LiveView | None, wall0: float) -> int:
        self._stop(view)
        return self._finish(time.monotonic() - wall0)

    def _start(self, child: Child, env: dict[str, str]) -> None:
        child.start(env)
        self.children.append(child)

    def _kill(self, agents: list[Child], vid: int, t_kill: float) -> None:
        for a in agents:
            if a.name == f"agent{vid}" and a.proc is not None:
                a.expected_exit = True
                a.proc.kill()
                self.deaths.append({"process": a.name, "uav": vid, "at_sim_s": t_kill,
                                    "returncode": -signal.SIGKILL, "killed_by": "--kill-agent"})

    def _check_children(self, vehicles: list[Child], agents: list[Child], t0: float,
                        reported: set[str]) -> None:
        now = time.monotonic()
        for ch in self.children:
            rc = ch.returncode
            if rc is not None and ch.name not in reported and not ch.expected_exit:
                done = ch in vehicles or ch in agents or ch.name == "clock"
                if rc != 0 or not done:
                    self.deaths.append({"process": ch.name, "returncode": rc,
                                        "at_wall_s": round(now - t0, 2)})
                    print(f"formation-sitl up: {ch.name} exited with {rc} "
                          f"(log: {ch.log_path})", file=sys.stderr)
                reported.add(ch.name)

    def _supervise(self, vehicles: list[Child], agents: list[Child], t0: float) -> None:
        """Free-running (--realtime): the vehicles' clocks run from t0 at the pace."""
        c = self.cfg
        duration_wall = c.scenario.duration_s / c.pace
        hard_deadline = t0 + duration_wall + 60.0
        kills = sorted(c.kill_agent, key=lambda k: k[1])
        reported: set[str] = set()
        while True:
            now = time.monotonic()
            while kills and now - t0 >= kills[0][1] / c.pace:
                self._kill(agents, *kills.pop(0))
            self._check_children(vehicles, agents, t0, reported)
            if all(v.returncode is not None for v in vehicles):
                return
            if now > hard_deadline:
                print("formation-sitl up: timeout, stopping", file=sys.stderr)
                self.timed_out = True
                return
            time.sleep(0.1)

    def _supervise_lockstep(self, clock: Child, vehicles: list[Child], agents: list[Child],
                            view: LiveView) -> None:
        """Lockstep: until the clock is done. Kills happen at simulated times (the ticks);
        with no new tick for longer than the clock's own start-up and hang limits, stop."""
        c = self.cfg
        t0 = time.monotonic()
        kills = sorted(c.kill_agent, key=lambda k: k[1])
        reported: set[str] = set()
        stall_s = c.startup_timeout_s + c.hang_grace_s + 60.0
        last_k, last_change = -1, t0
        while True:
            now = time.monotonic()
            tick = view.latest
            if tick is not None:
                while kills and tick.t_s >= kills[0][1]:
                    self._kill(agents, *kills.pop(0))
                if tick.k != last_k:
                    last_k, last_change = tick.k, now
            self._check_children(vehicles, agents, t0, reported)
            view.refresh()
            if clock.returncode is not None:
                return
            if now - last_change > stall_s:
                print("formation-sitl up: no step for "
                      f"{stall_s:g} s, stopping", file=sys.stderr)
                self.timed_out = True
                return
            time.sleep(0.05)

    def _stop_all(self) -> None:
        # agents and vehicles first; the ground station then, so its tlog holds everything;
        # the router last, so the others leave the mesh cleanly
        last = ("gcs", "router")
        order = [ch for ch in self.children if ch.name not in last] + [
            ch for name in last for ch in self.children if ch.name == name]
        for ch in order:
            ch.expected_exit = True
            # the ground station first reads its backlog into the tlog (gcs.station.drain)
            ch.stop(GCS_STOP_GRACE_S if ch.name == "gcs" else 5.0)

    def _finish(self, wall_s: float) -> int:
        return finish_run(self, wall_s)


def _parse_kill(text: str) -> tuple[int, float]:
    try:
        vid_s, t_s = text.split("@")
        vid, t = int(vid_s), float(t_s)
    except ValueError:
        raise ConfigError(f"--kill-agent {text!r}: expected ID@SIM_SECONDS, e.g. 3@60") from None
    if vid < 1 or not math.isfinite(t) or t < 0:
        raise ConfigError(f"--kill-agent {text!r}: expected ID@SIM_SECONDS, e.g. 3@60")
    return vid, t


def build_parser(prog: str = "formation-sitl up", demo: bool = False
                 ) -> argparse.ArgumentParser:
    """`up`'s flags; with `demo`, `demo`'s: no scenario, other defaults for --out/--speedup."""
    if demo:
        p: argparse.ArgumentParser = OneLineParser(prog=prog, description=(
            "`formation-sitl up` on the paper's scenario (the shipped scenarios/paper.toml), "
            f"by default at --speedup {DEMO_SPEEDUP:g} with its output in {DEMO_OUT}/. "
            "Takes no scenario; every other flag of `up` is accepted."))
    else:
        p = OneLineParser(prog=prog, description=__doc__.split("\n")[0])
        p.add_argument("scenario", type=Path,
                       help="scenario TOML file, or a shipped one by name (paper, turns, swarm)")
    p.add_argument("--out", type=Path, default=DEMO_OUT if demo else Path("out/up"),
                   help="run directory: report.json, run.tlog, logs/, figures "
                        "(default %(default)s)")
    p.add_argument("--speedup", type=float, default=DEMO_SPEEDUP if demo else None,
                   help="lockstep: at most X simulated seconds per wall second "
                        + (f"(default {DEMO_SPEEDUP:g})" if demo
                           else "(default: as fast as the CPU allows)")
                        + "; with --realtime: the pace, in (0, 100] (default 1)")
    p.add_argument("--realtime", action="store_true",
                   help="free-running instead of lockstep: vehicles paced by the wall clock, "
                        "agents keep up or miss deadlines; a late run is marked "
                        "realtime_valid: false and exits 3")
    p.add_argument("--allow-late", action="store_true",
                   help="with --realtime: exit 0/4 even when deadlines were missed")
    p.add_argument("--hang-grace-s", type=float, default=60.0,
                   help="lockstep: wall seconds without progress before a process counts as "
                        "hung; deaths are seen at once (default %(default)g)")
    p.add_argument("--loss", type=float, default=None, help="plan loss probability, every link")
    p.add_argument("--latency-ms", type=float, default=None, help="plan latency, every link")
    p.add_argument("--blackout", action="append", default=[], metavar="ID:START:END[:PEER]",
                   help="vehicle ID (* for all) hears and is heard by nobody (only the link "
                        "ID <-> PEER with PEER) for START <= t < END simulated s; repeatable, "
                        "added to the scenario's blackouts")
    p.add_argument("--no-gcs", action="store_true", help="no recording ground station")
    p.add_argument("--gcs-port", type=int, default=14550,
                   help="UDP port of the recording ground station, vehicles send their "
                        "telemetry to it (default %(default)s)")
    p.add_argument("--relay-port", type=int, default=14551,
                   help="UDP port of the ground station's relay, for `formation-sitl gcs send` "
                        "during a run (default %(default)s)")
    p.add_argument("--gcs-url", action="append", default=[], metavar="URL",
                   help="extra GCS link for every vehicle, repeatable; for QGC (listening on "
                        "14550) move the recording GCS away: --gcs-port 14560 "
                        "--gcs-url udpout:127.0.0.1:14550")
    p.add_argument("--api-base-port", type=int, default=None,
                   help="vehicle I and its agent talk MAVLink on UDP port BASE+I-1 (default: "
                        "14540+I-1 for UAVs 1-10, 14600+I-11 from 11 on, up to 250 UAVs)")
    p.add_argument("--zenoh-port", type=int, default=7447,
                   help="TCP port of the embedded zenoh router (default %(default)s)")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="use these zenoh routers instead of the embedded one")
    p.add_argument("--kill-agent", action="append", default=[], metavar="ID@SIM_S",
                   help="kill agent ID at simulated time S (dropout test)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--agents-per-process", type=int, default=1, metavar="K",
                   help="host up to K agents (consecutive ids) in each agent process, sharing "
                        "its runtime (`agent --count K`; lockstep only; default 1)")
    if demo:
        p.add_argument("--http", default=DEMO_HTTP, metavar="HOST:PORT|none",
                       help=f"the live map in a browser (default {DEMO_HTTP}, another free "
                            "port when that one is taken; 'none': no map)")
    else:
        p.add_argument("--http", default=None, metavar="HOST:PORT",
                       help="serve the live map in a browser at http://HOST:PORT/ "
                            "(the ground station's; port 0: any free port)")
    return p


_ENDPOINT = re.compile(r"[a-z][a-z0-9-]*/\S+")


def _port(flag: str, port: int) -> None:
    if not 1 <= port <= 65535:
        raise ConfigError(f"{flag}: must be in 1..65535 (got {port})")


def _vehicle(flag: str, vid: int, ids: Sequence[int]) -> None:
    if vid not in ids:
        raise ConfigError(f"{flag}: {vid} is not a vehicle of the scenario "
                          f"(vehicles {', '.join(map(str, ids))})")


def config_from_args(args: argparse.Namespace) -> UpConfig:
    args.scenario = resolve_scenario(args.scenario)
    scenario = load_scenario(args.scenario)
    if args.speedup is not None and not 0 < args.speedup <= (100 if args.realtime else 10000):
        raise ConfigError(f"--speedup: must be in (0, {100 if args.realtime else 10000}] "
                          f"(got {args.speedup:g})")
    if args.allow_late and not args.realtime:
        raise ConfigError("--allow-late: only with --realtime (lockstep is never late)")
    if not (math.isfinite(args.hang_grace_s) and args.hang_grace_s > 0):
        raise ConfigError(f"--hang-grace-s: must be > 0 (got {args.hang_grace_s:g})")
    if len(scenario.ids) > MAX_UAVS or max(scenario.ids) > MAX_UAVS:
        raise ConfigError(f"{args.scenario}: up runs UAV ids 1..{MAX_UAVS}")
    from formation_core.radio import merge_network
    from onboard.mesh import formation_id_problem
    from wire.flags import parse_blackout
    from wire.link import parse_url

    # the agents' formation id (their zenoh key chunk) is the scenario's name
    problem = formation_id_problem(scenario.name)
    if problem is not None:
        raise ScenarioError(f"{args.scenario}: scenario.name: {problem}")
    for endpoint in args.zenoh_connect:
        if not _ENDPOINT.fullmatch(endpoint):
            raise ConfigError(f"--zenoh-connect: {endpoint!r} is not a zenoh endpoint "
                              "PROTOCOL/ADDRESS (e.g. tcp/192.168.1.10:7447)")

    ids = list(scenario.ids)
    try:  # the network flags, range-checked once (merge_network), as each agent will
        merge_network(scenario.network, latency_ms=args.latency_ms, loss=args.loss,
                      blackouts=[parse_blackout(b, ids) for b in args.blackout], known_ids=ids)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    kills = [_parse_kill(k) for k in args.kill_agent]
    for text, (vid, t_kill) in zip(args.kill_agent, kills, strict=True):
        _vehicle(f"--kill-agent {text!r}: ID", vid, ids)
        if t_kill >= scenario.duration_s:
            raise ConfigError(f"--kill-agent {text!r}: {t_kill:g} s is not before the "
                              f"scenario's end ({scenario.duration_s:g} s)")
    if args.realtime:  # lockstep: the clock enacts the scenario's agent_crash, as in `sim`
        kills += [(int(e.id), e.t_s) for e in scenario.events
                  if e.event == "agent_crash" and e.id is not None]
    for url in args.gcs_url:
        try:
            parse_url(url)
        except ConfigError as exc:
            raise ConfigError(f"--gcs-url: {exc}") from None
    for flag, port in (("--gcs-port", args.gcs_port), ("--relay-port", args.relay_port),
                       ("--zenoh-port", args.zenoh_port)):
        _port(flag, port)
    if args.api_base_port is not None:
        _port("--api-base-port", args.api_base_port)
        last_api = args.api_base_port + max(ids) - 1
        if last_api > 65535:
            raise ConfigError(f"--api-base-port: {args.api_base_port} + {max(ids) - 1} (UAV "
                              f"{max(ids)}) = {last_api} is above 65535")
    api = {api_port(vid, args.api_base_port): vid for vid in ids}
    if not args.no_gcs:
        for flag, port in (("--gcs-port", args.gcs_port), ("--relay-port", args.relay_port)):
            if port in api:
                raise ConfigError(f"{flag}: {port} is the API port of UAV {api[port]}"
                                  + (f" (--api-base-port {args.api_base_port})"
                                     if args.api_base_port is not None else ""))
        if args.gcs_port == args.relay_port:
            raise ConfigError(f"--relay-port: {args.relay_port} is also --gcs-port")
    if not 1 <= args.agents_per_process <= MAX_UAVS:
        raise ConfigError(f"--agents-per-process: must be in 1..{MAX_UAVS} "
                          f"(got {args.agents_per_process})")
    if args.agents_per_process > 1 and args.realtime:
        raise ConfigError("--agents-per-process: lockstep only (agents sharing a process take "
                          "turns on its interpreter; a real-time run would be late)")
    if args.agents_per_process > 1 and args.kill_agent:
        raise ConfigError("--kill-agent: needs --agents-per-process 1 (it kills one agent's "
                          "process)")
    http = None
    if args.http is not None and args.http.lower() != "none":
        if args.no_gcs:
            raise ConfigError("--http: the map is the ground station's; drop --no-gcs")
        from gcs.web import parse_http_address

        try:
            http = parse_http_address("--http", args.http)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        if args.http == DEMO_HTTP and not port_free(http[1], socket.SOCK_STREAM):
            http = (http[0], 0)  # demo's default taken (another demo?): any free port
    out = args.out.resolve()  # the children run in the repository, not in this directory
    cfg = UpConfig(
        scenario_path=args.scenario.resolve(), scenario=scenario, out=out,
        speedup=args.speedup, loss=args.loss, latency_ms=args.latency_ms,
        blackouts=list(args.blackout), gcs=not args.no_gcs, gcs_port=args.gcs_port,
        relay_port=args.relay_port,
        api_base_port=args.api_base_port, zenoh_port=args.zenoh_port,
        zenoh_connect=list(args.zenoh_connect),
        kill_agent=kills, figures=not args.no_figures,
        extra_gcs_url=list(args.gcs_url), realtime=args.realtime, allow_late=args.allow_late,
        hang_grace_s=args.hang_grace_s, live=sys.stdout.isatty(), http=http,
        agents_per_process=args.agents_per_process,
    )
    problem = out_problem(out)  # bad input first; then whether the ports are free now
    if problem is not None:
        raise ConfigError(f"--out {args.out}: {problem}")
    busy = []
    if cfg.gcs and not port_free(cfg.gcs_port):
        busy.append(f"--gcs-port {cfg.gcs_port} (UDP)")
    if cfg.gcs and not port_free(cfg.relay_port):
        busy.append(f"--relay-port {cfg.relay_port} (UDP)")
    for vid in scenario.ids:
        if not port_free(api_port(vid, cfg.api_base_port)):
            busy.append(f"--api-base-port: UAV {vid}'s API port "
                        f"{api_port(vid, cfg.api_base_port)} (UDP)")
    if cfg.http is not None and cfg.http[1] and cfg.http[0] in ("127.0.0.1", "localhost") \
            and not port_free(cfg.http[1], socket.SOCK_STREAM):
        busy.append(f"--http {cfg.http[0]}:{cfg.http[1]} (TCP)")
    if not cfg.zenoh_connect and not port_free(cfg.zenoh_port, socket.SOCK_STREAM):
        busy.append(f"--zenoh-port {cfg.zenoh_port} (TCP)")
    if busy:
        raise ConfigError("ports in use: " + ", ".join(busy))
    return cfg


def _run(args: argparse.Namespace, prog: str, argv: list[str]) -> int:
    try:
        cfg = config_from_args(args)
    except (ScenarioError, ConfigError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    cfg.argv = argv
    launcher = Launcher(cfg)

    def on_signal(signum: int, _frame: object) -> None:
        launcher.stop_signal = signum
        raise KeyboardInterrupt

    # SIGINT too, explicitly: a shell's background job starts with SIGINT ignored (so no
    # KeyboardInterrupt), and `kill -INT` must still stop the run and its children
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    try:
        return launcher.run()
    except ConfigError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1


def main(argv: Sequence[str]) -> int:
    prog = "formation-sitl up"
    return _run(build_parser(prog).parse_args(list(argv)), prog, ["up", *argv])


def demo_main(argv: Sequence[str]) -> int:
    """`up` on the paper's scenario, by default at 10x with its output in out/demo."""
    prog = "formation-sitl demo"
    args = build_parser(prog, demo=True).parse_args(list(argv))
    args.scenario = PAPER
    return _run(args, prog, ["demo", *argv])
