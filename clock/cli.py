"""`formation-sitl clock`: the lockstep clock authority, over zenoh.

    formation-sitl clock --scenario FILE [--zenoh-connect EP] [--speedup X] [--out DIR]
                         [--journal FILE] [--resume]

Waits until every vehicle and agent of the scenario is on the mesh (their liveliness tokens),
then releases the control steps one by one (wire/lockstep.py, docs/SITL.md): step k+1 only
when every live UAV has acted on step k. A process that dies is seen from its liveliness token
(at once, whatever the load); one that hangs is given up after --hang-grace-s of wall time
without progress. Either way it counts as gone, the run goes on and the summary says so.
--speedup caps the pace (never faster than X times real time); by default the run goes as
fast as the CPU allows. With --out it writes the run directory as `sim` does: DIR/report.json,
DIR/trajectories.npz (the run record: exact plant states, commands, FSM states), a copy of
the scenario, and DIR/clock.json (its summary, also printed as the last line of stdout);
`formation-sitl plot DIR` then works on it. It journals its record step by step
(DIR/journal.jsonl or --journal FILE, clock/journal.py); with --resume it continues the run a
journal holds (a clock that died: the participants wait for it) and asks for the step in
flight's reports again. A token lost while the clock has no router is an outage, not a death:
once it is back, whoever did not return within RECONNECT_GRACE_S is dead, and the clock asks
for what the outage lost (Tick.resend). Exit status: 0 at the scenario's end, 1 when the
participants never all came or the run did not finish, 2 for bad flags or a journal that
cannot be resumed.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from clock.core import LockstepClock
from clock.journal import (
    JOURNAL_NAME,
    JournalError,
    JournalWriter,
    read_journal,
    resume,
    scenario_hash,
)
from formation_core.errors import FormationError
from formation_core.metrics import compute_report, report_extras
from formation_core.orders import fenced
from formation_core.scenario import Scenario, load_scenario
from wire.cli import OneLineParser, print_line
from wire.keys import (
    ALIVE,
    ANY,
    VEHICLE_ALIVE,
    agent_step_key,
    all_vehicle_steps_key,
    clock_alive_key,
    parse_uav_key,
    tick_key,
    uav_liveliness_key,
)
from wire.lockstep import decode_agent_step, decode_vehicle_step, encode
from wire.rundir import RunResult
from wire.rundir import write_run as write_rundir
from wire.session import client_config, declare_publisher, undeclare_all

__all__ = ["main"]

REPUT_S = 0.5  # wall: a tick nobody answered yet is put again (a subscriber still coming up)
POLL_S = 0.05


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="formation-sitl clock", description=__doc__.split("\n")[0])
    p.add_argument("--scenario", type=Path, required=True)
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh router(s) (default tcp/127.0.0.1:7447)")
    p.add_argument("--zenoh-config", default=None, help="zenoh JSON5 config file")
    p.add_argument("--formation-id", default=None, help="zenoh key chunk (default: scenario name)")
    p.add_argument("--speedup", type=float, default=math.inf,
                   help="at most X simulated s per wall s (default: as fast as the CPU allows)")
    p.add_argument("--out", type=Path, default=None,
                   help="write report.json, trajectories.npz, scenario.toml and clock.json")
    p.add_argument("--startup-timeout-s", type=float, default=180.0,
                   help="wall s to wait for every vehicle and agent (default %(default)g)")
    p.add_argument("--hang-grace-s", type=float, default=60.0,
                   help="wall s without progress before a participant counts as hung "
                        "(default %(default)g)")
    p.add_argument("--journal", type=Path, default=None, metavar="FILE",
                   help=f"append the record step by step to FILE (default: DIR/{JOURNAL_NAME} "
                        "with --out; clock/journal.py)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run the journal holds (a clock that died) instead of "
                        "starting one: its steps are kept, the participants wait for it")
    return p


class _Inbox:
    """What zenoh's callbacks bring, for the clock's loop (one lock, one condition)."""

    def __init__(self, fid: str, ids: Sequence[int]) -> None:
        self.fid = fid
        self.ids = set(ids)
        self.cond = threading.Condition()
        self.items: list[tuple[str, Any]] = []
        self.agents: set[int] = set()
        self.vehicles: set[int] = set()
        self.dropped = 0
        self.linked: Any = lambda: True  # the clock's link to its router (_Mesh.connected)

    def _push(self, kind: str, value: Any) -> None:
        with self.cond:
            self.items.append((kind, value))
            self.cond.notify()

    def on_vehicle(self, sample: zenoh.Sample) -> None:
        self._decode("vehicle", decode_vehicle_step, sample)

    def on_agent(self, sample: zenoh.Sample) -> None:
        self._decode("agent", decode_agent_step, sample)

    def _decode(self, kind: str, decode: Any, sample: zenoh.Sample) -> None:
        try:
            self._push(kind, decode(sample.payload.to_bytes()))
        except Exception:  # LockstepPayloadError, or anything odd: counted, never raised
            with self.cond:
                self.dropped += 1

    def on_alive(self, sample: zenoh.Sample) -> None:
        parsed = parse_uav_key(str(sample.key_expr))
        if (parsed is None or parsed.formation_id != self.fid or parsed.uav_id not in self.ids
                or parsed.leaf not in (VEHICLE_ALIVE, ALIVE)):
            return
        kind, live = (("vehicle", self.vehicles) if parsed.leaf == VEHICLE_ALIVE
                      else ("agent", self.agents))
        put = sample.kind == zenoh.SampleKind.PUT
        with self.cond:
            (live.add if put else live.discard)(parsed.uav_id)
        if not put:  # whether the clock had its router then: after a sleep it may be back
            self._push("dead", (kind, parsed.uav_id, self.linked()))
        with self.cond:
            self.cond.notify()

    def take(self, timeout_s: float) -> list[tuple[str, Any]]:
        with self.cond:
            if not self.items:
                self.cond.wait(timeout_s)
            items, self.items = self.items, []
        return items


RECONNECT_GRACE_S = 10.0  # wall: after a router outage, how long a token may take to come back
CONFIRM_S = 1.0  # wall: a token lost while linked is a death if the clock stays linked this long
RESEND_S = 2.0  # wall: after an outage, a step still incomplete asks for its reports again


class _Mesh:
    """The clock's view of its router: whether it is connected, and an outage's course. A
    token that goes while the clock has no router is no death: every token goes then. Once
    the clock is back, a token that does not return within RECONNECT_GRACE_S is one. A token
    that goes while the clock seems linked is a death once CONFIRM_S passed with the clock
    still linked: a router whose leases run out (hung) takes the tokens a moment before
    zenoh drops it from the session's routers."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.pending: dict[tuple[str, int], float] = {}  # lost while linked: since when
        self.gone: set[tuple[str, int]] = set()  # tokens lost in the outage, not back yet
        self.down_since: float | None = None
        self.back_since: float | None = None
        self.outages: list[dict[str, float]] = []

    def connected(self) -> bool:
        return any(True for _ in self.session.info.routers_zid())

    def lost(self, kind: str, uav: int, now: float, linked: bool) -> None:
        """A token went (`linked`: the clock had its router when it went): a death to
        confirm (`confirm`), or an outage's doing (`settle`)."""
        if self.down_since is None and linked:
            self.pending.setdefault((kind, uav), now)
            return
        self._down(now)
        self.gone.add((kind, uav))

    def _down(self, now: float) -> None:
        if self.down_since is None:
            self.down_since, self.back_since = now, None
        self.gone |= set(self.pending)  # what went just before is the outage's too
        self.pending = {}

    def confirm(self, inbox: _Inbox, now: float) -> list[tuple[str, int]]:
        """The deaths confirmed now: tokens gone CONFIRM_S ago with the clock linked since
        (one back meanwhile was a flap, none)."""
        if not self.pending:
            return []
        if not self.connected():
            self._down(now)
            return []
        with inbox.cond:
            back = {(k, u) for k, u in self.pending
                    if u in (inbox.vehicles if k == "vehicle" else inbox.agents)}
        dead = sorted(key for key, t in self.pending.items()
                      if key not in back and now - t >= CONFIRM_S)
        for key in [*back, *dead]:
            del self.pending[key]
        return dead

    def settle(self, inbox: _Inbox, now: float) -> list[tuple[str, int]] | None:
        """During an outage: None while it lasts; once the router is back and every lost
        token returned (or the grace ran out), the ones that did not (deaths)."""
        if self.down_since is None:
            return None
        if not self.connected():  # (again: a router that flaps restarts the grace)
            self.back_since = None
            return None
        if self.back_since is None:
            self.back_since = now
        with inbox.cond:
            self.gone = {(k, u) for k, u in self.gone
                         if u not in (inbox.vehicles if k == "vehicle" else inbox.agents)}
        if self.gone and now - self.back_since < RECONNECT_GRACE_S:
            return None
        self.outages.append({"down_wall_s": round(self.back_since - self.down_since, 3),
                             "settled_wall_s": round(now - self.down_since, 3)})
        dead, self.gone = sorted(self.gone), set()
        self.down_since = self.back_since = None
        return dead


