"""`formation-sitl agent`: one onboard agent (companion computer, compid 191), or K.

With ``--count K`` one process hosts agents id..id+K-1, each in its own thread with its own
MAVLink link (UDP ports as without --count, or ``--mavlink-url`` for the first, +1 per
agent), sharing the interpreter, numpy, numba's compiled solver and one zenoh session
(onboard.mesh_hub.MeshHub: each sample decoded once, handed to the agents that hear it).
Meant for lockstep runs: the threads share one interpreter lock, so their
solves take turns (a real-time run would see them as late).
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import signal
import sys
import threading
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import zenoh

from formation_core.errors import ConfigError, ScenarioError
from formation_core.scenario import load_scenario
from onboard.agent import AgentConfig, run_agent, warmup
from onboard.config import AgentOptions, agent_config, network_of
from onboard.mesh_hub import MeshHub
from wire.cli import OneLineParser, print_line, write_line
from wire.flags import parse_blackout
from wire.link import parse_url
from wire.ports import api_port
from wire.signing import load_key

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="formation-sitl agent", description=__doc__.split("\n")[0])
    p.add_argument("--id", type=int, default=None,
                   help="UAV id = the vehicle's sysid (required, but with --warmup)")
    p.add_argument("--count", type=int, default=1, metavar="K",
                   help="host agents id..id+K-1 in this process (default 1)")
    p.add_argument("--scenario", type=Path, required=True)
    p.add_argument("--mavlink-url", default=None,
                   help="link to the vehicle (default udpin:127.0.0.1:PORT, PORT = 14540+id-1 "
                        "for ids 1-10, 14600+id-11 from 11 on)")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--zenoh-config", type=Path, default=None, help="zenoh JSON5 config file")
    p.add_argument("--zenoh-mode", choices=("peer", "client"), default=None)
    p.add_argument("--formation-id", default=None, help="zenoh key chunk (default: scenario name)")
    p.add_argument("--latency-ms", type=float, default=None,
                   help="injected plan latency (overrides the scenario's [network])")
    p.add_argument("--loss", type=float, default=None, help="injected plan loss probability")
    p.add_argument("--blackout", action="append", default=[], metavar="ID:START:END[:PEER]")
    p.add_argument("--setpoint-hz", type=float, default=5.0)
    p.add_argument("--duration", type=float, default=None, help="stop after S simulated s")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--optimizer", choices=("rqpso", "qpso", "pso"), default=None)
    p.add_argument("--log-jsonl", type=Path, default=None, help="one JSON line per step")
    p.add_argument("--log-level", default="INFO", type=str.upper, choices=LOG_LEVELS,
                   help="(default %(default)s)")
    p.add_argument("--lockstep", action="store_true",
                   help="act on each control step only when the clock (formation-sitl clock) "
                        "has released it, and report each step to it (docs/SITL.md)")
    p.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                   help="MAVLink 2 signing key (the vehicle's): 32 bytes, 64 hex digits or a "
                        "passphrase; every frame to the vehicle is signed")
    p.add_argument("--check", action="store_true",
                   help="validate flags and scenario, then exit 0 without running")
    p.add_argument("--warmup", action="store_true",
                   help="compile the scenario's solver into numba's disk cache, print "
                        '{"ready": "warmup"} and exit 0 (up runs it once before the agents, '
                        "so they load the solver instead of compiling it N times at once)")
    return p


def _zenoh_error(exc: Exception) -> str:
    """zenoh's multi-line JSON5 error as one line: position and reason, no Rust source path."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    where = next((ln[4:] for ln in lines if ln.startswith("--> ")), None)
    reason = re.sub(r" at \S+\.rs:\d+\.?$", "", lines[-1] if lines else "cannot be read")
    reason = reason.removeprefix("= ")
    return f"line:col {where}: {reason}" if where else reason


def config_from_args(args: argparse.Namespace) -> AgentConfig:
    """The agent's configuration from its flags (onboard.config.agent_config; ConfigError,
    one line, for a bad flag)."""
    scenario = load_scenario(args.scenario)
    if args.id not in scenario.ids:
        raise ConfigError(f"--id: no vehicle {args.id} in {args.scenario}")
    try:  # the flags over the scenario's [network], range-checked once (merge_network)
        options = AgentOptions(
            mavlink_url=args.mavlink_url, lockstep=args.lockstep,
            formation_id=args.formation_id, latency_ms=args.latency_ms, loss=args.loss,
            blackouts=tuple(parse_blackout(b, scenario.ids) for b in args.blackout),
            zenoh_mode=args.zenoh_mode, zenoh_connect=tuple(args.zenoh_connect),
            zenoh_listen=tuple(args.zenoh_listen), zenoh_config=args.zenoh_config,
            setpoint_hz=args.setpoint_hz, duration_s=args.duration, seed=args.seed,
            optimizer=args.optimizer, log_jsonl=args.log_jsonl)
        network_of(scenario, options)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if not 0 < args.setpoint_hz <= 1000:
        raise ConfigError(f"--setpoint-hz: must be in (0, 1000] (got {args.setpoint_hz:g})")
    if args.duration is not None and not 0 < args.duration <= 1e6:
        raise ConfigError(f"--duration: must be in (0, 1e6] simulated s (got {args.duration:g})")
    if args.seed is not None and args.seed < 0:
        raise ConfigError(f"--seed: must be >= 0 (got {args.seed})")
    if args.mavlink_url is not None:
        try:
            parse_url(args.mavlink_url)
        except ConfigError as exc:
            raise ConfigError(f"--mavlink-url: {exc}") from None
    if args.zenoh_config is not None:
        try:
            zenoh.Config.from_file(str(args.zenoh_config))
        except zenoh.ZError as exc:
            raise ConfigError(f"--zenoh-config {args.zenoh_config}: {_zenoh_error(exc)}") from None
    if args.log_jsonl is not None:
        if args.log_jsonl.is_dir():
            raise ConfigError(f"--log-jsonl {args.log_jsonl}: is a directory")
        if not args.log_jsonl.resolve().parent.is_dir():
            raise ConfigError(f"--log-jsonl {args.log_jsonl}: no directory "
                              f"{args.log_jsonl.resolve().parent}")
    return agent_config(scenario, args.id, options)


