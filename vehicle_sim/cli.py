"""`formation-sitl vehicle`: one (or --count K) simulated MAVLink vehicle(s).

    formation-sitl vehicle --id I --scenario FILE [--gcs-url URL] [--api-url URL]
        [--speedup X] [--signing-key FILE] [--count K] [--duration S]

Bad flags or a bad scenario exit 2 with one line. SIGINT/SIGTERM (or --duration simulated
seconds) end the run: sockets are closed, a JSON line with every vehicle's counters goes to
stdout, a one-line summary to stderr, and the exit status is 0.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Sequence

from formation_core.errors import FormationError
from formation_core.limits import MAX_UAV_ID
from formation_core.scenario import load_scenario
from vehicle_sim.autopilot import Autopilot
from vehicle_sim.clock import SimClock
from vehicle_sim.config import vehicle_config
from vehicle_sim.host import SendLateness, VehicleNode, run
from vehicle_sim.messages import CUSTOM_MODE_NAMES, mavlink
from wire.cells import CellGrid
from wire.cli import OneLineParser, UsageError, print_line
from wire.link import LinkUrl, UdpLink, parse_url
from wire.ports import api_port
from wire.signing import load_key

__all__ = ["main"]

log = logging.getLogger("vehicle_sim")

DEFAULT_GCS_URL = "udpout:127.0.0.1:14550"


def _epoch(text: str) -> float:
    """`--epoch`: a time.time() value, or `next:N` (the next multiple of N s, >= 2 s away)."""
    if text.startswith("next:"):
        try:
            n = float(text[5:])
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"bad --epoch {text!r}: next:N wants seconds") from None
        if not (math.isfinite(n) and n > 0):
            raise argparse.ArgumentTypeError(f"bad --epoch {text!r}: N must be > 0")
        return math.ceil((time.time() + 2.0) / n) * n
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"bad --epoch {text!r}: want UNIX_S or next:N") from None


def _parser() -> argparse.ArgumentParser:
    p = OneLineParser(raise_usage=True, prog="formation-sitl vehicle",
                      description=__doc__.split("\n\n")[0])
    p.add_argument("--id", type=int, required=True, help="system id of the (first) vehicle")
    p.add_argument("--scenario", required=True, help="scenario TOML ([[vehicles]] entries)")
    p.add_argument("--gcs-url", action="append", default=None,
                   help=f"ground-station link (default {DEFAULT_GCS_URL}; shared by --count); "
                        "repeat for more ground stations (e.g. QGroundControl beside a recorder)")
    p.add_argument("--api-url", default=None,
                   help="onboard-agent link (default udpout:127.0.0.1:PORT, PORT = 14540+id-1 for "
                        "ids 1-10, 14600+id-11 from 11 on: wire/ports.py); with "
                        "--count the port is the first vehicle's, +1 per vehicle")
    p.add_argument("--speedup", type=float, default=1.0, help="simulated s per wall s")
    p.add_argument("--signing-key", default=None,
                   help="MAVLink 2 signing key file (32 bytes, 64 hex digits or a passphrase)")
    p.add_argument("--count", type=int, default=1, help="host vehicles id..id+K-1")
    p.add_argument("--duration", type=float, default=None, help="stop after S simulated s")
    p.add_argument("--epoch", type=_epoch, default=None, metavar="UNIX_S|next:N",
                   help="wall-clock time (time.time()) of simulated t = 0; give every vehicle "
                        "of a run the same epoch so their clocks agree (default: now). "
                        "next:N = the next multiple of N wall seconds at least 2 s away, for "
                        "vehicles started separately within N s of each other (containers)")
    p.add_argument("--lockstep", action="store_true",
                   help="advance only the steps the lockstep clock (formation-sitl clock) "
                        "releases, over zenoh (docs/SITL.md); --speedup/--epoch do not apply")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="with --lockstep: zenoh router(s) to reach the clock "
                        "(default tcp/127.0.0.1:7447)")
    p.add_argument("--zenoh-config", default=None, help="with --lockstep: zenoh JSON5 file")
    p.add_argument("--formation-id", default=None,
                   help="with --lockstep: zenoh key chunk (default: the scenario's name)")
    p.add_argument("--log-level", default="INFO",
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def _links_for(k: int, vid: int, gcs: LinkUrl, api: LinkUrl | None) -> list[LinkUrl]:
    """GCS link: a udpout remote is shared, a udpin port is +k; API link: port +k."""
    g = gcs.with_port_offset(k) if gcs.mode == "udpin" else gcs
    a = (api.with_port_offset(k) if api is not None
         else LinkUrl("udpout", "127.0.0.1", api_port(vid)))
    for url in (g, a):
        if not 0 < url.port < 65536:
            raise UsageError(f"vehicle {vid}: link port {url.port} out of range")
    return [g, a]


def main(argv: list[str]) -> int:
    try:
        args = _parser().parse_args(argv)
        if not 1 <= args.id <= MAX_UAV_ID:
            raise UsageError(f"--id: must be 1..{MAX_UAV_ID} (got {args.id})")
        if args.count < 1 or args.id + args.count - 1 > MAX_UAV_ID:
            raise UsageError(f"--count: ids {args.id}..{args.id + args.count - 1} "
                              f"must stay within 1..{MAX_UAV_ID}")
        if not (math.isfinite(args.speedup) and args.speedup > 0):
            raise UsageError(f"--speedup: must be > 0 (got {args.speedup})")
        if args.duration is not None and not (math.isfinite(args.duration)
                                              and args.duration > 0):
            raise UsageError(f"--duration: must be > 0 (got {args.duration})")
        gcs_urls = [parse_url(u) for u in (args.gcs_url or [DEFAULT_GCS_URL])]
        gcs, extra_gcs = gcs_urls[0], gcs_urls[1:]
        if args.epoch is not None and not (math.isfinite(args.epoch) and
                                           abs(args.epoch - time.time()) < 3600):
            raise UsageError(f"--epoch: must be a time.time() within an hour of now "
                              f"(got {args.epoch})")
        api = parse_url(args.api_url) if args.api_url is not None else None
        scenario = load_scenario(args.scenario)
        ids = list(range(args.id, args.id + args.count))
        missing = [i for i in ids if i not in scenario.ids]
        if missing:
            raise UsageError(f"{scenario.source}: vehicles: no [[vehicles]] entry with id "
                              f"{missing[0]} (has {', '.join(map(str, scenario.ids))})")
        if args.lockstep and (args.epoch is not None or args.speedup != 1.0):
            raise UsageError("--lockstep: the clock paces the run; drop --speedup/--epoch")
        if not args.lockstep and (args.zenoh_connect or args.zenoh_config
                                  or args.formation_id):
            raise UsageError("--zenoh-connect/--zenoh-config/--formation-id need --lockstep")
        key = load_key(args.signing_key) if args.signing_key else None
        urls = [_links_for(k, vid, gcs, api) for k, vid in enumerate(ids)]
    except (UsageError, FormationError) as exc:
        text = str(exc)  # the parser's own errors already name the command
        prefix = "formation-sitl vehicle: "
        print(text if text.startswith(prefix) else prefix + text, file=sys.stderr)
        return 2

    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    nodes: list[VehicleNode] = []
    try:
        for k, (vid, (g, a)) in enumerate(zip(ids, urls, strict=True)):
            links = [UdpLink(g, "GCS")]
            try:
                links.append(UdpLink(a, "API"))
                links.extend(UdpLink(x, f"GCS{j + 2}") for j, x in enumerate(extra_gcs))
            except FormationError:
                for lk in links:
                    lk.close()
                raise
            # lockstep: no stream spread (each streams as if alone, as the GCS and `sim` see
            # it; a phase would also hold a first HEARTBEAT past step 0, which waits for it)
            ap = Autopilot(vehicle_config(scenario, vid, n_links=len(links),
                                          index=0 if args.lockstep else k,
                                          hosted=1 if args.lockstep else len(ids)))
            nodes.append(VehicleNode(ap, links, key=key))
    except FormationError as exc:
        for n in nodes:
            n.close()
        print(f"formation-sitl vehicle: {exc}", file=sys.stderr)
        return 2
    lockstep = None
    if args.lockstep:
        lockstep = (args.zenoh_connect or ["tcp/127.0.0.1:7447"], args.formation_id
                    or scenario.name, args.zenoh_config, CellGrid.of(scenario))
    return _serve(nodes, args.speedup, args.duration, ids, urls, key is not None, args.epoch,
                  lockstep)


def _serve(nodes: Sequence[VehicleNode], speedup: float, duration: float | None,
           ids: Sequence[int], urls: Sequence[Sequence[LinkUrl]], signing: bool,
           epoch: float | None = None,
           lockstep: tuple[list[str], str, str | None, CellGrid] | None = None) -> int:
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
    first, last = ids[0], ids[-1]
    log.info("vehicle %s: GCS %s (local %s:%d), API %s, speedup %g, signing %s",
             first if first == last else f"{first}..{last}", urls[0][0],
             *nodes[0].links[0].local_addr, urls[0][1], speedup, "on" if signing else "off")
    clock_link = None
    if lockstep is not None:
        from vehicle_sim.lockstep import ClockLink

        try:
            clock_link = ClockLink(lockstep[0], lockstep[1], ids, lockstep[2], lockstep[3])
        except Exception as exc:  # zenoh's errors: bad endpoint, no router
            for node in nodes:
                node.close()
            print(f"formation-sitl vehicle: zenoh: {str(exc).splitlines()[0]}", file=sys.stderr)
            return 2
        print_line({"ready": "vehicle", "ids": list(ids)})
    elif epoch is not None:  # shared start: wait for it, then anchor t = 0 at the epoch
        while not stop.is_set() and time.time() < epoch:
            time.sleep(min(0.05, max(0.0, epoch - time.time())))
    clock = SimClock(speedup)
    if epoch is not None:
        clock.anchor_wall(epoch, time.time())
    wall0 = time.monotonic()
    lateness = None if clock_link is not None else SendLateness(clock)
    try:
        if clock_link is not None:
            from vehicle_sim.lockstep import run_lockstep

            t_end = run_lockstep(nodes, clock_link, should_stop=stop.is_set)
        else:
            t_end = run(nodes, clock, duration, should_stop=stop.is_set, lateness=lateness)
    finally:
        if clock_link is not None:
            clock_link.close()
        for node in nodes:
            c = node.autopilot.counters
            node.autopilot.say(mavlink.MAV_SEVERITY_INFO,
                               f"exit: rx {c.rx_frames} ok, {c.rx_errors} bad")
            node.flush_announcements()
            node.close()
    wall = time.monotonic() - wall0
    report = {
        "event": "vehicle_exit", "t_s": round(t_end, 3), "wall_s": round(wall, 3),
        **({} if lateness is None else {"send_lateness": lateness.summary()}),
        "vehicles": {
            str(n.sysid): {
                "mode": CUSTOM_MODE_NAMES.get(n.autopilot.mode, "?"),
                "north_m": round(float(n.autopilot.state[0]), 3),
                "east_m": round(float(n.autopilot.state[1]), 3),
                "speed_mps": round(float(n.autopilot.state[2]), 3),
                "heading_deg": round(math.degrees(float(n.autopilot.state[3])) % 360.0, 3),
                "counters": n.autopilot.counters.as_dict(),
            } for n in nodes
        },
    }
    print_line(report, compact=True)
    rx = sum(n.autopilot.counters.rx_frames for n in nodes)
    bad = sum(n.autopilot.counters.rx_errors for n in nodes)
    log.info("vehicle %s: %.1f s simulated in %.1f s wall; %d frames ok, %d dropped",
             first if first == last else f"{first}..{last}", t_end, wall, rx, bad)
    return 0


build_parser = _parser  # the public name other tools (compose checks) call