def _await_participants(clock: LockstepClock, inbox: _Inbox, deadline: float, resumed: bool,
                        stop: threading.Event) -> str | None:
    """Until every vehicle and agent the clock counts alive is on the mesh; an error, or
    None. A resumed clock counts one still missing at the deadline gone: it died while no
    clock ran."""
    want_v = set(clock.ids) - clock.dead_vehicles
    want_a = set(clock.ids) - clock.dead_agents
    while not stop.is_set():
        with inbox.cond:
            missing_v, missing_a = want_v - inbox.vehicles, want_a - inbox.agents
        if not missing_v and not missing_a:
            return None
        if time.monotonic() > deadline:
            if resumed:
                for uav in sorted(missing_v):
                    clock.mark_dead(uav, "vehicle", "liveliness")
                for uav in sorted(missing_a):
                    clock.mark_dead(uav, "agent", "liveliness")
                return None
            return ("startup: still no "
                    + ", ".join([f"vehicle {i}" for i in sorted(missing_v)]
                                + [f"agent {i}" for i in sorted(missing_a)]))
        inbox.take(POLL_S)
    return None


def run_clock(clock: LockstepClock, session: zenoh.Session, fid: str, speedup: float,
              startup_timeout_s: float, hang_grace_s: float, stop: threading.Event,
              resumed: bool = False) -> dict[str, Any]:
    inbox = _Inbox(fid, clock.ids)
    ents: list[Any] = [
        session.declare_subscriber(all_vehicle_steps_key(fid), inbox.on_vehicle),
        session.declare_subscriber(agent_step_key(fid, ANY), inbox.on_agent),
        session.liveliness().declare_subscriber(uav_liveliness_key(fid), inbox.on_alive,
                                                history=True),
    ]
    pub = declare_publisher(session, tick_key(fid))
    ents.append(pub)
    ents.append(session.liveliness().declare_token(clock_alive_key(fid)))
    out: dict[str, Any] = {"clock": True}
    step_wall: list[float] = []
    mesh = _Mesh(session)
    inbox.linked = mesh.connected
    try:
        if clock.done:  # resumed after its predecessor journaled the last step
            pub.put(encode(clock.tick(done=True)))
            out["wall_s"] = 0.0
            return out
        wait_s = hang_grace_s if resumed else startup_timeout_s
        error = _await_participants(clock, inbox, time.monotonic() + wait_s, resumed, stop)
        if error is not None:
            out["error"] = error.replace("startup: ", f"startup: after {wait_s:g} s ")
            return out
        inbox.take(0.0)  # liveliness history: everyone is here, nobody died yet
        wall0 = time.monotonic()
        tick = clock.tick()
        t0_s = tick.t_s  # a resumed clock paces from where it took over
        while tick is not None and not stop.is_set():
            if math.isfinite(speedup):  # the pace cap: never before t_k / speedup
                with contextlib.suppress(ValueError):
                    time.sleep(max(0.0, wall0 + (tick.t_s - t0_s) / speedup
                                   - time.monotonic()))
            t_put = time.monotonic()
            pub.put(encode(tick))
            _complete_step(clock, inbox, mesh, pub, hang_grace_s, stop)
            if stop.is_set():
                break
            step_wall.append(time.monotonic() - t_put)
            tick = clock.advance()
        if clock.done:  # the record is whole: the vehicles may leave
            pub.put(encode(clock.tick(done=True)))
        out["wall_s"] = round(time.monotonic() - wall0, 3)
    finally:
        undeclare_all(reversed(ents))
    out.update(clock.summary())
    out["dropped_payloads"] = inbox.dropped
    out["outages"] = mesh.outages
    if step_wall:
        w = np.asarray(step_wall) * 1000.0
        out["step_wall_ms"] = {"p50": float(np.percentile(w, 50)),
                               "p95": float(np.percentile(w, 95)), "max": float(w.max())}
    if stop.is_set():
        out["interrupted"] = True  # asked to stop (SIGINT/SIGTERM): not an error
    elif not clock.done and "error" not in out:
        out["error"] = f"stopped at step {clock.k} of {clock.last_k}"
    return out


