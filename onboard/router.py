"""An embedded zenoh router, so that `formation-sitl up` needs no separate zenohd.

In-process (tests): ``with EmbeddedRouter(["tcp/127.0.0.1:7447"]) as router: ...``. As its
own process (what the launcher starts and stops)::

    formation-sitl router --listen tcp/127.0.0.1:7447 [--connect EP] [--lease-ms 2000]

prints ``{"ready": "router", "listen": [...]}`` on stdout once listening, and exits 0 on
SIGTERM/SIGINT (2 on bad flags, 1 if it cannot listen). Multicast scouting is off: agents
connect to it explicitly (``MeshConfig(mode="client", connect=[...])``).
"""

from __future__ import annotations

import math
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

import zenoh

from formation_core.errors import ConfigError
from wire.cli import OneLineParser, print_line
from wire.session import DEFAULT_LEASE_S, SessionLifetime, session_config

__all__ = ["EmbeddedRouter", "main", "router_config"]


def router_config(
    listen: Sequence[str],
    connect: Sequence[str] = (),
    lease_s: float = DEFAULT_LEASE_S,
    config_file: str | Path | None = None,
) -> zenoh.Config:
    """Router-mode zenoh Config: multicast scouting off, the given endpoints and lease, and
    the plan priority's deeper queue (wire.session.session_config, as the agents')."""
    if not listen and config_file is None:
        raise ConfigError("router: needs at least one listen endpoint")
    if not (math.isfinite(lease_s) and 0.1 <= lease_s <= 3600):
        raise ConfigError(f"router: lease_s must be in [0.1, 3600] (got {lease_s:g})")
    return session_config("router", config_file=config_file or None, connect=connect,
                          listen=listen, lease_ms=round(lease_s * 1000))


class EmbeddedRouter(SessionLifetime):
    """A zenoh session in router mode, with an explicit lifetime (context manager)."""

    _what = "router"

    def __init__(
        self,
        listen: Sequence[str],
        connect: Sequence[str] = (),
        lease_s: float = DEFAULT_LEASE_S,
        config_file: str | Path | None = None,
    ) -> None:
        self.listen = tuple(listen)
        self.connect = tuple(connect)
        self._config = router_config(self.listen, self.connect, lease_s, config_file)
        self._session: zenoh.Session | None = None

    def open(self) -> EmbeddedRouter:
        if self._session is not None:
            raise RuntimeError("router already open")
        self._session = zenoh.open(self._config)
        return self

    def close(self) -> None:
        session, self._session = self._session, None
        if session is not None:
            session.close()



def main(argv: Sequence[str] | None = None) -> int:
    parser = OneLineParser(prog="formation-sitl router",
                                     description="embedded zenoh router for formation-sitl")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                        help="another router to connect to (repeatable)")
    parser.add_argument("--lease-ms", type=float, default=DEFAULT_LEASE_S * 1000,
                        help="transport lease in ms (default %(default)g)")
    parser.add_argument("--config", "--zenoh-config", dest="config", default=None,
                        help="zenoh JSON5 config file as the base (e.g. `formation-sitl keys`'s "
                             "router.json5: TLS and the access control)")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    if not args.listen and args.config is None:
        args.listen = ["tcp/127.0.0.1:7447"]

    stop = threading.Event()

    def on_signal(_signum: int, _frame: FrameType | None) -> None:
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        try:
            router = EmbeddedRouter(args.listen, args.connect, args.lease_ms / 1000.0,
                                    args.config)
        except (ConfigError, zenoh.ZError) as exc:
            print(f"onboard.router: {exc}", file=sys.stderr)
            return 2
        try:
            router.open()
        except zenoh.ZError as exc:
            print(f"onboard.router: cannot start: {exc}", file=sys.stderr)
            return 1
        try:
            print_line({"ready": "router", "listen": list(args.listen)})
            while not stop.wait(0.5):
                pass
        finally:
            router.close()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 0


if __name__ == "__main__":
    sys.exit(main())
