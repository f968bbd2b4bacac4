"""`formation-sitl up`: the real SITL on one machine, and `formation-sitl demo`.

Starts the solver warm-up and a zenoh router (`formation-sitl router`), the recording ground
station, the lockstep clock, the agent and vehicle processes (one per UAV in small
formations, runs of consecutive UAVs per process in large ones: engine/up_plan.py's
default_layout) — each as the same `formation-sitl ...` command a user would type — and
supervises them (engine/supervision.py): a child that dies is reported, not hidden;
everything is stopped on the scenario's end, on Ctrl-C, on SIGTERM, on error and on timeout
(children also get SIGTERM if this process dies, via PR_SET_PDEATHSIG). Lockstep (the
default): simulated time advances one control step at a time when every live UAV has acted
(clock/, docs/SITL.md), so the run is the same on any host and at any load, and the same as
`sim`. `--realtime`: the free-running SITL paced by the wall clock, which measures its own
lateness. Afterwards it writes DIR/report.json (same keys as `sim`; from the clock's record
in lockstep, from the ground station's tlog in real time), DIR/run.tlog,
DIR/trajectories.npz, per-process logs in DIR/logs/, and the figures.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import signal
import socket
import sys
from collections.abc import Sequence
from pathlib import Path

from engine.outcome import finish_run
from engine.supervision import Supervisor
from engine.up_plan import (
    AGENT_PROCESSES_PER_CORE,
    MAX_AGENTS_PER_PROCESS,
    SMALL_FLEET_UAVS,
    VEHICLES_PER_PROCESS,
    Layout,
    UpConfig,
    default_layout,
)
from formation_core.errors import ConfigError, ScenarioError
from formation_core.scenario import Scenario, load_scenario
from launcher import SCENARIO_HELP, OneLineParser, out_problem, resolve_scenario, shipped_scenario
from launcher.live import LiveView
from wire.ports import MAX_UAVS, api_port
from wire.signing import load_key

PAPER = shipped_scenario("paper")
DEMO_SPEEDUP = 10.0
DEMO_OUT = Path("out/demo")
DEMO_HTTP = "127.0.0.1:8765"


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


class Launcher(Supervisor):
    """`up`'s run: the engine supervises its children, then `_finish` reports."""

    def __init__(self, cfg: UpConfig) -> None:
        super().__init__(cfg, lambda: LiveView(cfg.scenario, cfg.zenoh_endpoints, live=cfg.live,
                                               config_file=cfg.zenoh_config_file("observer")))

    def run(self) -> int:
        return self._finish(self.supervise())

    def _finish(self, wall_s: float) -> int:
        return finish_run(self, wall_s)


