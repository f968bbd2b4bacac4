"""`formation-sitl gcs`: the ground station monitor, and `formation-sitl gcs send ACTION`.

Thin: flags are parsed here, the work is in `gcs.station`, `gcs.model`, `gcs.view` and
`gcs.commands`. Exit status: 0 ok, 1 runtime failure (port in use, command not
acknowledged ACCEPTED by every target), 2 bad usage or a bad scenario file.
"""

from __future__ import annotations

import argparse
import errno
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink2
from rich.live import Live

from formation_core.errors import ConfigError, ScenarioError
from formation_core.limits import MAX_UAV_ID
from formation_core.scenario import Scenario, load_scenario
from gcs.commands import COMMANDS, discover, send_formation_command
from gcs.link import Codec, Endpoint, UdpLink, parse_url
from gcs.livemap import live_frame, scene_of
from gcs.model import GcsModel, ModelEvent
from gcs.station import GroundStation
from gcs.view import render
from gcs.web import MapServer, parse_http_address
from wire.cli import OneLineParser, UsageError, print_line
from wire.signing import load_key

if TYPE_CHECKING:
    from gcs.foxglove_live import FoxgloveLive

DEFAULT_LISTEN = "udpin:0.0.0.0:14550"
DEFAULT_RELAY = "udpin:127.0.0.1:14551"
MAP_PERIOD_S = 0.05


def _endpoint(flag: str, url: str) -> Endpoint:
    try:
        return parse_url(url)
    except ConfigError as exc:
        raise UsageError(f"gcs: {flag}: {exc}") from None


def _scenario(path: str | None) -> Scenario | None:
    if path is None:
        return None
    try:
        return load_scenario(path)
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None


def _positive(flag: str, value: float | None) -> None:
    if value is not None and not value > 0:
        raise UsageError(f"gcs: {flag}: must be > 0 (got {value:g})")


def _sysid(value: int) -> None:
    if not 1 <= value <= 255:
        raise UsageError(f"gcs: --sysid: must be in 1..255 (got {value})")