def _complete_step(clock: LockstepClock, inbox: _Inbox, mesh: _Mesh, pub: Any,
                   hang_grace_s: float, stop: threading.Event) -> None:
    """Until the current step is complete (or a stop): feed the clock what comes, judge the
    tokens that go, put the tick again while nobody answers, and after a router outage ask
    for the reports again (Tick.resend) until the step completes."""
    last_put = progress = time.monotonic()
    resend_at: float | None = None
    while not clock.complete() and not stop.is_set():
        for kind, value in inbox.take(POLL_S):
            if stop.is_set():  # what goes after a stop was asked for (a terminal's
                break  # Ctrl-C reaches every process) is the shutdown, not a death
            progress = time.monotonic()
            if kind == "vehicle":
                clock.on_vehicle(value)
            elif kind == "agent":
                clock.on_agent(value)
            else:
                mesh.lost(value[0], value[1], progress, value[2])
        now = time.monotonic()
        for kind, uav in mesh.confirm(inbox, now):
            clock.mark_dead(uav, kind, "liveliness")
        dead = mesh.settle(inbox, now)
        if dead is not None:  # an outage is over: what it lost is asked for again
            for kind, uav in dead:
                clock.mark_dead(uav, kind, "liveliness")
            resend_at = progress = now
        if clock.complete() or stop.is_set():
            break
        if mesh.down_since is not None or mesh.pending:
            progress = now  # an outage (or a loss being confirmed) is no hang
        elif resend_at is not None and now >= resend_at:
            clock.resend += 1
            pub.put(encode(clock.tick()))
            last_put, resend_at = now, now + RESEND_S
        elif now - progress > hang_grace_s:
            for what, uav in clock.waiting_for():
                clock.mark_dead(uav, "vehicle" if what == "vehicle" else "agent", "hang")
            progress = now
        elif now - last_put > REPUT_S:
            pub.put(encode(clock.tick()))  # the same step: receivers keep it once
            last_put = now