def parse_kill(text: str) -> tuple[int, float]:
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
                       help=SCENARIO_HELP)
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
    p.add_argument("--stop-agent", action="append", default=[], metavar="ID@SIM_S",
                   help="SIGSTOP agent ID at simulated time S (a hang, asked for: the clock "
                        "gives it up by its lease; lockstep)")
    for what, does in (("router", "the embedded zenoh router (up restarts it)"),
                       ("clock", "the lockstep clock (up restarts it from its journal)"),
                       ("gcs", "the recording ground station (up restarts it, the tlog "
                               "goes on)")):
        p.add_argument(f"--kill-{what}", action="append", default=[], metavar="SIM_S",
                       help=f"SIGKILL {does} at simulated time S; repeatable (lockstep)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                   help="MAVLink 2 signing key (32 bytes, 64 hex digits or a passphrase) for "
                        "the vehicles, the agents and the ground station; `gcs send` then "
                        "needs it too")
    p.add_argument("--insecure-mesh", action="store_true",
                   help="plain TCP on the mesh: no certificates, no access control (anyone "
                        "who reaches the router can put any key); recorded in report.json")
    p.add_argument("--keys", type=Path, default=None, metavar="DIR",
                   help="the mesh's certificates from `formation-sitl keys` (needed with "
                        "--zenoh-connect; default: a throw-away set in OUT/keys)")
    p.add_argument("--agents-per-process", type=int, default=None, metavar="K",
                   help="host up to K agents (consecutive ids) in each agent process, sharing "
                        "its runtime (`agent --count K`; lockstep only). Default: 1 up to "
                        f"{SMALL_FLEET_UAVS} UAVs and with --realtime; above, "
                        f"{AGENT_PROCESSES_PER_CORE} agent process(es) per core, at most "
                        f"{MAX_AGENTS_PER_PROCESS} agents a process. An agent "
                        "--kill-agent names always gets a process of its own")
    p.add_argument("--vehicles-per-process", type=int, default=None, metavar="K",
                   help="host up to K vehicles (consecutive ids) in each vehicle process "
                        "(`vehicle --count K`: each keeps its own system id and ports). "
                        f"Default: 1 up to {SMALL_FLEET_UAVS} UAVs and with --realtime; "
                        f"{VEHICLES_PER_PROCESS} above (docs/SITL.md, \"Process layout\")")
    if demo:
        p.add_argument("--http", default=DEMO_HTTP, metavar="HOST:PORT|none",
                       help=f"the live map in a browser (default {DEMO_HTTP}, another free "
                            "port when that one is taken; 'none': no map)")
    else:
        p.add_argument("--http", default=None, metavar="HOST:PORT",
                       help="serve the live map in a browser at http://HOST:PORT/ "
                            "(the ground station's; port 0: any free port)")
    p.add_argument("--foxglove", default=None, metavar="HOST:PORT",
                   help="serve the run live to Foxglove at ws://HOST:PORT (the ground "
                        "station's; port 0: any free port; docs/GCS.md, \"Foxglove\")")
    return p


_ENDPOINT = re.compile(r"[a-z][a-z0-9-]*/\S+")


def _port(flag: str, port: int) -> None:
    if not 1 <= port <= 65535:
        raise ConfigError(f"{flag}: must be in 1..65535 (got {port})")


def _vehicle(flag: str, vid: int, ids: Sequence[int]) -> None:
    if vid not in ids:
        raise ConfigError(f"{flag}: {vid} is not a vehicle of the scenario "
                          f"(vehicles {', '.join(map(str, ids))})")


def _check_pace(args: argparse.Namespace, scenario: Scenario) -> None:
    if args.speedup is not None and not 0 < args.speedup <= (100 if args.realtime else 10000):
        raise ConfigError(f"--speedup: must be in (0, {100 if args.realtime else 10000}] "
                          f"(got {args.speedup:g})")
    if args.allow_late and not args.realtime:
        raise ConfigError("--allow-late: only with --realtime (lockstep is never late)")
    if not (math.isfinite(args.hang_grace_s) and args.hang_grace_s > 0):
        raise ConfigError(f"--hang-grace-s: must be > 0 (got {args.hang_grace_s:g})")
    if len(scenario.ids) > MAX_UAVS or max(scenario.ids) > MAX_UAVS:
        raise ConfigError(f"{args.scenario}: up runs UAV ids 1..{MAX_UAVS}")


def _check_mesh(args: argparse.Namespace, scenario: Scenario) -> None:
    """The formation id, the zenoh endpoints and the network flags."""
    from formation_core.radio import merge_network
    from wire.flags import parse_blackout
    from wire.keys import formation_id_problem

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


def _kills(args: argparse.Namespace, scenario: Scenario) -> list[tuple[int, float]]:
    """The agents up kills, (UAV id, simulated s): --kill-agent, and in real time the
    scenario's agent_crash events too."""
    kills = [parse_kill(k) for k in args.kill_agent]
    for text, (vid, t_kill) in zip(args.kill_agent, kills, strict=True):
        _vehicle(f"--kill-agent {text!r}: ID", vid, scenario.ids)
        if t_kill >= scenario.duration_s:
            raise ConfigError(f"--kill-agent {text!r}: {t_kill:g} s is not before the "
                              f"scenario's end ({scenario.duration_s:g} s)")
    if args.realtime:  # lockstep: the clock enacts the scenario's agent_crash, as in `sim`
        kills += [(int(e.id), e.t_s) for e in scenario.events
                  if e.event == "agent_crash" and e.id is not None]
    return kills


