"""`formation-sitl agent`: one onboard agent (companion computer, compid 191)."""

from __future__ import annotations

import argparse
import json
import logging
import re
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

import zenoh

from formation_core.errors import ConfigError, ScenarioError
from formation_core.radio import merge_network
from formation_core.scenario import load_scenario
from onboard.agent import AgentConfig, run_agent, warmup
from onboard.mesh import MeshConfig
from wire.cli import OneLineParser
from wire.flags import parse_blackout
from wire.link import parse_url
from wire.ports import api_port

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="formation-sitl agent", description=__doc__.split("\n")[0])
    p.add_argument("--id", type=int, default=None,
                   help="UAV id = the vehicle's sysid (required, but with --warmup)")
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
    scenario = load_scenario(args.scenario)
    if args.id not in scenario.ids:
        raise ConfigError(f"--id: no vehicle {args.id} in {args.scenario}")
    try:  # the flags over the scenario's [network], range-checked once (merge_network)
        net = merge_network(scenario.network, latency_ms=args.latency_ms, loss=args.loss,
                            blackouts=[parse_blackout(b, scenario.ids) for b in args.blackout],
                            known_ids=scenario.ids)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    latency_ms, loss = net.latency_ms, net.loss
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
    blackouts = net.blackouts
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
    mesh = MeshConfig(
        formation_id=args.formation_id or scenario.name,
        uav_id=args.id,
        mode=args.zenoh_mode,
        connect=tuple(args.zenoh_connect),
        listen=tuple(args.zenoh_listen),
        config_file=args.zenoh_config,
        plan_timeout_s=scenario.fsm.plan_timeout_s,
        lockstep=args.lockstep,
    )
    return AgentConfig(
        uav_id=args.id, scenario=scenario,
        mavlink_url=args.mavlink_url or f"udpin:127.0.0.1:{api_port(args.id)}",
        mesh=mesh, latency_s=latency_ms / 1000.0, loss=loss, blackouts=blackouts,
        setpoint_hz=args.setpoint_hz, duration_s=args.duration, seed=args.seed,
        optimizer=args.optimizer, log_jsonl=args.log_jsonl, lockstep=args.lockstep,
    )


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
        print(json.dumps({"ready": "warmup", "optimizer": scenario.dmpc.optimizer}), flush=True)
        return 0
    if args.id is None:
        parser.error("the following arguments are required: --id")
    try:
        cfg = config_from_args(args)
    except (ScenarioError, ConfigError) as exc:
        print(f"formation-sitl agent: {exc}", file=sys.stderr)
        return 2
    if args.check:
        return 0
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format=f"%(asctime)s agent{args.id} %(levelname)s %(message)s")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        return run_agent(cfg, stop)
    except ConfigError as exc:
        print(f"formation-sitl agent: {exc}", file=sys.stderr)
        return 2
