"""`formation-sitl keys`: the mesh's certificates for a scenario, for runs across hosts and
in compose (docs/WIRE.md, "Mesh security").

Writes a new certificate authority and, for every process `up` would start with the same
layout flags, a certificate, its private key and a zenoh config (mutual TLS with it; the
router's adds the access-control rules). Then, on each host::

    formation-sitl router --zenoh-config DIR/router.json5 --listen tls/0.0.0.0:7447
    formation-sitl up SCENARIO --keys DIR --zenoh-connect tls/ROUTER_HOST:7447

or each process by hand with `--zenoh-config DIR/NAME.json5`. The CA's private key is not
kept: to add a process, issue the whole set again.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from engine.up_plan import process_groups
from formation_core.errors import ConfigError, ScenarioError
from formation_core.scenario import load_scenario
from launcher import SCENARIO_HELP, OneLineParser, out_problem, resolve_scenario
from wire.keys import formation_id_problem
from wire.mesh_keys import identities, issue_keys
from wire.pki import DEFAULT_HOSTS

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="formation-sitl keys", description=__doc__.split("\n")[0])
    p.add_argument("scenario", type=Path, help=SCENARIO_HELP)
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="the key directory (files of an earlier set are replaced)")
    p.add_argument("--host", action="append", default=[], metavar="NAME|IP",
                   help="a name or address the router is reached at, repeatable (clients "
                        f"check it); always also {', '.join(DEFAULT_HOSTS)}")
    p.add_argument("--mount", type=Path, default=None, metavar="PATH",
                   help="where the processes will see DIR (e.g. /keys in containers; "
                        "default: DIR itself)")
    p.add_argument("--days", type=float, default=30.0,
                   help="validity of the CA and the certificates (default %(default)g)")
    p.add_argument("--agents-per-process", type=int, default=None, metavar="K",
                   help="as up's: the agent processes to issue for")
    p.add_argument("--vehicles-per-process", type=int, default=None, metavar="K",
                   help="as up's: the vehicle processes to issue for")
    p.add_argument("--realtime", action="store_true", help="as up's: its default layout")
    p.add_argument("--kill-agent", action="append", default=[], metavar="ID@SIM_S",
                   help="as up's: that agent gets a process (and a certificate) of its own")
    return p


def run(args: argparse.Namespace) -> str:
    """Issue the set `args` asks for; the line that says what was written."""
    from launcher.up import layout_from_flags, parse_kill

    scenario = load_scenario(resolve_scenario(args.scenario))
    problem = formation_id_problem(scenario.name)
    if problem is not None:
        raise ScenarioError(f"{args.scenario}: scenario.name: {problem}")
    if not (args.days > 0):
        raise ConfigError(f"--days: must be > 0 (got {args.days:g})")
    if args.mount is not None and not args.mount.is_absolute():
        raise ConfigError(f"--mount: must be an absolute path (got {args.mount})")
    hosts = list(dict.fromkeys([*DEFAULT_HOSTS, *args.host]))
    layout = layout_from_flags(args, len(scenario.ids))
    alone = [parse_kill(k)[0] for k in args.kill_agent]
    who = identities(process_groups(scenario.ids, layout.agents_per_process, alone),
                     process_groups(scenario.ids, layout.vehicles_per_process))
    problem = out_problem(args.out)
    if problem is not None:
        raise ConfigError(f"--out {args.out}: {problem}")
    try:
        issue_keys(args.out, scenario.name, who, hosts, args.mount, args.days,
                   layout={"agents_per_process": layout.agents_per_process,
                           "vehicles_per_process": layout.vehicles_per_process})
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    except OSError as exc:
        raise ConfigError(f"--out {args.out}: {exc.strerror or exc}") from None
    return (f"formation-sitl keys: {len(who)} certificates for formation {scenario.name!r} "
            f"in {args.out} (agents {layout.agents_per_process} a process, vehicles "
            f"{layout.vehicles_per_process}; router hosts {', '.join(hosts)}; "
            f"valid {args.days:g} days)")


def main(argv: Sequence[str]) -> int:
    args = build_parser().parse_args(list(argv))
    try:
        print(run(args))
    except (ScenarioError, ConfigError) as exc:
        print(f"formation-sitl keys: {exc}", file=sys.stderr)
        return 2
    return 0
