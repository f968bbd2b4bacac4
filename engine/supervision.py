"""`up`'s supervision of its children: start them stage by stage, each once what it needs
said it is ready; watch them; stop them all, in order.

Stages (docs/SITL.md): the solver warm-up, the zenoh router and the recording ground station
at once; once the router and the warm-up are ready, lockstep: the clock and the agents, then
the vehicles once every agent is ready (and the warm-up exited 0, the ground station
listens); real time: the agents, then the vehicles on one common epoch. A child that exits
before the run's end is a death (`deaths`); the scenario's end, Ctrl-C, SIGTERM, an error
and a stall (lockstep) or a timeout (real time) stop everything: the clock, then agents
and vehicles together, then the ground station (so its tlog holds everything; in lockstep
told to stop as soon as every vehicle has ended), the router last.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

from clock.journal import JOURNAL_NAME
from engine.children import Child
from engine.recovery import Recovery
from engine.up_plan import UpConfig, UpPlan, plan, run_identities
from formation_core.errors import ConfigError
from wire.lockstep import Tick

WARMUP_TIMEOUT_S = 1800.0  # wall: the solver's first compilation on a cold cache
AGENT_EXIT_GRACE_S = 3.0  # wall: agents stop themselves at the scenario's end
GCS_STOP_GRACE_S = 40.0  # its drain takes at most 30 s
REALTIME_OVERRUN_S = 60.0  # wall: how long a vehicle may run past the scenario's end
LAST_STOPPED = ("gcs", "router")  # the roles stopped after every other child, in this order
DONE_ROLES = ("vehicle", "agent", "clock")  # roles whose exit status 0 is not a death
# wall: up's own view without its router this long while the router runs (after the
# sessions' 30 s leases: a router alive but silent, SIGSTOPped or deadlocked) is a hung
# router: killed, so that it is restarted
ROUTER_HANG_S = 10.0


class TickView(Protocol):
    """What supervision needs of the lockstep clock's ticks (launcher.live.LiveView)."""

    @property
    def latest(self) -> Tick | None: ...

    def refresh(self) -> None: ...

    def linked(self) -> bool: ...

    def close(self) -> None: ...