def _faults(args: argparse.Namespace, scenario: Scenario,
            kills: Sequence[tuple[int, float]]) -> list:
    """--stop-agent and --kill-router/clock/gcs (engine/faults.py), checked."""
    from engine.faults import FAULT_KINDS, parse_fault

    faults = [parse_fault(kind, text, tuple(scenario.ids), scenario.duration_s)
              for kind in FAULT_KINDS
              for text in getattr(args, kind.replace("-", "_"))]
    for f in faults:
        if args.realtime:
            raise ConfigError(f"{f.flag}: lockstep only (its time is the clock's ticks)")
        if f.kind == "kill-router" and args.zenoh_connect:
            raise ConfigError(f"{f.flag}: the routers of --zenoh-connect are not up's")
        if f.kind == "kill-gcs" and args.no_gcs:
            raise ConfigError(f"{f.flag}: there is no ground station (--no-gcs)")
        if f.uav is not None and f.uav in {vid for vid, _ in kills}:
            raise ConfigError(f"{f.flag}: agent {f.uav} is killed by --kill-agent too")
    return faults


def _check_links(args: argparse.Namespace, ids: Sequence[int]) -> None:
    """The extra GCS links and every port flag, in range and apart."""
    from wire.link import parse_url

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


def layout_from_flags(args: argparse.Namespace, n_uavs: int) -> Layout:
    """How many agents and vehicles share a process: the flags given, else the default rule
    (engine.up_plan.default_layout)."""
    for flag, k in (("--agents-per-process", args.agents_per_process),
                    ("--vehicles-per-process", args.vehicles_per_process)):
        if k is not None and not 1 <= k <= MAX_UAVS:
            raise ConfigError(f"{flag}: must be in 1..{MAX_UAVS} (got {k})")
    if args.agents_per_process is not None and args.agents_per_process > 1 and args.realtime:
        raise ConfigError("--agents-per-process: lockstep only (agents sharing a process take "
                          "turns on its interpreter; a real-time run would be late)")
    from engine.shards import available_cores

    default = default_layout(n_uavs, available_cores(), args.realtime)
    given = [f for f, k in (("--agents-per-process", args.agents_per_process),
                            ("--vehicles-per-process", args.vehicles_per_process))
             if k is not None]
    rule = default.rule if not given else "flags" if len(given) == 2 \
        else f"{default.rule}; {given[0]} given"
    return Layout(
        default.agents_per_process if args.agents_per_process is None
        else args.agents_per_process,
        default.vehicles_per_process if args.vehicles_per_process is None
        else args.vehicles_per_process, rule)


def _foxglove(args: argparse.Namespace) -> tuple[str, int] | None:
    """The Foxglove server's address (port 0: any free one), or None."""
    if args.foxglove is None:
        return None
    if args.no_gcs:
        raise ConfigError("--foxglove: the stream is the ground station's; drop --no-gcs")
    from gcs.web import parse_http_address

    try:
        return parse_http_address("--foxglove", args.foxglove)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _http(args: argparse.Namespace) -> tuple[str, int] | None:
    """The map's address (port 0: any free one), or None."""
    if args.http is None or args.http.lower() == "none":
        return None
    if args.no_gcs:
        raise ConfigError("--http: the map is the ground station's; drop --no-gcs")
    from gcs.web import parse_http_address

    try:
        http = parse_http_address("--http", args.http)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if args.http == DEMO_HTTP and not port_free(http[1], socket.SOCK_STREAM):
        http = (http[0], 0)  # demo's default taken (another demo?): any free port
    return http


def _signing_key(path: Path | None) -> Path | None:
    """The key file the children read, checked now (a bad one: one line, exit 2)."""
    if path is None:
        return None
    try:
        load_key(path)
    except ConfigError as exc:
        raise ConfigError(f"--signing-key {exc}") from None
    return path.resolve()


