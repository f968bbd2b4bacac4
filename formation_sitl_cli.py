"""`formation-sitl`: one thin command line over the packages' typed `main()` functions."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence

# subcommand -> (module, help). Each module has `main(argv: list[str]) -> int`.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "sim": ("launcher.sim", "the whole formation stepped deterministically in memory"),
    "check": ("launcher.check", "validate a scenario; show its UAVs, slots, ports, layout"),
    "mc": ("launcher.mc", "a Monte Carlo safety certificate: many perturbed sim runs"),
    "bench": ("launcher.bench", "solver benchmark on DMPC instances captured from a sim run"),
    "up": ("launcher.up", "the real SITL: zenoh, vehicles, agents and the ground station"),
    "demo": ("launcher.up", "`up` on the paper's scenario with sensible defaults"),
    "vehicle": ("vehicle_sim.cli", "one (or --count K) simulated MAVLink vehicle(s)"),
    "agent": ("onboard.cli", "one onboard agent (companion computer, compid 191)"),
    "keys": ("launcher.keys", "the mesh's certificates for runs across hosts and compose"),
    "router": ("onboard.router", "a zenoh router for the mesh (up starts one; one per host)"),
    "clock": ("clock.cli", "the lockstep clock authority (up starts it; compose runs it)"),
    "gcs": ("gcs.cli", "the ground station: live view, tlog, formation commands"),
    "plot": ("launcher.plot", "figures and a summary from a run directory or a tlog"),
}

USAGE = "usage: formation-sitl {" + ",".join(SUBCOMMANDS) + "} ...\n\n" + "\n".join(
    f"  {name:<8} {help_}" for name, (_, help_) in SUBCOMMANDS.items()
)


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] in ("-h", "--help"):
        print(USAGE)
        return 0
    if not args:  # a usage error: one line on stderr, as every subcommand's
        print(f"formation-sitl: a subcommand is required ({', '.join(SUBCOMMANDS)}); "
              "see formation-sitl --help", file=sys.stderr)
        return 2
    name, rest = args[0], args[1:]
    if name not in SUBCOMMANDS:
        print(f"formation-sitl: unknown subcommand {name!r} (choose from "
              f"{', '.join(SUBCOMMANDS)})", file=sys.stderr)
        return 2
    module = importlib.import_module(SUBCOMMANDS[name][0])
    if name == "demo":
        return int(module.demo_main(rest))
    return int(module.main(rest))


if __name__ == "__main__":
    sys.exit(main())
