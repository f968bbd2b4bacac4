"""The mesh across real links: network namespaces joined by veth pairs through a bridge.

Topology (names carry a random suffix so that parallel runs never clash; addresses are
10.200.0.0/24 inside the namespaces this test creates)::

    ns R: bridge br0 10.200.0.1, the zenoh router (python -m onboard.router)
      +-- veth vA <-> eth0 in ns A 10.200.0.2  meshprobe uav 1
      +-- veth vB <-> eth0 in ns B 10.200.0.3  meshprobe uav 2
      +-- veth vC <-> eth0 in ns C 10.200.0.4  meshprobe uav 3

Plans cross; then the router-side end of A's link goes down: B and C must see uav 1 leave
(its session's lease expires at the router), A must see B and C leave; after link up A comes
back and everybody sees the joins. Namespaces and processes are removed whatever happens.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field

import pytest
from mesh_support import LineReader, stop_process

pytestmark = pytest.mark.netns

LEASE_S = 2.0
ROUTER_EP = "tcp/10.200.0.1:7447"
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check,
                          timeout=10)


def _why_no_netns() -> str | None:
    if sys.platform != "linux":
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return "needs root to create network namespaces"
    if shutil.which("ip") is None:
        return "needs `ip` (iproute2)"
    name = f"fsq{uuid.uuid4().hex[:8]}"
    probe = _ip("netns", "add", name, check=False)
    if probe.returncode != 0:
        return f"`ip netns add` failed: {probe.stderr.strip()}"
    _ip("netns", "del", name, check=False)
    return None


@dataclass
class Lab:
    namespaces: list[str] = field(default_factory=list)
    procs: list[subprocess.Popen[str]] = field(default_factory=list)

    def ns(self, suffix: str) -> str:
        return f"{self.namespaces[0][:-1]}{suffix}"

    def spawn(self, ns: str, *args: str) -> LineReader:
        proc = subprocess.Popen(
            ["ip", "netns", "exec", ns, sys.executable, *args],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=REPO,
        )
        self.procs.append(proc)
        return LineReader(proc)


@pytest.fixture
def lab() -> Iterator[Lab]:
    reason = _why_no_netns()
    if reason is not None:
        pytest.skip(reason)
    tag = f"fs{uuid.uuid4().hex[:8]}"
    lab = Lab()
    try:
        for suffix in "rabc":
            name = f"{tag}{suffix}"
            _ip("netns", "add", name)
            lab.namespaces.append(name)
            _ip("-n", name, "link", "set", "lo", "up")
        r = lab.ns("r")
        _ip("-n", r, "link", "add", "br0", "type", "bridge")
        _ip("-n", r, "addr", "add", "10.200.0.1/24", "dev", "br0")
        _ip("-n", r, "link", "set", "br0", "up")
        for host, suffix in ((2, "a"), (3, "b"), (4, "c")):
            ns = lab.ns(suffix)
            port = f"v{suffix.upper()}"
            _ip("-n", r, "link", "add", port, "type", "veth", "peer", "name", "eth0",
                "netns", ns)
            _ip("-n", r, "link", "set", port, "master", "br0", "up")
            _ip("-n", ns, "addr", "add", f"10.200.0.{host}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
        yield lab
    finally:
        for proc in lab.procs:
            stop_process(proc)
        for name in lab.namespaces:
            _ip("netns", "del", name, check=False)


def test_plans_cross_namespaces_and_a_cut_link_is_a_leave_then_a_join(lab: Lab) -> None:
    router = lab.spawn(lab.ns("r"), "-m", "onboard.router", "--listen", ROUTER_EP,
                       "--lease-ms", str(LEASE_S * 1000))
    router.wait(lambda o: o.get("ready") == "router", 15.0, "router ready")
    probes = {}
    for uav, suffix in ((1, "a"), (2, "b"), (3, "c")):
        probes[uav] = lab.spawn(
            lab.ns(suffix), "-m", "onboard.meshprobe", "--formation", "netns", "--id",
            str(uav), "--connect", ROUTER_EP, "--rate-hz", "20", "--status-s", "0.2",
            "--lease-ms", str(LEASE_S * 1000),
        )

    def everyone(uav: int, what: str, after: dict[str, int] | None = None,
                 timeout_s: float = 20.0) -> dict[str, int]:
        """Wait until uav has plans from both others (newer than ``after``); their seqs."""
        others = {str(u) for u in probes if u != uav}
        floor = after or {}
        status = probes[uav].wait(
            lambda o: o["event"] == "status" and set(o["latest_seq"]) == others
            and all(o["latest_seq"][u] > floor.get(u, 0) for u in others),
            timeout_s, f"uav {uav}: {what}")
        assert status["members"] == sorted(int(u) for u in others)
        assert status["counters"]["dropped_malformed"] == 0
        return status["latest_seq"]

    before = {uav: everyone(uav, "plans from the others") for uav in probes}

    # cut uav 1's link at the bridge
    t_cut = time.monotonic()
    _ip("-n", lab.ns("r"), "link", "set", "vA", "down")
    seen = {}
    for uav, gone in ((2, 1), (3, 1), (1, 2)):
        e = probes[uav].wait(lambda o, g=gone: o["event"] == "leave" and o["uav"] == g,
                             LEASE_S + 4.0, f"uav {uav} to see {gone} leave")
        seen[(uav, gone)] = e["t"] - t_cut
        assert e["reason"] in ("liveliness", "timeout")
    print("\nleave after link down: " + ", ".join(
        f"{u} saw {g}: {dt * 1e3:.0f} ms" for (u, g), dt in seen.items()))
    assert all(dt < LEASE_S + 2.0 for dt in seen.values())

    t_up = time.monotonic()
    _ip("-n", lab.ns("r"), "link", "set", "vA", "up")
    back = {}
    for uav, who in ((2, 1), (3, 1), (1, 2), (1, 3)):
        e = probes[uav].wait(lambda o, w=who: o["event"] == "join" and o["uav"] == w,
                             20.0, f"uav {uav} to see {who} rejoin")
        back[(uav, who)] = e["t"] - t_up
    print("rejoin after link up: " + ", ".join(
        f"{u} saw {w}: {dt * 1e3:.0f} ms" for (u, w), dt in back.items()))
    # and plans flow again: newer plans than before the cut, both ways across the link
    for uav in (1, 2):
        everyone(uav, "plans again", after=before[uav], timeout_s=10.0)
