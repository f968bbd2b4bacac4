"""A zenoh session for the lockstep participants that are not agents (vehicles, the clock).

Client of the given routers (the embedded one of `up`, or `zenohd`), multicast scouting off,
the lockstep lease, and reconnects while the router is away. Agents build their own
(onboard.mesh).
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import zenoh

__all__ = ["LEASE_MS", "LOCKSTEP_LEASE_MS", "SessionLifetime", "client_config"]

LEASE_MS = 2000  # free-running: a lost process's tokens go within ~2 s
# Lockstep: nothing but the clock's hang grace (60 s) waits on wall time, so a session is not
# given up for seconds of silence. A process that dies still goes at once, with its TCP
# connection; the lease only judges one that is alive but starved (or a lost host). With
# 2 s, a 100-UAV lockstep `up` on 2 cores (120 processes) lost every token at step 0: the
# router's and the clock's keep-alives starved, and the clock counted everyone dead.
LOCKSTEP_LEASE_MS = 30000


def client_config(connect: Sequence[str], config_file: str | None = None,
                  lease_ms: int = LOCKSTEP_LEASE_MS) -> zenoh.Config:
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    for key, value in (
        ("mode", "client"),
        ("scouting/multicast/enabled", False),
        ("transport/link/tx/lease", lease_ms),
        ("transport/link/tx/keep_alive", 4),
        ("connect/timeout_ms", 10000),
        ("connect/retry", {"period_init_ms": 100, "period_max_ms": 1000,
                           "period_increase_factor": 2}),
    ):
        conf.insert_json5(key, json.dumps(value))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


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
