"""The zenoh sessions of every participant: their config, their publishers' QoS, their end.

One builder, :func:`session_config`, for the agents' mesh (onboard.mesh), the embedded router
(onboard.router) and the lockstep participants that are not agents (:func:`client_config`:
vehicles, the clock, the live view). Those are clients of the given routers (the embedded one
of `up`, or `zenohd`), multicast scouting off, the lockstep lease, and reconnects while the
router is away.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import zenoh

__all__ = [
    "CONNECT_TIMEOUT_MS",
    "DEFAULT_LEASE_S",
    "KEEP_ALIVES_PER_LEASE",
    "LEASE_MS",
    "LOCKSTEP_LEASE_MS",
    "PLAN_CONGESTION",
    "PLAN_PRIORITY",
    "PLAN_QUEUE_BATCHES",
    "SHARED_MEMORY",
    "SessionLifetime",
    "client_config",
    "declare_publisher",
    "put_undeclared",
    "session_config",
    "undeclare_all",
]

LEASE_MS = 2000  # free-running: a lost process's tokens go within ~2 s
DEFAULT_LEASE_S = LEASE_MS / 1000.0  # the mesh's and the router's (zenoh's own is 10 s)
# Lockstep: nothing but the clock's hang grace (60 s) waits on wall time, so a session is not
# given up for seconds of silence. A process that dies still goes at once, with its TCP
# connection; the lease only judges one that is alive but starved (or a lost host). With
# 2 s, a 100-UAV lockstep `up` on 2 cores (120 processes) lost every token at step 0: the
# router's and the clock's keep-alives starved, and the clock counted everyone dead.
LOCKSTEP_LEASE_MS = 30000
KEEP_ALIVES_PER_LEASE = 4  # zenoh's transport.link.tx.keep_alive: keep-alives per lease
CONNECT_TIMEOUT_MS = 10000  # a client waits this long for a router at open
# Plans (and the lockstep messages) get their own priority so that Block traffic elsewhere
# cannot stall them (REFERENCES.md, zenoh 1.x); free-running, stale plans are worthless, so
# Drop and no batching.
PLAN_PRIORITY = zenoh.Priority.INTERACTIVE_HIGH
PLAN_CONGESTION = zenoh.CongestionControl.DROP
# Queue depth (batches) of the plan priority on every link, zenoh's default is 2: with
# express (one batch per plan) and a busy CPU, 2 slots dropped 0.1-2 % of plans at 5 x 50 Hz
# (benchmarks/bench_mesh.py); 16 dropped none. Always set, a config file notwithstanding.
PLAN_QUEUE_BATCHES = 16
_RETRY = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}
# zenoh 1.x copies any payload of 3072 bytes or more into shared memory between processes of
# a host. Plans of 200 UAVs and more are that big: a 250-UAV lockstep `up` on 2 cores lost
# 10 of 3,139 plans (every one of 3,833 bytes, in one step), their SHM watchdogs starved
# ("timer overrun"), and puts waited up to 4.2 s for the pool. Over TCP none was lost.
# Always off, a config file notwithstanding.
SHARED_MEMORY = False


def _put(conf: zenoh.Config, key: str, value: Any) -> None:
    conf.insert_json5(key, json.dumps(value))


def session_config(
    mode: str | None,
    *,
    config_file: str | Path | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    lease_ms: int | None = None,
    multicast: bool | None = False,
    plan_queue: bool = True,
    connect_timeout_ms: int = CONNECT_TIMEOUT_MS,
) -> zenoh.Config:
    """A zenoh Config: `config_file` (JSON5) as the base if given, and over it each field
    given here (None: the base's). `lease_ms` comes with its keep-alives, `plan_queue` the
    plan priority's deeper queue; a client (by `mode` or the file's) waits up to
    `connect_timeout_ms` for a router at open, then keeps retrying while it is away."""
    conf = zenoh.Config.from_file(str(config_file)) if config_file is not None else zenoh.Config()
    if mode is not None:
        _put(conf, "mode", mode)
    if multicast is not None:
        _put(conf, "scouting/multicast/enabled", multicast)
    if lease_ms is not None:
        _put(conf, "transport/link/tx/lease", lease_ms)
        _put(conf, "transport/link/tx/keep_alive", KEEP_ALIVES_PER_LEASE)
    if plan_queue:
        _put(conf, "transport/link/tx/queue/size/interactive_high", PLAN_QUEUE_BATCHES)
    _put(conf, "transport/shared_memory/enabled", SHARED_MEMORY)
    if connect:
        _put(conf, "connect/endpoints", list(connect))
    if listen:
        _put(conf, "listen/endpoints", list(listen))
    if (mode or json.loads(conf.get_json("mode"))) == "client":
        _put(conf, "connect/timeout_ms", connect_timeout_ms)
        _put(conf, "connect/retry", _RETRY)
    return conf


def client_config(connect: Sequence[str], config_file: str | Path | None = None,
                  lease_ms: int = LOCKSTEP_LEASE_MS) -> zenoh.Config:
    """A lockstep participant's (not an agent's): a client of the routers `connect`."""
    return session_config("client", config_file=config_file or None, connect=connect,
                          lease_ms=lease_ms, plan_queue=False)


def declare_publisher(session: zenoh.Session, key: str, *, lockstep: bool = True
                      ) -> zenoh.Publisher:
    """A publisher of the plan priority, express (no batching): congestion control Block in
    lockstep (none may vanish in a queue: the clock waits for each message), else Drop."""
    return session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.BLOCK if lockstep else PLAN_CONGESTION,
        priority=PLAN_PRIORITY, express=True)


def put_undeclared(session: zenoh.Session, key: str, data: bytes, *, lockstep: bool = True
                   ) -> None:
    """Put `data` on `key` with declare_publisher's QoS, without a declared publisher: for
    keys whose subscribers change during a run (the cells, wire/cells.py). A declared
    publisher turns on zenoh 1.x's writer-side filtering, which can drop a put while this
    session has not yet heard from its router of a subscriber declared meanwhile.
    Undeclared, every put goes to the router, which routes it by what it knows: every
    subscription declared before the clock's tick that released the put."""
    session.put(key, data,
                congestion_control=zenoh.CongestionControl.BLOCK if lockstep
                else PLAN_CONGESTION, priority=PLAN_PRIORITY, express=True)


def undeclare_all(entities: Iterable[Any]) -> None:
    """Undeclare each of `entities` in the given order (None skipped); one already gone with
    its session (a ZError) is no error."""
    for entity in entities:
        if entity is not None:
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()


class SessionLifetime:
    """The explicit lifetime of an object that owns one zenoh session (`with obj: ...`):
    the subclass sets `_session` in `open()` (returning self) and clears it in `close()`."""

    _session: zenoh.Session | None = None
    _what = "session"

    def open(self) -> SessionLifetime:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self):  # type: ignore[no-untyped-def]  # the subclass's own type
        return self if self.is_open else self.open()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._session is not None

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError(f"{self._what} is not open")
        return self._session