def _check_keys(args: argparse.Namespace, cfg: UpConfig) -> UpConfig:
    """The mesh's credentials: --insecure-mesh, --keys DIR (checked against the run's
    processes) or up's own throw-away set; an external router needs the user's set."""
    from dataclasses import replace

    if args.insecure_mesh:
        if args.keys is not None:
            raise ConfigError("--keys: not with --insecure-mesh")
        return replace(cfg, insecure_mesh=True)
    if args.keys is None:
        if args.zenoh_connect:
            raise ConfigError("--zenoh-connect: the routers need the run's certificates: "
                              "make them with `formation-sitl keys SCENARIO --out DIR`, "
                              "start the routers with DIR/router.json5 and pass --keys DIR "
                              "(or --insecure-mesh)")
        _check_own_keys_dir(cfg.out / "keys")
        return cfg
    plain = [ep for ep in args.zenoh_connect if not ep.startswith("tls/")]
    if plain:
        raise ConfigError(f"--zenoh-connect {plain[0]}: the mesh is TLS (a tls/HOST:PORT "
                          "endpoint), or plain with --insecure-mesh")
    return _users_keys(args, cfg)


def _check_own_keys_dir(directory: Path) -> None:
    """up replaces OUT/keys with each run's set: never a link, nor a set of `keys`."""
    from wire.mesh_keys import MANIFEST

    if directory.is_symlink():
        raise ConfigError(f"--out: {directory} is a symbolic link; up writes each run's "
                          "certificates there (pass a set with --keys)")
    manifest = directory / MANIFEST
    if not manifest.is_file():
        return
    try:
        issued_by = json.loads(manifest.read_text()).get("issued_by")
    except (OSError, ValueError, AttributeError):
        issued_by = None  # not up's own, as far as can be told: kept
    if issued_by != "up":
        raise ConfigError(f"--out: {directory} holds a set of `formation-sitl keys`, which "
                          f"up would replace: pass it with --keys {directory}, or another --out")


def _users_keys(args: argparse.Namespace, cfg: UpConfig) -> UpConfig:
    """--keys DIR: for this formation, seen where its configs say, valid now, naming the
    routers' hosts, with a certificate for every process this host starts (in the layout
    it was issued for, unless a layout flag says otherwise)."""
    import datetime
    from dataclasses import replace

    from engine.up_plan import run_identities
    from wire.mesh_keys import read_keys

    where = f"--keys {args.keys}"
    try:
        keys = read_keys(args.keys.resolve())
    except ConfigError as exc:
        raise ConfigError(f"--keys: {exc}") from None
    if keys.formation_id != cfg.scenario.name:
        raise ConfigError(f"{where}: issued for formation {keys.formation_id!r}, "
                          f"not {cfg.scenario.name!r}")
    if keys.mount is not None and keys.mount != keys.directory:
        raise ConfigError(f"{where}: its configs name the files at {keys.mount} (issued "
                          f"with --mount, or moved): issue it again where it is used")
    if keys.not_after is not None and keys.not_after <= datetime.datetime.now(datetime.UTC):
        raise ConfigError(f"{where}: expired {keys.not_after:%Y-%m-%d %H:%M} UTC")
    for ep in args.zenoh_connect:
        host = ep.split("/", 1)[1].rsplit(":", 1)[0].strip("[]")
        if host not in keys.hosts:
            raise ConfigError(f"--zenoh-connect {ep}: the router's certificate names "
                              f"{', '.join(keys.hosts)}, not {host} (keys --host {host})")
    if keys.layout and args.agents_per_process is None and args.vehicles_per_process is None:
        cfg = replace(cfg, agents_per_process=keys.layout["agents_per_process"],
                      vehicles_per_process=keys.layout["vehicles_per_process"],
                      layout_rule="the key set's")
    wanted = [i for i in run_identities(cfg) if not (cfg.zenoh_connect and i.role == "router")]
    missing = keys.missing(wanted)
    if missing:
        raise ConfigError(f"{where}: no certificate for {', '.join(missing[:4])}"
                          f"{' ...' if len(missing) > 4 else ''} (issue them with "
                          "`formation-sitl keys` and the same layout flags)")
    return replace(cfg, keys_dir=keys.directory)


