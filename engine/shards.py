"""How `sim` steps its UAVs: in contiguous shards, one shard per process (one shard, in the
`sim` process alone, with `--jobs 1`), joined at each tick by the lockstep clock in the first.

Nothing one UAV says in a tick (its vehicle's position broadcast, its plan) reaches another's
step before a later tick (the mesh's lockstep poll), so a shard steps its UAVs alone and hands
what they said - the bus messages and the clock's inputs - to the first process, which feeds
the clock and sends every message to every shard before the next tick, in scenario order.
A shard's own UAVs hear one another the same way (at the tick's end, not at once), so the run
is the one of a single process bit for bit, whatever the number of shards.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from clock.core import LockstepClock
from engine.stepping import Message, Problems, Shard, SimResult, sim_result
from formation_core.scenario import Scenario
from wire.lockstep import VehicleStep

__all__ = ["ShardError", "available_cores", "run_shards", "run_sim", "shard_ids"]


class ShardError(RuntimeError):
    """A shard process failed (its traceback in the message) or died."""


JOIN_TIMEOUT_S = 10.0  # a shard process that does not stop by then is terminated


def run_sim(
    scenario: Scenario,
    *,
    optimizer: str | None = None,
    seed: int | None = None,
    compiled: bool = True,
    capture: bool = False,
    on_step: Callable[[int, int], None] | None = None,
    timer: Callable[[], float] = time.perf_counter,
    threads: int = 1,
    jobs: int = 1,
) -> SimResult:
    """Run the scenario; `capture` keeps every DMPC subproblem (for `bench`).

    The same vehicle and agent code as `up`, stepped by the same lockstep clock logic, with
    memory links instead of UDP and zenoh: lockstep `up` with the same seed gives the same run.
    The UAVs are stepped in `jobs` shards (run_shards: the first in this process, the
    others in a process each); `threads` > 1 solves a shard's agents of a step in that many
    threads. The run is the same with any numbers. In other processes, `timer` and anything
    patched must survive a fork.
    """
    if threads < 1:
        raise ValueError(f"threads must be >= 1 (got {threads})")
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1 (got {jobs})")
    opt = optimizer or scenario.dmpc.optimizer
    seed = scenario.seed if seed is None else seed
    return run_shards(scenario, jobs, optimizer=opt, seed=seed, compiled=compiled,
                      capture=capture, on_step=on_step, timer=timer, threads=threads)


def shard_ids(ids: Sequence[int], shards: int) -> list[list[int]]:
    """`ids` in `shards` contiguous groups as even as can be (none empty)."""
    n = min(shards, len(ids))
    return [[int(i) for i in part] for part in np.array_split(np.asarray(ids), n)]


def _serve(conn: Connection, scenario: Scenario, ids: list[int], options: dict[str, Any],
           theirs: Sequence[Connection] = ()) -> None:
    """A shard process: build the shard, then answer ("step", tick, heard) and ("finish",
    heard) until finished; an error goes back as ("error", its traceback). `theirs` are the
    first process's ends a fork copied here: closed, so that its death is an EOF here."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the first process's to act on
    for end in theirs:
        end.close()
    shard: Shard | None = None
    try:
        shard = Shard(scenario, ids, **options)
        while True:
            msg = conn.recv()
            if msg[0] == "step":
                conn.send(("ok", shard.step(msg[1], msg[2])))
            else:
                conn.send(("ok", shard.finish(msg[1])))
                return
    except EOFError:
        return  # the first process is gone or stopping us: nothing to answer
    except BaseException:
        with suppress(OSError):  # the first process is gone: nobody to tell
            conn.send(("error", traceback.format_exc()))
    finally:
        if shard is not None:
            shard.close()
        conn.close()


def _ask(conn: Connection, index: int, msg: tuple[Any, ...]) -> None:
    try:
        conn.send(msg)
    except OSError:  # a shard that died: its pipe is broken
        raise ShardError(f"shard {index} ended without an answer") from None