# --------------------------------------------------------------------------- monitor


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(raise_usage=True, prog="formation-sitl gcs", description=(
        "MAVLink ground station (sysid 255): live view of the formation, tlog recording, "
        "a relay for other MAVLink clients. `formation-sitl gcs send ACTION` sends a "
        "formation command."))
    p.add_argument("--listen", default=DEFAULT_LISTEN, metavar="URL",
                   help=f"vehicle-facing link (default {DEFAULT_LISTEN})")
    p.add_argument("--tlog", metavar="FILE", help="record a telemetry log (tlog) to FILE")
    p.add_argument("--tlog-append", action="store_true",
                   help="append to an existing --tlog FILE (a restarted station: its readiness "
                        "line says where its records begin, tlog_offset)")
    p.add_argument("--scenario", metavar="FILE",
                   help="scenario: map origin, d_safe/d_com alarms, radar names, UAV list")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S wall seconds")
    p.add_argument("--no-view", action="store_true",
                   help="log lines instead of the live view (implied without a terminal)")
    p.add_argument("--sysid", type=int, default=255, help="own MAVLink system id (default 255)")
    p.add_argument("--relay", default=DEFAULT_RELAY, metavar="URL|none",
                   help=f"client link for gcs send / MAVProxy / QGC (default {DEFAULT_RELAY}; "
                        "'none' disables; in use -> warning, no relay)")
    p.add_argument("--forward", action="append", default=[], metavar="URL",
                   help="push all vehicle traffic to URL (udpout:HOST:PORT, e.g. QGC); "
                        "repeatable")
    p.add_argument("--snapshot", metavar="FILE",
                   help="write the live model as JSON to FILE every second and at exit")
    p.add_argument("--log-interval", type=float, default=5.0, metavar="S",
                   help="seconds between summary lines without the live view (default 5)")
    p.add_argument("--http", metavar="HOST:PORT",
                   help="serve the live map in a browser at http://HOST:PORT/ (port 0: any)")
    p.add_argument("--foxglove", metavar="HOST:PORT",
                   help="serve the run to Foxglove at ws://HOST:PORT (the Foxglove WebSocket "
                        "protocol; port 0: any; needs --scenario)")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing key (the vehicles'): what the station sends is signed")
    p.add_argument("--check", action="store_true",
                   help="validate flags and scenario, open nothing, exit 0")
    return p


@dataclass(frozen=True)
class MonitorConfig:
    """The validated flags of the monitor."""

    listen: Endpoint
    relay: Endpoint | None
    relay_is_default: bool
    forwards: tuple[Endpoint, ...]
    scenario: Scenario | None
    tlog: Path | None
    snapshot: Path | None
    duration_s: float | None
    view: bool
    sysid: int
    log_interval_s: float
    check: bool
    http: tuple[str, int] | None = None
    signing_key: bytes | None = None
    tlog_append: bool = False
    foxglove: tuple[str, int] | None = None


def parse_monitor_args(argv: Sequence[str]) -> MonitorConfig:
    """Parse and validate; raises `UsageError` (one line) on anything wrong."""
    args = build_parser().parse_args(list(argv))
    _positive("--duration", args.duration)
    _positive("--log-interval", args.log_interval)
    _sysid(args.sysid)
    listen = _endpoint("--listen", args.listen)
    if listen.mode != "udpin":
        raise UsageError("gcs: --listen: the vehicle link must be udpin:HOST:PORT")
    relay = None if args.relay.lower() == "none" else _endpoint("--relay", args.relay)
    if relay is not None and relay.mode != "udpin":
        raise UsageError("gcs: --relay: must be udpin:HOST:PORT (or none)")
    forwards = tuple(_endpoint("--forward", f) for f in args.forward)
    for f in forwards:
        if f.mode != "udpout":
            raise UsageError(f"gcs: --forward: must be udpout:HOST:PORT (got {f})")
    for flag, path in (("--tlog", args.tlog), ("--snapshot", args.snapshot)):
        if path:
            _output_file(flag, Path(path))
    if args.tlog_append and not args.tlog:
        raise UsageError("gcs: --tlog-append: needs --tlog FILE")
    http = fox = None
    try:
        if args.http is not None:
            http = parse_http_address("gcs: --http", args.http)
        if args.foxglove is not None:
            fox = parse_http_address("gcs: --foxglove", args.foxglove)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if fox is not None and not args.scenario:
        raise UsageError("gcs: --foxglove: needs --scenario FILE (the origin, ids, threats)")
    return MonitorConfig(
        listen=listen, relay=relay, relay_is_default=args.relay == DEFAULT_RELAY,
        forwards=forwards, scenario=_scenario(args.scenario),
        tlog=Path(args.tlog) if args.tlog else None,
        snapshot=Path(args.snapshot) if args.snapshot else None,
        duration_s=args.duration, view=not args.no_view, sysid=args.sysid,
        log_interval_s=args.log_interval, check=args.check, http=http,
        signing_key=_signing_key(args.signing_key), tlog_append=args.tlog_append,
        foxglove=fox,
    )


def _signing_key(path: str | None, prog: str = "gcs") -> bytes | None:
    if path is None:
        return None
    try:
        return load_key(path)
    except ConfigError as exc:
        raise UsageError(f"{prog}: --signing-key {exc}") from None


def _output_file(flag: str, path: Path) -> None:
    """A file this station will write: refuse it now, not after the links are open."""
    if path.is_dir():
        raise UsageError(f"gcs: {flag} {path}: is a directory")
    parent = path.resolve().parent
    if not parent.is_dir():
        raise UsageError(f"gcs: {flag} {path}: no directory {parent}")


def _bind_fails(endpoint: Endpoint) -> bool:
    """True if binding `endpoint` (udpin) now fails with "address in use", as UdpLink would."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((endpoint.host, endpoint.port))
        except OSError as exc:
            return exc.errno == errno.EADDRINUSE
    return False


def _in_use(flag: str, endpoint: Endpoint) -> OSError:
    return OSError(errno.EADDRINUSE,
                   f"{flag} {endpoint}: UDP port {endpoint.port} is already in use")


def _open_station(cfg: MonitorConfig) -> GroundStation:
    model = GcsModel(cfg.scenario, own_sysid=cfg.sysid)
    try:
        return GroundStation(cfg.listen, model, relay=cfg.relay, tlog=cfg.tlog,
                             tlog_append=cfg.tlog_append, forwards=cfg.forwards,
                             sysid=cfg.sysid, signing_key=cfg.signing_key)
    except OSError as exc:
        if exc.errno != errno.EADDRINUSE:
            raise
        # which bind failed? the vehicle link is opened first, then the relay
        if _bind_fails(cfg.listen):
            raise _in_use("--listen", cfg.listen) from None
        if cfg.relay is None or not _bind_fails(cfg.relay):
            raise
        if not cfg.relay_is_default:
            raise _in_use("--relay", cfg.relay) from None
    # the default relay port is taken (another gcs?): run without a relay
    print(f"gcs: relay {cfg.relay} in use; running without a relay", file=sys.stderr)
    return GroundStation(cfg.listen, model, relay=None, tlog=cfg.tlog,
                         tlog_append=cfg.tlog_append, forwards=cfg.forwards, sysid=cfg.sysid,
                         signing_key=cfg.signing_key)


def _client_urls(station: GroundStation) -> list[str]:
    return [c.local_url if c.endpoint.mode == "udpin" else str(c.endpoint)
            for c in station.clients]


def monitor_main(argv: Sequence[str]) -> int:
    try:
        cfg = parse_monitor_args(argv)
    except UsageError as exc:
        print(exc, file=sys.stderr)
        return 2
    if cfg.check:
        print(f"gcs: ok: listen {cfg.listen}, relay {cfg.relay or 'none'}, "
              f"forward {', '.join(map(str, cfg.forwards)) or 'none'}")
        return 0
    try:
        station = _open_station(cfg)
    except OSError as exc:
        print(f"gcs: cannot open links: {exc.strerror or exc}", file=sys.stderr)
        return 1
    try:
        web, fox = _open_views(cfg)
    except _ServeError as exc:
        station.close()
        print(exc, file=sys.stderr)
        return 1
    stop = {"flag": False}

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop["flag"] = True

    in_main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGTERM, on_signal) if in_main else None
    try:
        header = "formation-sitl gcs  listen " + station.vehicles.local_url + "".join(
            f"  client {u}" for u in _client_urls(station))
        live = cfg.view and sys.stdout.isatty()
        if not live:
            print(header, file=sys.stderr, flush=True)
        # the readiness contract (up waits for it): listening, the tlog open
        ready = {"ready": "gcs", "listen": station.vehicles.local_url,
                 "clients": _client_urls(station)}
        if station.tlog is not None:
            ready["tlog_offset"] = station.tlog.start_offset
        if web is not None:
            ready["http"] = web.url
        if fox is not None:
            ready["foxglove"] = fox.url
        print_line(ready, file=sys.stderr)
        _run(station, cfg, header, live, lambda: stop["flag"], web, fox)
    except KeyboardInterrupt:
        pass
    finally:
        if in_main:
            signal.signal(signal.SIGTERM, old)
        if web is not None:
            web.close()
        if fox is not None:
            fox.close()
        if cfg.snapshot is not None:
            station.write_snapshot(cfg.snapshot)
        station.close()
    return 0


class _ServeError(Exception):
    """--http or --foxglove could not be served (one line)."""


def _open_views(cfg: MonitorConfig) -> tuple[MapServer | None, FoxgloveLive | None]:
    """The browser map and the Foxglove server the flags ask for."""
    web = fox = None
    if cfg.http is not None:
        try:
            web = MapServer(*cfg.http, scene_of(cfg.scenario))
        except OSError as exc:
            raise _ServeError(f"gcs: --http {cfg.http[0]}:{cfg.http[1]}: cannot serve: "
                              f"{exc.strerror or exc}") from None
        print(f"gcs: map at {web.url}", file=sys.stderr, flush=True)
    if cfg.foxglove is not None and cfg.scenario is not None:
        from gcs.foxglove_live import FoxgloveLive  # the SDK only when asked for

        try:
            fox = FoxgloveLive(*cfg.foxglove, cfg.scenario)
        except Exception as exc:  # the SDK raises its own error for a port in use
            if web is not None:
                web.close()
            raise _ServeError(f"gcs: --foxglove {cfg.foxglove[0]}:{cfg.foxglove[1]}: "
                              f"cannot serve: {exc}") from None
        print(f"gcs: Foxglove at {fox.url}", file=sys.stderr, flush=True)
    return web, fox


def _run(station: GroundStation, cfg: MonitorConfig, header: str, live: bool,
         should_stop: Callable[[], bool], web: MapServer | None = None,
         fox: FoxgloveLive | None = None) -> None:
    t0 = station.clock()
    last = {"snap": -1e9, "log": t0, "view": -1e9, "map": -1e9, "map_msgs": -1, "fox": -1e9}
    lv: Live | None = None

    def on_tick(events: list[ModelEvent]) -> None:
        now = station.clock()
        # the map at the telemetry rate, at most 20 frames per wall second
        msgs = station.model.messages
        if web is not None and now - last["map"] >= MAP_PERIOD_S and msgs != last["map_msgs"]:
            web.publish(live_frame(station.model, now))
            last["map"], last["map_msgs"] = now, msgs
        if fox is not None:  # a sample per new control step, looked for at most 20 times/s
            fox.note(events, station.model)
            if now - last["fox"] >= MAP_PERIOD_S:
                fox.publish(station.model, now)
                last["fox"] = now
        if cfg.snapshot is not None and now - last["snap"] >= 1.0:
            station.write_snapshot(cfg.snapshot)
            last["snap"] = now
        if lv is not None:
            if now - last["view"] >= 0.25:
                lv.update(render(station.model, now, header))
                last["view"] = now
            return
        for e in events:
            print(f"[{now - t0:7.1f}s] {e.text}", flush=True)
        if now - last["log"] >= cfg.log_interval_s:
            last["log"] = now
            print(f"[{now - t0:7.1f}s] {summary_line(station, now)}", flush=True)

    if live:
        with Live(render(station.model, t0, header), refresh_per_second=4,
                  screen=False) as lv:
            station.run(cfg.duration_s, on_tick, should_stop)
    else:
        station.run(cfg.duration_s, on_tick, should_stop)
        print(f"[{station.clock() - t0:7.1f}s] {summary_line(station, station.clock())}",
              flush=True)


def summary_line(station: GroundStation, now: float) -> str:
    """One line: each UAV's FSM state and link, separation, pair distance, counters."""
    rows = station.model.rows(now)
    f = station.model.formation(now)
    states = " ".join(f"{r.id}:{r.fsm_name}/{r.link}" for r in rows) or "no UAV yet"
    sep = "-" if f.min_separation_m is None else f"{f.min_separation_m:.0f} m"
    far = "-" if f.max_pair_distance_m is None else f"{f.max_pair_distance_m:.0f} m"
    alarms = f" ALARM {'; '.join(f.alarms)}" if f.alarms else ""
    return (f"{len(rows)} UAV(s) {states}; min sep {sep}; max pair {far}; "
            f"{station.model.messages} msgs, {station.bad_packets} bad{alarms}")


# --------------------------------------------------------------------------- send


def build_send_parser() -> argparse.ArgumentParser:
    p = OneLineParser(raise_usage=True, prog="formation-sitl gcs send", description=(
        "Send a formation command (COMMAND_LONG 31010, docs/WIRE.md) to the agents and wait "
        "for their COMMAND_ACK. Exit 0 if every targeted agent answered ACCEPTED."))
    p.add_argument("action", choices=list(COMMANDS), help="; ".join(
        f"{c.name}: {c.help}" for c in COMMANDS.values()))
    p.add_argument("uav", nargs="?", type=int, metavar="ID", help="UAV id for remove/add")
    p.add_argument("--listen", default=None, metavar="URL", help=(
        f"udpin:HOST:PORT to act as the vehicles' GCS (default {DEFAULT_LISTEN}, falling back "
        f"to udpout:{DEFAULT_RELAY.split(':', 1)[1]} when that port is taken), or "
        "udpout:HOST:PORT to go through a running `gcs` relay or another MAVLink router"))
    p.add_argument("--target", default="all", metavar="SYSID|all",
                   help="one UAV id, or all UAVs heard (default all)")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="seconds to wait for the ACKs (default 5)")
    p.add_argument("--retry", type=float, default=1.0, metavar="S",
                   help="retransmit an unanswered command every S seconds (default 1)")
    p.add_argument("--discover", type=float, default=3.0, metavar="S",
                   help="seconds to wait for the targets' heartbeats (default 3)")
    p.add_argument("--scenario", metavar="FILE",
                   help="with --target all: wait for exactly the scenario's UAVs")
    p.add_argument("--sysid", type=int, default=255, help="own MAVLink system id (default 255)")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing key (the vehicles'): sign the command; a vehicle "
                        "with a key refuses (and counts) an unsigned one")
    p.add_argument("--check", action="store_true", help="validate, open nothing, exit 0")
    return p


