"""Plan publish -> receive latency through an EmbeddedRouter on loopback.

N agent processes (default 5) each publish a plan at R Hz and receive the others'; every
received plan gives one latency sample, ``rx - t0_s``, where the publisher sets t0_s to
``time.monotonic()`` just before encoding and publishing (CLOCK_MONOTONIC is shared by the
processes of one machine) and rx is the monotonic time at which the receiver's zenoh
callback got the sample, before decoding (the Mesh then decodes, checks and queues it for the
next poll; the agent's poll period comes on top). ``samples`` counts every plan received,
``expected`` = published x (N - 1); p50/p99/max leave out each publisher's first plan (route
and buffer set-up), whose worst case is printed as ``1st max``.

Baseline, measured in the same run: the same processes with a bare zenoh publisher (default
QoS: priority Data, batching on) and a bare callback subscriber, same payload bytes.

Each process opens its session, waits until it sees the N - 1 others, says so on stdout and
waits for the common start time on stdin, so slow start-up never eats into the measurement.

    /work/venv/bin/python benchmarks/bench_mesh.py [--n 5] [--rates 1,10,50] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable
from importlib.metadata import version
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from formation_core.plan import FormationView, Plan
from onboard.mesh import Mesh, MeshConfig
from onboard.router import EmbeddedRouter
from wire.cells import ORIGIN
from wire.keys import ANY, alive_key, all_plans_key, plan_key
from wire.plan_codec import decode_plan, encode_plan
from wire.session import session_config, undeclare_all

ROOT = Path(__file__).resolve().parent.parent
READY_TIMEOUT_S = 60.0
START_DELAY_S = 0.3
DRAIN_S = 0.5


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _plan(uav: int, seq: int, n: int) -> Plan:
    state0 = np.array([100.0 * uav, 0.0, 150.0, 1.5])
    states = np.tile(state0, (8, 1))
    view = FormationView(state=3, epoch=seq, author=uav, members=frozenset(range(1, n + 1)),
                         slots=tuple((v, v - 1) for v in range(1, n + 1)))
    return Plan(uav, seq, time.monotonic(), 1.0, state0, states, view)


# --------------------------------------------------------------------------- worker


def _handshake(sees_all: Callable[[], bool]) -> tuple[bool, float]:
    """Wait until this process sees every other one, report, read the start time."""
    deadline = time.monotonic() + READY_TIMEOUT_S
    while not sees_all() and time.monotonic() < deadline:
        time.sleep(0.01)
    ready = sees_all()
    print(json.dumps({"ready": ready}), flush=True)
    return ready, float(sys.stdin.readline())


def _publish_loop(args: argparse.Namespace, start_at: float, put: Callable[[int], None],
                  idle: Callable[[], None]) -> int:
    period = 1.0 / args.rate
    next_pub = start_at + period * (args.id - 1) / args.n  # spread the phases
    end = start_at + args.duration
    published = 0
    while True:
        now = time.monotonic()
        if now >= end + DRAIN_S:
            return published
        if next_pub <= now < end:
            published += 1
            put(published)
            next_pub += period
        idle()
        wake = next_pub if next_pub < end else end + DRAIN_S
        time.sleep(max(0.0, wake - time.monotonic()))


class _TimedMesh(Mesh):
    """A Mesh that records, for every plan its zenoh callback accepts, (seq, rx - t0_s)."""

    def __init__(self, config: MeshConfig) -> None:
        super().__init__(config)
        self.samples: list[tuple[int, float]] = []

    def handle_plan_bytes(self, key: str, data: bytes | None,
                          decode: Any = None) -> Plan | None:
        rx = time.monotonic()  # where the baseline takes it too: before decoding
        plan = super().handle_plan_bytes(key, data, decode)
        if plan is not None:
            self.samples.append((plan.seq, rx - plan.t0_s))
        return plan


def _worker_mesh(args: argparse.Namespace) -> dict:
    others = set(range(1, args.n + 1)) - {args.id}
    cfg = MeshConfig(args.fid, args.id, mode="client", connect=(args.endpoint,))
    with _TimedMesh(cfg) as mesh:
        ready, start_at = _handshake(
            lambda: mesh.poll(time.monotonic(), (0.0, 0.0)).members >= others)
        published = _publish_loop(
            args, start_at,
            put=lambda seq: mesh.publish(_plan(args.id, seq, args.n)),
            idle=lambda: mesh.poll(time.monotonic(), (0.0, 0.0)),  # an agent drains its inbox
        )
        samples = list(mesh.samples)
        counters = mesh.counters
    dropped = {k: v for k, v in counters.items() if k.startswith("dropped_") and v}
    return {"ready": ready, "published": published, "samples": samples, "dropped": dropped}


def _worker_raw(args: argparse.Namespace) -> dict:
    # zenoh's defaults but for the client of the router (no lease, no deeper plan queue)
    conf = session_config("client", connect=[args.endpoint], plan_queue=False)
    samples: list[tuple[int, float]] = []
    lock = threading.Lock()
    present: set[str] = set()

    def on_sample(sample: zenoh.Sample) -> None:
        rx = time.monotonic()
        plan = decode_plan(sample.payload.to_bytes())
        with lock:
            samples.append((plan.seq, rx - plan.t0_s))

    def on_alive(sample: zenoh.Sample) -> None:
        with lock:
            if sample.kind == zenoh.SampleKind.PUT:
                present.add(str(sample.key_expr))

    def sees_all() -> bool:
        with lock:
            return len(present - {alive_key(args.fid, args.id)}) >= args.n - 1

    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(all_plans_key(args.fid), on_sample,
                                         allowed_origin=zenoh.Locality.REMOTE)
        live = session.liveliness().declare_subscriber(alive_key(args.fid, ANY),
                                                       on_alive, history=True)
        pub = session.declare_publisher(plan_key(args.fid, args.id, ORIGIN))
        token = session.liveliness().declare_token(alive_key(args.fid, args.id))
        ready, start_at = _handshake(sees_all)
        published = _publish_loop(
            args, start_at,
            put=lambda seq: pub.put(encode_plan(_plan(args.id, seq, args.n))),
            idle=lambda: None,
        )
        undeclare_all((token, pub, live, sub))
        with lock:
            got = list(samples)
    return {"ready": ready, "published": published, "samples": got}


# --------------------------------------------------------------------------- driver


def _run(variant: str, endpoint: str, n: int, rate: float, duration: float) -> dict:
    fid = f"bench-{uuid.uuid4().hex[:8]}"
    procs = [
        subprocess.Popen(
            [sys.executable, __file__, "--worker", variant, "--id", str(i), "--n", str(n),
             "--endpoint", endpoint, "--fid", fid, "--rate", str(rate),
             "--duration", str(duration)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT,
        )
        for i in range(1, n + 1)
    ]
    results = []
    try:
        ready = all([json.loads(p.stdout.readline())["ready"] for p in procs])  # type: ignore[union-attr]
        start_at = time.monotonic() + START_DELAY_S
        for p in procs:
            p.stdin.write(f"{start_at!r}\n")  # type: ignore[union-attr]
            p.stdin.flush()  # type: ignore[union-attr]
        for p in procs:
            out, _ = p.communicate(timeout=duration + 30)
            results.append(json.loads(out.strip().splitlines()[-1]))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    pairs = [(seq, x) for r in results for seq, x in r["samples"]]
    lat = np.array([x for seq, x in pairs if seq > 1]) * 1e3
    first = [x * 1e3 for seq, x in pairs if seq == 1]
    published = sum(r["published"] for r in results)
    dropped: dict[str, int] = {}
    for r in results:
        for k, v in r.get("dropped", {}).items():
            dropped[k] = dropped.get(k, 0) + v
    nan = float("nan")
    return {
        "variant": variant, "rate": rate, "samples": len(pairs),
        "expected": published * (n - 1), "ready": ready,
        "p50_ms": float(np.percentile(lat, 50)) if lat.size else nan,
        "p99_ms": float(np.percentile(lat, 99)) if lat.size else nan,
        "max_ms": float(lat.max()) if lat.size else nan,
        "first_max_ms": max(first) if first else nan,
        "dropped": dropped,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--n", type=int, default=5)
    parser.add_argument("--rates", default="1,10,50")
    parser.add_argument("--quick", action="store_true", help="short runs (smoke test)")
    parser.add_argument("--worker", choices=("mesh", "raw"))
    parser.add_argument("--id", type=int)
    parser.add_argument("--endpoint")
    parser.add_argument("--fid")
    parser.add_argument("--rate", type=float)
    parser.add_argument("--duration", type=float)
    args = parser.parse_args(argv)
    if args.worker:
        fn = _worker_mesh if args.worker == "mesh" else _worker_raw
        print(json.dumps(fn(args)), flush=True)
        return 0

    rates = [float(r) for r in args.rates.split(",")]
    endpoint = _free_endpoint()
    print(f"bench_mesh: {args.n} agent processes, loopback router {endpoint}, "
          f"eclipse-zenoh {version('eclipse-zenoh')}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f} at start")
    print(f"{'variant':<22}{'rate Hz':>8}{'samples':>9}{'expected':>9}"
          f"{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}{'1st max':>9}")
    with EmbeddedRouter([endpoint]):
        for rate in rates:
            duration = 2.0 if args.quick else max(4.0, min(12.0, 200.0 / (rate * args.n)))
            for variant, label in (("raw", "baseline: bare zenoh"), ("mesh", "Mesh (plan QoS)")):
                r = _run(variant, endpoint, args.n, rate, duration)
                flag = "" if r["ready"] else "  (a process did not see all others)"
                if r["dropped"]:
                    flag += f"  mesh drops {r['dropped']}"
                print(f"{label:<22}{rate:>8g}{r['samples']:>9}{r['expected']:>9}"
                      f"{r['p50_ms']:>9.3f}{r['p99_ms']:>9.3f}{r['max_ms']:>9.3f}"
                      f"{r['first_max_ms']:>9.3f}{flag}", flush=True)
    print(f"load average {os.getloadavg()[0]:.2f} at end (a loaded machine shows in p99)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
