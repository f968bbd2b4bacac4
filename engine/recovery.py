"""`up`'s recovery of the children that hold no flight state, and its faults on purpose.

A lockstep run's router, clock and recording ground station are restarted when they die
(docs/SITL.md, "Faults and recovery"): the router on the same endpoint (every session
reconnects and the clock asks for what the outage lost, Tick.resend), the clock from its
journal (`clock --resume`: its steps are kept, the participants wait for it), the ground
station appending to the same tlog. Each restart is one entry of report.json's "recovered"
with what it cost: the wall s until the run moved on, the steps done again. A child that
dies again and again (MAX_RESTARTS) is left dead: the run ends as it would without this.
"""

from __future__ import annotations

import signal
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import replace
from typing import Any

from clock.journal import JOURNAL_NAME
from engine.children import Child
from engine.faults import Fault
from engine.up_plan import UpConfig
from wire.lockstep import Tick

__all__ = ["MAX_RESTARTS", "Recovery"]

MAX_RESTARTS = 5  # per role and run
RESTART_FLAGS = {"router": [], "clock": ["--resume"], "gcs": ["--tlog-append"]}


def respawn(child: Child, n: int) -> Child:
    """The `n`-th start of `child` (2 = its first restart): its own log, the role's flag."""
    log = child.log_path.with_name(f"{child.name}-{n}.log")
    argv = [a for a in child.argv if a not in RESTART_FLAGS[child.role]]
    return replace(child, argv=argv + RESTART_FLAGS[child.role], log_path=log, proc=None,
                   expected_exit=False, ready=[])


class Recovery:
    """One lockstep run's faults and restarts; `recovered` and the faults' `deaths` are
    report.json's."""

    def __init__(self, cfg: UpConfig, children: list[Child], start: Callable[[Child], None],
                 deaths: list[dict[str, Any]]) -> None:
        self.cfg = cfg
        self.children = children  # the supervisor's list (restarts are appended to it)
        self._start = start
        self.faults = sorted(cfg.faults, key=lambda f: f.t_s)
        self.recovered: list[dict[str, Any]] = []
        self.deaths = deaths  # the supervisor's: the hangs asked for (--stop-agent) join it
        self._starts: Counter[str] = Counter()
        self._unpaid: list[tuple[dict[str, Any], int, float]] = []  # (entry, k, wall)
        self._causes: dict[str, str] = {}  # role -> the flag that killed it last
        self._killed: set[int] = set()  # pids the faults killed (one not reaped yet is dead)
        self.gcs_done = False  # told to stop (every vehicle ended): never restarted then
        self.gave_up: str | None = None  # a router dead for good: the run cannot go on

    def current(self, role: str) -> Child | None:
        """The newest child of `role` (a restart's, or the first)."""
        found = [ch for ch in self.children if ch.role == role]
        return found[-1] if found else None

    # ------------------------------------------------------------------ faults

    def inject(self, tick: Tick) -> None:
        """The faults due at `tick` (simulated time), in order."""
        while self.faults and tick.t_s >= self.faults[0].t_s:
            self._enact(self.faults.pop(0), tick)

    def _enact(self, fault: Fault, tick: Tick) -> None:
        if fault.kind == "stop-agent":
            for ch in self.children:
                if ch.role == "agent" and ch.uav_ids == (fault.uav,) and ch.proc is not None:
                    ch.expected_exit = True  # stopped for good: up kills it at the end
                    ch.proc.send_signal(signal.SIGSTOP)
                    self.deaths.append({"process": ch.name, "uav": fault.uav,
                                        "at_sim_s": tick.t_s, "signal": "SIGSTOP",
                                        "killed_by": "--stop-agent"})
            return
        target = self.current(fault.role)
        if target is not None and target.returncode is None:
            self._kill(target, fault.flag, f"{fault.flag}: killed {target.name} at step "
                                           f"{tick.k}")

    def kill_hung(self, ch: Child, why: str) -> None:
        """SIGKILL a child that hangs (then restarted as after a death), saying why."""
        self._kill(ch, why, f"{ch.name} {why}: killed")

    def _kill(self, ch: Child, cause: str, message: str) -> None:
        """SIGKILL `ch` once (a process killed but not yet reaped is dead), its restart's
        cause noted."""
        if ch.proc is not None and ch.proc.pid not in self._killed:
            self._causes[ch.role] = cause
            self._killed.add(ch.proc.pid)
            ch.proc.kill()
            print(f"formation-sitl up: {message}", file=sys.stderr, flush=True)

    # ------------------------------------------------------------------ restarts

    def revive(self, tick: Tick | None, vehicles_done: bool) -> list[Child]:
        """Restart each restartable child that died unasked; the restarts started."""
        started = []
        for role in ("router", "clock", "gcs"):
            ch = self.current(role)
            if ch is None or ch.expected_exit or ch.returncode is None:
                continue
            if not self.restartable(ch, vehicles_done):
                if role == "router" and self._starts[role] >= MAX_RESTARTS:
                    self.gave_up = (f"the zenoh router died {MAX_RESTARTS + 1} times (exit "
                                    f"{ch.returncode}; see {ch.log_path}): not restarted again")
                continue
            ch.expected_exit = True  # replaced: not a death
            self._starts[role] += 1
            new = respawn(ch, self._starts[role] + 1)
            self._start(new)
            started.append(new)
            k = -1 if tick is None else tick.k
            entry: dict[str, Any] = {
                "process": ch.name, "restart": self._starts[role],
                "at_sim_s": None if tick is None else tick.t_s, "at_step": k,
                "returncode": ch.returncode,
                "cause": self._causes.pop(role, "died unasked"),
                "log": str(new.log_path.relative_to(self.cfg.out)),
                "wall_s": None, "steps_redone": None}  # filled in once the run moves on
            self.recovered.append(entry)
            self._unpaid.append((entry, k, time.monotonic()))
            print(f"formation-sitl up: {ch.name} exited with {ch.returncode}, restarted "
                  f"(log: {new.log_path})", file=sys.stderr, flush=True)
        return started

    def restartable(self, ch: Child, vehicles_done: bool) -> bool:
        """Whether `ch`, dead, is to be started again."""
        if self._starts[ch.role] >= MAX_RESTARTS:
            return False
        if ch.role == "clock":  # a clock that ended in order wrote its summary; one that
            # refused its journal (exit 2) would refuse it again
            return ch.returncode not in (0, 2) and not (self.cfg.out / "clock.json").exists() \
                and (self.cfg.out / JOURNAL_NAME).exists()
        if ch.role == "gcs":
            return not (self.gcs_done or vehicles_done)
        return True

    def settle(self, tick: Tick | None) -> None:
        """Each restart's cost, once the run moved past the step it happened in: the wall s
        since, and (the clock's) the steps its successor did again."""
        if tick is None:
            return
        now = time.monotonic()
        for entry, k, wall in list(self._unpaid):
            if entry["process"] == "gcs":
                gcs = self.current("gcs")
                if gcs is None or not gcs.is_ready:
                    continue
                entry["tlog_offset"] = gcs.ready[0].get("tlog_offset")
            elif tick.k <= k:
                continue
            entry["wall_s"] = round(now - wall, 2)
            if entry["process"] == "clock":
                clock = self.current("clock")
                resumed = clock.ready[0].get("resumed_at_step") if clock and clock.ready \
                    else None
                entry["resumed_at_step"] = resumed
                entry["steps_redone"] = None if resumed is None else max(0, k - resumed)
            else:
                entry["steps_redone"] = 0
            self._unpaid.remove((entry, k, wall))