def _open_send_link(url: str | None, codec: Codec) -> UdpLink:
    if url is not None:
        return UdpLink(parse_url(url), codec)
    try:
        return UdpLink(parse_url(DEFAULT_LISTEN), codec)
    except OSError as exc:
        if exc.errno != errno.EADDRINUSE:
            raise
    fallback = "udpout:" + DEFAULT_RELAY.split(":", 1)[1]
    print(f"gcs send: {DEFAULT_LISTEN} in use; going through the relay at {fallback}",
          file=sys.stderr)
    return UdpLink(parse_url(fallback), codec)


def send_main(argv: Sequence[str]) -> int:
    try:
        args = build_send_parser().parse_args(list(argv))
        cmd = COMMANDS[args.action]
        if cmd.needs_id and args.uav is None:
            raise UsageError(f"gcs send {cmd.name}: needs a UAV id (gcs send {cmd.name} ID)")
        if not cmd.needs_id and args.uav is not None:
            raise UsageError(f"gcs send {cmd.name}: takes no UAV id (got {args.uav})")
        if args.uav is not None and not 1 <= args.uav <= MAX_UAV_ID:
            raise UsageError(f"gcs send: ID: must be in 1..{MAX_UAV_ID} (got {args.uav})")
        for flag, v in (("--timeout", args.timeout), ("--retry", args.retry),
                        ("--discover", args.discover)):
            _positive(flag, v)
        _sysid(args.sysid)
        if args.listen is not None:
            _endpoint("--listen", args.listen)
        target: int | None = None
        if args.target != "all":
            try:
                target = int(args.target)
            except ValueError:
                raise UsageError(f"gcs send: --target: a UAV id or 'all' "
                                  f"(got {args.target!r})") from None
            if not 1 <= target <= MAX_UAV_ID:
                raise UsageError(f"gcs send: --target: must be in 1..{MAX_UAV_ID} (got {target})")
        scenario = _scenario(args.scenario)
        key = _signing_key(args.signing_key, "gcs send")
    except UsageError as exc:
        print(exc, file=sys.stderr)
        return 2
    if args.check:
        print(f"gcs send: ok: {cmd.name} (I{cmd.event}) to {args.target}")
        return 0
    codec = Codec(args.sysid, 190, key)
    try:
        link = _open_send_link(args.listen, codec)
    except OSError as exc:
        print(f"gcs send: cannot open link: {exc.strerror or exc}", file=sys.stderr)
        return 1
    hb = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID,
                                            0, 0, mavlink2.MAV_STATE_ACTIVE, 3)
    with link:
        want = {target} if target is not None else (set(scenario.ids) if scenario else None)
        t0 = time.monotonic()
        heard = discover(link, want=want, timeout_s=args.discover,
                         heartbeat=lambda: link.send(codec.encode(hb)))
        targets = [target] if target is not None else sorted(heard)
        missing = sorted((want or set()) - heard)
        if not targets or (target is not None and target not in heard):
            print(f"gcs send: no {'UAV ' + str(target) if target else 'UAV'} heard on "
                  f"{link.endpoint} within {args.discover:g} s", file=sys.stderr)
            return 1
        results = send_formation_command(link, codec, cmd.event, targets, args.uav,
                                         timeout_s=args.timeout, retry_s=args.retry)
    ok = all(r.accepted for r in results) and not missing
    for r in results:
        print(f"gcs send {cmd.name}: {r.describe()}")
    for m in missing:
        print(f"gcs send {cmd.name}: UAV {m}: not heard, not sent")
    print(f"gcs send {cmd.name}: {'acknowledged' if ok else 'NOT acknowledged'} "
          f"by {sum(r.accepted for r in results)}/{len(results) + len(missing)} "
          f"({time.monotonic() - t0:.2f} s)")
    return 0 if ok else 1


def main(argv: list[str]) -> int:
    """`formation-sitl gcs ...` (monitor) and `formation-sitl gcs send ...`."""
    if argv and argv[0] == "send":
        return send_main(argv[1:])
    return monitor_main(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