def _check_ports_free(cfg: UpConfig) -> None:
    busy = []
    if cfg.gcs and not port_free(cfg.gcs_port):
        busy.append(f"--gcs-port {cfg.gcs_port} (UDP)")
    if cfg.gcs and not port_free(cfg.relay_port):
        busy.append(f"--relay-port {cfg.relay_port} (UDP)")
    for vid in cfg.scenario.ids:
        if not port_free(api_port(vid, cfg.api_base_port)):
            busy.append(f"--api-base-port: UAV {vid}'s API port "
                        f"{api_port(vid, cfg.api_base_port)} (UDP)")
    if cfg.http is not None and cfg.http[1] and cfg.http[0] in ("127.0.0.1", "localhost") \
            and not port_free(cfg.http[1], socket.SOCK_STREAM):
        busy.append(f"--http {cfg.http[0]}:{cfg.http[1]} (TCP)")
    if cfg.foxglove is not None and cfg.foxglove[1] and cfg.foxglove[0] in (
            "127.0.0.1", "localhost") and not port_free(cfg.foxglove[1], socket.SOCK_STREAM):
        busy.append(f"--foxglove {cfg.foxglove[0]}:{cfg.foxglove[1]} (TCP)")
    if not cfg.zenoh_connect and not port_free(cfg.zenoh_port, socket.SOCK_STREAM):
        busy.append(f"--zenoh-port {cfg.zenoh_port} (TCP)")
    if busy:
        raise ConfigError("ports in use: " + ", ".join(busy))


def config_from_args(args: argparse.Namespace, argv: Sequence[str] = ()) -> UpConfig:
    """The run `args` asks for, every flag checked (bad input first, then whether the ports
    are free now); `argv`: the command line, for provenance.json."""
    args.scenario = resolve_scenario(args.scenario)
    scenario = load_scenario(args.scenario)
    _check_pace(args, scenario)
    _check_mesh(args, scenario)
    kills = _kills(args, scenario)
    _check_links(args, scenario.ids)
    layout = layout_from_flags(args, len(scenario.ids))
    http = _http(args)
    key = _signing_key(args.signing_key)
    out = args.out.resolve()  # the children run in the repository, not in this directory
    cfg = UpConfig(
        scenario_path=args.scenario.resolve(), scenario=scenario, out=out,
        speedup=args.speedup, loss=args.loss, latency_ms=args.latency_ms,
        blackouts=list(args.blackout), gcs=not args.no_gcs, gcs_port=args.gcs_port,
        relay_port=args.relay_port,
        api_base_port=args.api_base_port, zenoh_port=args.zenoh_port,
        zenoh_connect=list(args.zenoh_connect),
        kill_agent=kills, faults=_faults(args, scenario, kills), figures=not args.no_figures,
        extra_gcs_url=list(args.gcs_url), realtime=args.realtime, allow_late=args.allow_late,
        hang_grace_s=args.hang_grace_s, live=sys.stdout.isatty(), http=http,
        foxglove=_foxglove(args),
        agents_per_process=layout.agents_per_process,
        vehicles_per_process=layout.vehicles_per_process, layout_rule=layout.rule,
        signing_key=key, argv=list(argv),
    )
    cfg = _check_keys(args, cfg)
    problem = out_problem(out)
    if problem is not None:
        raise ConfigError(f"--out {args.out}: {problem}")
    _check_ports_free(cfg)
    return cfg


def _run(args: argparse.Namespace, prog: str, argv: list[str]) -> int:
    try:
        cfg = config_from_args(args, argv)
    except (ScenarioError, ConfigError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    if cfg.insecure_mesh:
        print(f"{prog}: WARNING: --insecure-mesh: the mesh is plain TCP without "
              "certificates or access control; anyone who reaches the router can forge "
              "plans, ticks and steps", file=sys.stderr)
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