def _wait_exit(children: Sequence[Child], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while any(ch.returncode is None for ch in children) and time.monotonic() < deadline:
        time.sleep(0.05)


class Supervisor:
    """One run's children. After `supervise`: `children` (those started, but the warm-up),
    `deaths` (report.json's records), `stop_signal` (the signal that stopped the run early,
    SIGINT for Ctrl-C, for the shell's 128 + N), `start_error` (a child that did not start)
    and `timed_out`."""

    def __init__(self, cfg: UpConfig, open_view: Callable[[], TickView]) -> None:
        self.cfg = cfg
        self.children: list[Child] = []
        self.deaths: list[dict[str, Any]] = []
        self.stop_signal: int | None = None
        self.timed_out = False
        self.start_error: str | None = None
        self.logs = cfg.out / "logs"
        self._open_view = open_view  # lockstep: joins the mesh once the router is up
        self._view: TickView | None = None
        self._warm: Child | None = None
        self._stopped = False
        self.recovery: Recovery | None = None  # lockstep: restarts and faults

    @property
    def recovered(self) -> list[dict[str, Any]]:
        """report.json's "recovered": each restart of a child and what it cost."""
        return [] if self.recovery is None else self.recovery.recovered

    def supervise(self) -> float:
        """Start, watch and stop every child; the wall s it took."""
        c = self.cfg
        c.out.mkdir(parents=True, exist_ok=True)
        self.logs.mkdir(parents=True, exist_ok=True)
        for name in ("report.json", "trajectories.npz", "clock.json", JOURNAL_NAME,
                     "run.tlog"):  # not a stale run's (a restarted station appends to it)
            (c.out / name).unlink(missing_ok=True)
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        if c.keys is not None and c.keys_dir is None:
            self._issue_keys(c.keys)
        run = plan(c, self.logs)
        wall0 = time.monotonic()
        try:
            deadline = self._start_services(run, env)
            if run.clock is not None:
                self._run_lockstep(run, run.clock, env, deadline)
            else:
                self._run_realtime(run, env, deadline)
        except ConfigError as exc:  # a child did not start: stop the others, still report
            self.start_error = self._start_cause(str(exc))
        except KeyboardInterrupt:
            print("formation-sitl up: interrupted, stopping", file=sys.stderr)
            if self.stop_signal is None:  # Python's own handler (no on_signal installed)
                self.stop_signal = signal.SIGINT
        finally:
            if not self._stopped:
                self._stop()
        return time.monotonic() - wall0

    def _start_cause(self, error: str) -> str:
        """A start-up that failed: the router's death first, if it died (the others
        could not reach the mesh then)."""
        for ch in self.children:
            if ch.role == "router" and ch.returncode is not None:
                self.deaths.append({"process": ch.name, "returncode": ch.returncode,
                                    "during": "start-up"})
                return (f"the zenoh router exited with {ch.returncode} during the start-up "
                        f"(see {ch.log_path}): {error}")
        return error

    def _issue_keys(self, directory: Path) -> None:
        """A throw-away CA and a certificate for every process of the run (wire/mesh_keys.py),
        in place of an earlier run's (launcher.up checked it is one)."""
        from wire.mesh_keys import issue_keys

        issue_keys(directory, self.cfg.scenario.name, run_identities(self.cfg),
                   issued_by="up")

    def _start_services(self, run: UpPlan, env: dict[str, str]) -> float:
        """The warm-up, the router and the recording ground station at once (none needs
        another; the warm-up's one core leaves the other free for them), until the router
        is ready; the start-up deadline (monotonic s)."""
        deadline = time.monotonic() + self.cfg.startup_timeout_s
        self._warm = run.warmup
        run.warmup.start(env)
        for ch in (run.router, run.gcs):
            if ch is not None:
                self._start(ch, env)
        if run.router is not None and not run.router.wait_ready(deadline):
            raise ConfigError(f"the zenoh router did not start (see {run.router.log_path})")
        return deadline

    def _await_warmup(self, warmup: Child, deadline: float) -> float:
        """Until the warm-up said it is ready (the compiled solver is in the cache then, and
        the agents can load it; its exit status is checked before the vehicles start); the
        start-up deadline for what follows, later if the compilation took long."""
        # compiling on a cold cache may take minutes on a slow host: its own limit
        limit = time.monotonic() + WARMUP_TIMEOUT_S
        # the line, or (it exited already) the line and exit status 0
        if not (warmup.wait_ready(limit) or warmup.wait_ready(limit, exits=True)):
            warmup.stop()
            raise ConfigError(f"the solver warm-up failed (see {warmup.log_path})")
        return max(deadline, time.monotonic() + self.cfg.startup_timeout_s)

    def _await_before_vehicles(self, run: UpPlan, deadline: float) -> None:
        """What the vehicles need first: the warm-up ended with status 0, and the recording
        ground station listens (or the tlog loses the start of the run)."""
        if not run.warmup.wait_ready(max(deadline, time.monotonic() + WARMUP_TIMEOUT_S),
                                     exits=True):
            raise ConfigError(f"the solver warm-up failed (see {run.warmup.log_path})")
        gcs = run.gcs
        if gcs is None:
            return
        if not gcs.wait_ready(deadline):
            raise ConfigError(f"gcs did not start (see {gcs.log_path})")
        if self.cfg.http is not None:
            print(f"formation-sitl up: map at {gcs.ready[0].get('http')}", file=sys.stderr,
                  flush=True)
        if self.cfg.foxglove is not None:  # open Foxglove, connect to this URL
            print(f"formation-sitl up: Foxglove at {gcs.ready[0].get('foxglove')}",
                  file=sys.stderr, flush=True)

    def _run_lockstep(self, run: UpPlan, clock: Child, env: dict[str, str],
                      deadline: float) -> None:
        # nothing moves before the clock has seen every vehicle and agent on the mesh; the
        # vehicles start once every agent said it is ready, so an agent that cannot start
        # stops the run before any vehicle exists
        self._view = self._open_view()
        deadline = self._await_warmup(run.warmup, deadline)
        self._start(clock, env)
        for a in run.agents:
            self._start(a, env)
        for ch in (clock, *run.agents):
            if not ch.wait_ready(deadline):
                raise ConfigError(f"{ch.name} did not start (see {ch.log_path})")
        self._await_before_vehicles(run, deadline)
        for v in run.vehicles:
            self._start(v, env)
        self.recovery = Recovery(self.cfg, self.children, lambda ch: self._start(ch, env),
                                 self.deaths)
        self._supervise_lockstep(run.agents, run.vehicles, self._view, self.recovery)
        _wait_exit([*run.agents, *run.vehicles], AGENT_EXIT_GRACE_S)

    def _run_realtime(self, run: UpPlan, env: dict[str, str], deadline: float) -> None:
        deadline = self._await_warmup(run.warmup, deadline)
        for a in run.agents:
            self._start(a, env)
        for a in run.agents:
            if not a.wait_ready(deadline):
                raise ConfigError(f"{a.name} did not start (see {a.log_path})")
        self._await_before_vehicles(run, deadline)
        # one epoch for all vehicles: their simulated clocks (and so the agents') agree.
        # Every vehicle must be up before it (~0.7 s of CPU to start one, all at once on a
        # small machine): a vehicle that starts late begins at t > 0 without its agent
        epoch = time.time() + 1.5 + 0.5 * len(run.vehicles)
        for v in run.vehicles:
            v.argv = [a.replace("{epoch}", f"{epoch:.6f}") for a in v.argv]
            self._start(v, env)
        t_vehicles = time.monotonic() + (epoch - time.time())
        self._supervise_realtime(run.vehicles, run.agents, t_vehicles)
        # the agents end by themselves after their vehicle's last telemetry: let them
        # finish, or the SIGTERM lands in their interpreter's shutdown (handlers reset) and
        # a clean run reports them killed (-15)
        _wait_exit(run.agents, AGENT_EXIT_GRACE_S)

    def _start(self, child: Child, env: dict[str, str]) -> None:
        child.start(env)
        self.children.append(child)

    def _kill(self, agents: list[Child], vid: int, t_kill: float) -> None:
        for a in agents:
            if a.uav_ids == (vid,) and a.proc is not None:
                a.expected_exit = True
                a.proc.kill()
                self.deaths.append({"process": a.name, "uav": vid, "at_sim_s": t_kill,
                                    "returncode": -signal.SIGKILL, "killed_by": "--kill-agent"})

    def _check_children(self, t0: float, reported: set[str]) -> None:
        now = time.monotonic()
        for ch in self.children:
            rc = ch.returncode
            if rc is not None and ch.name not in reported and not ch.expected_exit:
                if rc != 0 or ch.role not in DONE_ROLES:
                    self.deaths.append({"process": ch.name, "returncode": rc,
                                        "at_wall_s": round(now - t0, 2)})
                    print(f"formation-sitl up: {ch.name} exited with {rc} "
                          f"(log: {ch.log_path})", file=sys.stderr)
                reported.add(ch.name)

    def _supervise_realtime(self, vehicles: list[Child], agents: list[Child],
                            t0: float) -> None:
        """Free-running (--realtime): the vehicles' clocks run from t0 at the pace."""
        c = self.cfg
        hard_deadline = t0 + c.scenario.duration_s / c.pace + REALTIME_OVERRUN_S
        kills = sorted(c.kill_agent, key=lambda k: k[1])
        reported: set[str] = set()
        while True:
            now = time.monotonic()
            while kills and now - t0 >= kills[0][1] / c.pace:
                self._kill(agents, *kills.pop(0))
            self._check_children(t0, reported)
            if all(v.returncode is not None for v in vehicles):
                return
            if now > hard_deadline:
                print("formation-sitl up: timeout, stopping", file=sys.stderr)
                self.timed_out = True
                return
            time.sleep(0.1)

    def _supervise_lockstep(self, agents: list[Child], vehicles: list[Child],
                            view: TickView, rec: Recovery) -> None:
        """Lockstep: until the clock is done. Kills and faults happen at simulated times
        (the ticks); the router, the clock and the ground station are restarted when they
        die (engine/recovery.py); with no new tick for longer than the clock's own start-up
        and hang limits, stop. Once every vehicle has ended, nothing more comes to the
        ground station: it is told to stop then, so that its drain overlaps the clock
        writing the run's record."""
        c = self.cfg
        t0 = time.monotonic()
        kills = sorted(c.kill_agent, key=lambda k: k[1])
        reported: set[str] = set()
        stall_s = c.startup_timeout_s + c.hang_grace_s + 60.0
        last_k, last_change = -1, t0
        unlinked_since: float | None = None  # the view without its router, the router alive
        while True:
            now = time.monotonic()
            router = rec.current("router")
            if router is None or router.returncode is not None or view.linked():
                unlinked_since = None
            elif unlinked_since is None:
                unlinked_since = now
            elif now - unlinked_since > ROUTER_HANG_S:  # its sessions' leases ran out
                rec.kill_hung(router, f"hung: no session for {ROUTER_HANG_S:g} s after "
                                      "the leases ran out")
                unlinked_since = None
            tick = view.latest
            if tick is not None:
                while kills and tick.t_s >= kills[0][1]:
                    self._kill(agents, *kills.pop(0))
                rec.inject(tick)
                if tick.k != last_k:
                    last_k, last_change = tick.k, now
            vehicles_done = all(v.returncode == 0 for v in vehicles)
            if rec.revive(tick, vehicles_done):
                last_change = now  # a restart is progress: the stall clock starts again
            if rec.gave_up is not None:
                print(f"formation-sitl up: {rec.gave_up}, stopping", file=sys.stderr)
                self.start_error = rec.gave_up
                return
            rec.settle(tick)
            self._check_children(t0, reported)
            view.refresh()
            gcs = rec.current("gcs")
            if vehicles_done and not rec.gcs_done and gcs is not None:
                rec.gcs_done = gcs.expected_exit = True
                gcs.terminate()
            clock = rec.current("clock")
            if clock is None or (clock.returncode is not None
                                 and not rec.restartable(clock, vehicles_done)):
                return
            if now - last_change > stall_s:
                print("formation-sitl up: no step for "
                      f"{stall_s:g} s, stopping", file=sys.stderr)
                self.timed_out = True
                return
            time.sleep(0.05)

    def _stop(self) -> None:
        # a second Ctrl-C must not cut the stop short: children are still being stopped
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
        self._stopped = True
        if self._view is not None:
            self._view.close()
        if self._warm is not None:  # a start-up cut short while it compiles
            self._warm.stop()
        # the clock first (it must not see the UAVs leave, as deaths); agents and vehicles
        # then; the ground station then, so its tlog holds everything; the router last, so
        # the others leave the mesh cleanly. Each stage is told at once and then waited for
        # (its children take their time to stop in parallel)
        for stage in ([ch for ch in self.children if ch.role == "clock"],
                      [ch for ch in self.children if ch.role not in ("clock", *LAST_STOPPED)],
                      *([ch for ch in self.children if ch.role == role]
                        for role in LAST_STOPPED)):
            for ch in stage:
                ch.expected_exit = True
                ch.terminate()
            for ch in stage:
                # the ground station first reads its backlog into the tlog (gcs.station.drain)
                ch.stop(GCS_STOP_GRACE_S if ch.role == "gcs" else 5.0)
