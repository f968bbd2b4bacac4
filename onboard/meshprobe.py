"""A mesh endpoint without a controller, for tests and for looking at a live mesh.

    python -m onboard.meshprobe --formation F --id 3 --connect tcp/127.0.0.1:7447
        [--zenoh-config KEYS/agent3.json5]   (a mesh with mutual TLS: its certificate)

Publishes a plan at ``--rate-hz`` (simulated time = ``time.monotonic()``, which every process
on one machine shares, network namespaces included) from a fixed position, polls its
:class:`~onboard.mesh.Mesh` at the same rate and prints one JSON object per line on stdout:
``{"event": "ready", ...}`` once open, ``{"event": "join" | "leave", "uav": ..,
"reason": .., "t": ..}`` for every mesh event, and ``{"event": "status", "members": [...],
"latest_seq": {uav: seq}, "counters": {...}}`` every ``--status-s``. SIGTERM/SIGINT close
the mesh and exit 0.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from collections.abc import Sequence
from types import FrameType

import numpy as np
import zenoh

from formation_core.errors import ConfigError
from formation_core.plan import FormationView, Plan
from onboard.mesh import Mesh, MeshConfig
from wire.cli import print_line

__all__ = ["main"]


def _emit(obj: dict) -> None:
    print_line(obj, compact=True)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m onboard.meshprobe")
    parser.add_argument("--formation", required=True)
    parser.add_argument("--id", type=int, required=True)
    parser.add_argument("--mode", choices=("peer", "client"), default="client")
    parser.add_argument("--connect", action="append", default=[])
    parser.add_argument("--listen", action="append", default=[])
    parser.add_argument("--lease-ms", type=float, default=None)
    parser.add_argument("--zenoh-config", default=None,
                        help="zenoh JSON5 file, e.g. an agent's of `formation-sitl keys` to "
                             "join a mesh with mutual TLS")
    parser.add_argument("--plan-timeout-s", type=float, default=3.0)
    parser.add_argument("--rate-hz", type=float, default=10.0)
    parser.add_argument("--status-s", type=float, default=0.5)
    parser.add_argument("--north-m", type=float, default=0.0)
    parser.add_argument("--east-m", type=float, default=0.0)
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        cfg = MeshConfig(
            formation_id=args.formation, uav_id=args.id, mode=args.mode,
            connect=tuple(args.connect), listen=tuple(args.listen),
            lease_s=None if args.lease_ms is None else args.lease_ms / 1000.0,
            plan_timeout_s=args.plan_timeout_s, config_file=args.zenoh_config,
        )
    except ConfigError as exc:
        print(f"meshprobe: {exc}", file=sys.stderr)
        return 2
    if not args.rate_hz > 0:
        print("meshprobe: --rate-hz: must be > 0", file=sys.stderr)
        return 2

    stop = threading.Event()

    def on_signal(_signum: int, _frame: FrameType | None) -> None:
        stop.set()

    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, on_signal)

    pos = (args.north_m, args.east_m)
    state0 = np.array([args.north_m, args.east_m, 0.0, 0.0])
    period = 1.0 / args.rate_hz
    mesh = Mesh(cfg)
    try:
        mesh.open()
    except zenoh.ZError as exc:
        print(f"meshprobe: cannot open the mesh: {exc}", file=sys.stderr)
        return 1
    with mesh:
        _emit({"event": "ready", "uav": args.id, "t": time.monotonic()})
        seq = 0
        next_status = 0.0
        while not stop.is_set():
            t = time.monotonic()
            seq += 1
            mesh.publish(Plan(args.id, seq, t, period, state0, np.tile(state0, (2, 1)),
                              FormationView(members=frozenset({args.id}))))
            inbox = mesh.poll(t, pos)
            for e in inbox.events:
                _emit({"event": e.kind, "uav": e.uav_id, "reason": e.reason, "t": t})
            if t >= next_status:
                next_status = t + args.status_s
                _emit({"event": "status", "uav": args.id, "t": t,
                       "members": sorted(inbox.members),
                       "latest_seq": {str(u): r.plan.seq for u, r in inbox.plans.items()},
                       "counters": mesh.counters})
            stop.wait(max(0.0, period - (time.monotonic() - t)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
