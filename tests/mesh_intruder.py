"""Two intruders on a running `up`'s router (tests/test_mesh_security.py runs this).

    python tests/mesh_intruder.py --endpoint tls/127.0.0.1:P --keys OUT/keys --formation F

1. One without a certificate tries TLS and plain TCP: it must not connect.
2. One holding UAV 2's agent certificate (OUT/keys/agent2.*) follows UAV 3's plans and, for
   each, puts a forgery that a receiver would take as UAV 3's next plan (seq + 1, moved 600 m
   north) on UAV 3's key (the router must deny it), the same forgery on UAV 2's own key (the
   router lets it through; the agents must drop it as a key mismatch), a tick on the clock's
   key and a liveliness token on UAV 3's (both denied).

Prints one JSON line when the keys exist and it is about to connect (``{"event":
"started"}``), and on SIGTERM ``{"event": "done", "no_cert": "refused" | "connected",
"heard": N, "forged": N}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import queue
import signal
import sys
import threading
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from wire.keys import alive_key, parse_uav_key, plan_key, tick_key  # noqa: E402
from wire.plan_codec import decode_plan, encode_plan  # noqa: E402
from wire.session import session_config  # noqa: E402

FORGED_NORTH_M = 600.0


def _emit(obj: dict) -> None:
    print(json.dumps(obj), flush=True)


def _no_cert(endpoint: str, ca: Path) -> str:
    """Connect with the run's CA (so the router's certificate checks out) but no certificate
    of its own, then over plain TCP: "refused" if neither connects."""
    host_port = endpoint.split("/", 1)[1]
    for ep, tls in ((endpoint, True), (f"tcp/{host_port}", False)):
        conf = session_config("client", connect=[ep], connect_timeout_ms=3000)
        if tls:
            conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ca)))
        try:
            zenoh.open(conf).close()
        except zenoh.ZError:
            continue
        return "connected"
    return "refused"


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--endpoint", required=True)
    p.add_argument("--keys", type=Path, required=True)
    p.add_argument("--formation", required=True)
    p.add_argument("--plain", action="store_true",
                   help="the forger connects over plain TCP without a certificate (an "
                        "--insecure-mesh run: the control that shows what the rules stop)")
    args = p.parse_args()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    conf_file = None if args.plain else args.keys / "agent2.json5"
    while conf_file is not None and not conf_file.is_file() and not stop.wait(0.05):
        pass
    _emit({"event": "started"})
    no_cert = "plain" if args.plain else _no_cert(args.endpoint, args.keys / "ca.pem")
    fid = args.formation
    session = zenoh.open(session_config("client", config_file=conf_file,
                                        connect=[args.endpoint]))
    todo: queue.Queue[tuple[str, bytes]] = queue.Queue()
    heard = forged = 0

    def on_plan(sample: zenoh.Sample) -> None:
        todo.put((str(sample.key_expr), sample.payload.to_bytes()))

    # remote only: its own puts on that key come back locally (a loop), the router denies
    # them to everyone else
    sub = session.declare_subscriber(plan_key(fid, 3, "*"), on_plan,
                                     allowed_origin=zenoh.Locality.REMOTE)
    token = session.liveliness().declare_token(alive_key(fid, 3))
    while not stop.is_set():
        try:
            key, data = todo.get(timeout=0.1)
        except queue.Empty:
            continue
        heard += 1
        plan = decode_plan(data)
        states = plan.states.copy()
        states[:, 0] += FORGED_NORTH_M
        fake = encode_plan(dataclasses.replace(plan, seq=plan.seq + 1, states=states))
        cell = parse_uav_key(key).cell  # type: ignore[union-attr]
        session.put(key, fake)  # UAV 3's key: the router denies it
        session.put(plan_key(fid, 2, cell), fake)  # its own key, naming UAV 3: dropped
        session.put(tick_key(fid), b"\x00" * 16)  # the clock's: denied
        forged += 1
    token.undeclare()
    sub.undeclare()
    session.close()
    _emit({"event": "done", "no_cert": no_cert, "heard": heard, "forged": forged})
    return 0


if __name__ == "__main__":
    sys.exit(main())