def _answer(conn: Connection, index: int) -> Any:
    try:
        kind, value = conn.recv()
    except (EOFError, OSError):  # a socket pair: a shard dying unread resets it
        raise ShardError(f"shard {index} ended without an answer") from None
    if kind == "error":
        raise ShardError(f"shard {index} failed:\n{value}")
    return value


@contextmanager
def _sigint_ignored() -> Iterator[None]:
    """SIGINT ignored meanwhile (a child started now inherits that), where it can be set."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, before)


def _context() -> multiprocessing.context.BaseContext:
    # fork shares the compiled solvers and starts in milliseconds; it is safe only while
    # this process runs one Python thread (a lock held by another thread would stay held;
    # the BLAS pool's native threads are fork-aware)
    if "fork" in multiprocessing.get_all_start_methods() and threading.active_count() == 1:
        return multiprocessing.get_context("fork")
    return multiprocessing.get_context("spawn")


def run_shards(scenario: Scenario, jobs: int, *, optimizer: str, seed: int, compiled: bool,
               capture: bool, on_step: Callable[[int, int], None] | None = None,
               timer: Callable[[], float] = time.perf_counter, threads: int = 1) -> SimResult:
    """`run_sim`: the UAVs in `jobs` shards (at most one per UAV), the first in this process,
    the others each in a process of its own, stopped when the run ends or fails."""
    groups = shard_ids(list(scenario.ids), jobs)
    options: dict[str, Any] = {"optimizer": optimizer, "seed": seed, "compiled": compiled,
                               "capture": capture, "timer": timer, "threads": threads}
    clock = LockstepClock(scenario)
    ctx = _context() if len(groups) > 1 else None
    conns: list[Connection] = []
    procs: list[multiprocessing.process.BaseProcess] = []
    first: Shard | None = None
    try:
        for ids in groups[1:]:
            mine, its = ctx.Pipe()
            inherited = [*conns, mine] if ctx.get_start_method() == "fork" else []
            proc = ctx.Process(target=_serve, args=(its, scenario, ids, options, inherited),
                               name=f"sim-shard-{ids[0]}", daemon=True)
            with _sigint_ignored():  # until _serve ignores it itself (a spawn imports first)
                proc.start()
            its.close()
            conns.append(mine)
            procs.append(proc)
        first = Shard(scenario, groups[0], **options)
        heard: list[Message] = []
        problems: Problems = []
        while not clock.done:
            tick = clock.tick()  # a scenario's agent_crash is the clock's to enact
            for j, conn in enumerate(conns):
                _ask(conn, j + 1, ("step", tick, heard))
            answers = [first.step(tick, heard)]
            answers += [_answer(conn, j + 1) for j, conn in enumerate(conns)]
            heard = [m for said, _, _ in answers for m in said]
            for _, inputs, found in answers:
                for msg in inputs:
                    if isinstance(msg, VehicleStep):
                        clock.on_vehicle(msg)
                    else:
                        clock.on_agent(msg)
                problems += found
            if not clock.complete():
                raise RuntimeError(f"sim: step {tick.k} did not complete, waiting for "
                                   f"{clock.waiting_for()}")
            if on_step is not None and not tick.end:
                on_step(tick.k + 1, scenario.steps)
            clock.advance()
        for j, conn in enumerate(conns):
            _ask(conn, j + 1, ("finish", heard))
        counters = first.finish(heard)
        for j, conn in enumerate(conns):
            counters += _answer(conn, j + 1)
    finally:
        if first is not None:
            first.close()
        for conn in conns:
            conn.close()  # a shard still waiting for a tick sees EOF and ends
        for proc in procs:
            proc.join(JOIN_TIMEOUT_S)
            if proc.is_alive():
                proc.terminate()
                proc.join()
    return sim_result(clock, scenario, optimizer, seed, counters, problems)


def available_cores() -> int:
    """The cores this process may run on (all of them where affinity is not known)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1