def write_run(out: Path, scenario_path: Path, scenario: Scenario, clock: LockstepClock,
              summary: dict[str, Any]) -> None:
    """The run directory of a clock run (wire/rundir.py): what `sim` writes, and clock.json.
    The report comes from the whole record (solve times included, as `sim`'s); `up` adds
    what only it knows (the agents' radio counters, its processes)."""
    record = report = None
    if len(clock.record):
        record = clock.record.build()
        report = compute_report(record, fenced(scenario, clock.orders_log),
                                scenario.dmpc.optimizer,
                                extra=report_extras(record, scenario.seed, []))
        if clock.orders_log:
            report["missions"] = clock.orders_log
        report["deaths"] = summary.get("deaths", [])
    write_rundir(out, RunResult(safety=report, record=record, scenario_path=scenario_path,
                                clock_summary=summary, scenario=scenario))


def _journal(args: argparse.Namespace, scenario: Scenario, clock: LockstepClock,
             ) -> tuple[JournalWriter | None, int]:
    """The journal the clock writes (None: neither --journal nor --out) and, with --resume,
    the clock replayed from it; the number of this clock's restart (0: a fresh run)."""
    path = args.journal or (args.out / JOURNAL_NAME if args.out is not None else None)
    if path is None:
        if args.resume:
            raise JournalError("--resume: needs --journal FILE or --out DIR")
        return None, 0
    sha = scenario_hash(args.scenario)
    restart = 0
    if args.resume:
        replayed = read_journal(path, scenario, sha)
        resume(clock, replayed)
        restart = replayed.restarts + 1
    elif path.exists():
        path.unlink()  # an earlier run's: this one starts afresh
    writer = JournalWriter(path, scenario, sha)
    if restart:
        clock.resend = 1000 * restart  # what every participant last saw differs
    clock.on_step, clock.on_death = writer.step, writer.death
    return writer, restart


def main(argv: Sequence[str]) -> int:
    args = build_parser().parse_args(list(argv))
    try:
        scenario = load_scenario(args.scenario)
    except FormationError as exc:
        print(f"formation-sitl clock: {exc}", file=sys.stderr)
        return 2
    if not args.speedup > 0:
        print(f"formation-sitl clock: --speedup: must be > 0 (got {args.speedup:g})",
              file=sys.stderr)
        return 2
    for flag, v in (("--startup-timeout-s", args.startup_timeout_s),
                    ("--hang-grace-s", args.hang_grace_s)):
        if not (math.isfinite(v) and v > 0):
            print(f"formation-sitl clock: {flag}: must be > 0 (got {v:g})", file=sys.stderr)
            return 2
    clock = LockstepClock(scenario)
    try:
        journal, restart = _journal(args, scenario, clock)
    except (JournalError, OSError) as exc:
        print(f"formation-sitl clock: {exc}", file=sys.stderr)
        return 2
    fid = args.formation_id or scenario.name
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = zenoh.open(client_config(args.zenoh_connect or ["tcp/127.0.0.1:7447"],
                                           args.zenoh_config))
    except Exception as exc:
        print(f"formation-sitl clock: zenoh: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    if journal is not None and restart:
        journal.resumed(clock.k, restart)  # once it can run: a clock that cannot says nothing
    print_line({"ready": "clock", "formation": fid, "steps": scenario.steps,
                **({"resumed_at_step": clock.k, "restart": restart} if restart else {})})
    try:
        summary = run_clock(clock, session, fid, args.speedup, args.startup_timeout_s,
                            args.hang_grace_s, stop, resumed=restart > 0)
    finally:
        session.close()
        if journal is not None:
            journal.close()
    if restart:
        summary["restart"] = restart
    if args.out is not None:
        write_run(args.out, args.scenario, scenario, clock, summary)
    print_line(summary)
    if "error" in summary:
        print(f"formation-sitl clock: {summary['error']}", file=sys.stderr)
        return 1
    return 0