def main(argv: Sequence[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(list(argv))
    if args.warmup:
        try:
            scenario = load_scenario(args.scenario)
        except (ScenarioError, ConfigError) as exc:
            print(f"formation-sitl agent: {exc}", file=sys.stderr)
            return 2
        warmup(scenario)
        print_line({"ready": "warmup", "optimizer": scenario.dmpc.optimizer})
        return 0
    if args.id is None:
        parser.error("the following arguments are required: --id")
    try:
        cfg = config_from_args(args)
    except (ScenarioError, ConfigError) as exc:
        print(f"formation-sitl agent: {exc}", file=sys.stderr)
        return 2
    try:
        cfgs = configs_for_count(args, cfg)
        key = load_key(args.signing_key) if args.signing_key is not None else None
    except ConfigError as exc:
        print(f"formation-sitl agent: {exc}", file=sys.stderr)
        return 2
    if args.check:
        return 0
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(threadName)s %(levelname)s %(message)s")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if len(cfgs) == 1:
        threading.current_thread().name = f"agent{cfg.uav_id}"
        try:
            return run_agent(cfg, stop, signing_key=key)
        except ConfigError as exc:
            print(f"formation-sitl agent: {exc}", file=sys.stderr)
            return 2
    code = run_agents(cfgs, stop, key)
    # Every session is closed and every agent thread joined: end here, without the
    # interpreter's teardown, during which zenoh's runtime threads can still drop Python
    # callbacks. A 50-UAV lockstep run lost a 5-agent process to that (SIGABRT, "FATAL:
    # exception not rethrown") after all five had finished, and `up` counted it a death.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def configs_for_count(args: argparse.Namespace, first: AgentConfig) -> list[AgentConfig]:
    """The configurations of agents id..id+K-1 (`--count K`): each its own link and log."""
    k = args.count
    if k < 1:
        raise ConfigError(f"--count: must be >= 1 (got {k})")
    if k == 1:
        return [first]
    ids = list(range(first.uav_id, first.uav_id + k))
    missing = [i for i in ids if i not in first.scenario.ids]
    if missing:
        raise ConfigError(f"--count: ids {ids[0]}..{ids[-1]}: no vehicle {missing[0]} in "
                          f"{args.scenario}")
    if args.log_jsonl is not None and "{id}" not in str(args.log_jsonl):
        raise ConfigError("--log-jsonl: with --count the path needs {id} (one log per agent)")
    out = []
    for n, vid in enumerate(ids):
        url = f"udpin:127.0.0.1:{api_port(vid)}"
        if args.mavlink_url is not None:
            u = parse_url(args.mavlink_url)
            url = f"{u.mode}:{u.host}:{u.port + n}"
        log = (Path(str(args.log_jsonl).replace("{id}", str(vid)))
               if args.log_jsonl is not None else None)
        out.append(replace(first, uav_id=vid, mavlink_url=url, log_jsonl=log,
                           mesh=replace(first.mesh, uav_id=vid)))
    return out


def run_agents(cfgs: list[AgentConfig], stop: threading.Event,
               signing_key: bytes | None = None) -> int:
    """Agents in threads of this process, on one zenoh session, until each ends (the
    scenario's end) or `stop`; the worst exit status. An agent that fails stops only itself,
    as a process would."""
    codes: dict[int, int] = {}
    try:
        hub = MeshHub(cfgs[0].mesh).open()
    except Exception as exc:  # zenoh's errors: bad endpoint, no router
        write_line(f"formation-sitl agent: zenoh: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    try:
        return _run_threads(cfgs, stop, hub, codes, signing_key)
    finally:
        hub.close()


def _run_threads(cfgs: list[AgentConfig], stop: threading.Event, hub: MeshHub,
                 codes: dict[int, int], signing_key: bytes | None) -> int:
    def one(cfg: AgentConfig) -> None:
        try:
            codes[cfg.uav_id] = run_agent(cfg, stop, hub, signing_key)
        except ConfigError as exc:
            write_line(f"formation-sitl agent {cfg.uav_id}: {exc}", file=sys.stderr)
            codes[cfg.uav_id] = 2
        except Exception as exc:  # one agent's crash, reported as its process's would be
            logging.getLogger(__name__).exception("agent %d failed", cfg.uav_id)
            write_line(f"formation-sitl agent {cfg.uav_id}: {exc}", file=sys.stderr)
            codes[cfg.uav_id] = 1

    threads = [threading.Thread(target=one, args=(c,), name=f"agent{c.uav_id}", daemon=True)
               for c in cfgs]
    for t in threads:
        t.start()
    while any(t.is_alive() for t in threads):  # joins that a signal can interrupt
        for t in threads:
            t.join(0.2)
    return max(codes.values(), default=1)
