"""The whole SITL across real links: vehicles + agents in network namespaces, one zenoh router.

Topology (names carry a random suffix so that parallel runs never clash; addresses are
10.201.0.0/24 inside the namespaces this test creates)::

    ns R: bridge br0 10.201.0.1, the zenoh router (python -m onboard.router)
      +-- veth vA <-> eth0 in ns A 10.201.0.2  vehicle 1 + agent 1
      +-- veth vB <-> eth0 in ns B 10.201.0.3  vehicle 2 + agent 2
      +-- veth vC <-> eth0 in ns C 10.201.0.4  vehicle 3 + agent 3

Each host namespace has its own loopback, so the vehicle <-> agent MAVLink link uses the
standard API port (14540) there: the namespaces are new, nothing else can hold it. All
vehicles get one --epoch, so the agents' simulated clocks agree.

The formation forms and plans cross (every agent hears the other two, members = {1, 2, 3});
then the router-side end of C's link goes down for ~10 simulated s: A and B must see UAV 3
leave (I6, members without 3; plan_timeout_s = 3 s), C must find itself alone; after link
up, A and B see it rejoin (I5, members with 3 again). No pair of UAVs comes closer than
d_safe_m at any control step (from the agents' own states in their jsonl logs). Processes
and namespaces (with their veths) are removed whatever happens.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import pytest

from formation_core.scenario import load_scenario

pytestmark = pytest.mark.netns

REPO = Path(__file__).resolve().parents[1]
ROUTER_IP = "10.201.0.1"
ROUTER_EP = f"tcp/{ROUTER_IP}:7447"
HOSTS = {1: ("a", "10.201.0.2"), 2: ("b", "10.201.0.3"), 3: ("c", "10.201.0.4")}
API_PORT = 14540  # per namespace: each host namespace has its own loopback
GCS_PORT = 14550  # nothing listens there; the vehicles' GCS sends are dropped in the ns
SPEEDUP = 4.0
DURATION_S = 70.0
D_SAFE_M = 400.0
CUT_AFTER_S = 20.0  # simulated: the formation has settled
CUT_FOR_S = 10.0  # simulated
PLAN_TIMEOUT_S = 3.0

T = TypeVar("T")

SCENARIO = f"""\
# 3 UAVs in a triangle on a straight northbound reference (test_sitl_netns)
[scenario]
name = "netns3"
duration_s = {DURATION_S}
dt_s = 1.0
seed = 7

[origin]
lat_deg = 47.397742
lon_deg = 8.545594
alt_m = 800.0

[limits]
v_min_mps = 90.0
v_max_mps = 220.0
dv_max_mps2 = 15.0
dheading_max_dps = 6.0
alpha_v = 2.0
alpha_heading = 2.0

[formation]
d_safe_m = {D_SAFE_M}
d_com_m = 4000.0
comm = "all_pairs"
slots = [
  {{ right_m = 0.0,    forward_m = 600.0 }},
  {{ right_m = 600.0,  forward_m = -300.0 }},
  {{ right_m = -600.0, forward_m = -300.0 }},
]

[reference]
east_m = 0.0
north_m = 0.0
heading_deg = 0.0
segments = [{{ until_s = {DURATION_S}, speed_mps = 150.0, turn_rate_dps = 0.0 }}]

[[vehicles]]
id = 1
east_m = -100.0
north_m = 450.0
speed_mps = 150.0
heading_deg = 0.0
[[vehicles]]
id = 2
east_m = 500.0
north_m = -250.0
speed_mps = 150.0
heading_deg = 0.0
[[vehicles]]
id = 3
east_m = -550.0
north_m = -400.0
speed_mps = 150.0
heading_deg = 0.0

[[events]]
t_s = 0.0
event = "form"

[fsm]
position_tolerance_m = 120.0
heading_tolerance_deg = 10.0
plan_timeout_s = {PLAN_TIMEOUT_S}
"""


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


def _wait(predicate: Callable[[], T], timeout_s: float, what: str) -> T:
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.05)


def _stop(proc: subprocess.Popen[bytes], timeout_s: float = 5.0) -> None:
    """SIGTERM, wait, then SIGKILL: the process is gone when this returns."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=timeout_s)


@dataclass
class Lab:
    tag: str
    logs: Path
    namespaces: list[str] = field(default_factory=list)
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)

    def ns(self, suffix: str) -> str:
        return f"{self.tag}{suffix}"

    def spawn(self, name: str, ns: str, *args: str) -> subprocess.Popen[bytes]:
        """`ip netns exec` execs the interpreter: the Popen is the process itself."""
        with (self.logs / f"{name}.log").open("wb") as log:
            proc = subprocess.Popen(
                ["ip", "netns", "exec", ns, sys.executable, *args],
                stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=REPO,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text(encoding="utf-8", errors="replace")

    def alive(self, name: str) -> bool:
        return self.procs[name].poll() is None


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[Lab]:
    reason = _why_no_netns()
    if reason is not None:
        pytest.skip(reason)
    lab = Lab(tag=f"fx{uuid.uuid4().hex[:8]}", logs=tmp_path / "logs")
    lab.logs.mkdir()
    try:
        for suffix in "rabc":
            name = lab.ns(suffix)
            _ip("netns", "add", name)
            lab.namespaces.append(name)
            _ip("-n", name, "link", "set", "lo", "up")
        r = lab.ns("r")
        _ip("-n", r, "link", "add", "br0", "type", "bridge")
        _ip("-n", r, "addr", "add", f"{ROUTER_IP}/24", "dev", "br0")
        _ip("-n", r, "link", "set", "br0", "up")
        for suffix, addr in HOSTS.values():
            ns = lab.ns(suffix)
            port = f"v{suffix.upper()}"
            _ip("-n", r, "link", "add", port, "type", "veth", "peer", "name", "eth0",
                "netns", ns)
            _ip("-n", r, "link", "set", port, "master", "br0", "up")
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
        yield lab
    finally:
        for proc in lab.procs.values():
            _stop(proc)
        for name in lab.namespaces:  # deleting a namespace deletes its veth ends too
            _ip("netns", "del", name, check=False)
        left = set(_ip("netns", "list").stdout.split()) & set(lab.namespaces)
        assert not left, f"namespaces left behind: {left}"


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    rows = []
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return rows
    for line in text.splitlines():
        if line.endswith("}"):  # a line being written is skipped until complete
            rows.append(json.loads(line))
    return rows


def _events(row: dict[str, Any]) -> set[int]:
    return {int(e) for _f, _t, e in row["steps"]}


def test_sitl_across_namespaces_leave_and_rejoin_on_a_cut_link(lab: Lab, tmp_path: Path) -> None:
    scen_path = tmp_path / "netns3.toml"
    scen_path.write_text(SCENARIO, encoding="utf-8")
    scenario = load_scenario(scen_path)
    assert scenario.fsm.plan_timeout_s == PLAN_TIMEOUT_S
    assert scenario.formation.d_safe_m == D_SAFE_M
    # compile (or load from numba's cache) the solver here so the agents start fast
    from onboard.agent import warmup

    warmup(scenario)

    lab.spawn("router", lab.ns("r"), "-m", "onboard.router", "--listen", ROUTER_EP)
    _wait(lambda: '"ready": "router"' in lab.log("router") or not lab.alive("router"), 20.0,
          "router ready")
    assert lab.alive("router"), lab.log("router")

    jsonl = {uid: tmp_path / f"agent{uid}.jsonl" for uid in HOSTS}
    for uid, (suffix, _addr) in HOSTS.items():
        lab.spawn(f"agent{uid}", lab.ns(suffix), "-m", "formation_sitl_cli", "agent",
                  "--id", str(uid), "--scenario", str(scen_path),
                  "--mavlink-url", f"udpin:127.0.0.1:{API_PORT}",
                  "--zenoh-connect", ROUTER_EP, "--zenoh-mode", "client",
                  "--duration", f"{DURATION_S:g}", "--log-jsonl", str(jsonl[uid]))
    for uid in HOSTS:
        name = f"agent{uid}"
        _wait(lambda n=name: "mesh open" in lab.log(n) or not lab.alive(n), 60.0,
              f"{name}: mesh open")
        assert lab.alive(name), lab.log(name)

    epoch = time.time() + 2.0

    def sim_now() -> float:
        return (time.time() - epoch) * SPEEDUP

    for uid, (suffix, _addr) in HOSTS.items():
        lab.spawn(f"vehicle{uid}", lab.ns(suffix), "-m", "formation_sitl_cli", "vehicle",
                  "--id", str(uid), "--scenario", str(scen_path),
                  "--gcs-url", f"udpout:127.0.0.1:{GCS_PORT}",
                  "--api-url", f"udpout:127.0.0.1:{API_PORT}",
                  "--speedup", f"{SPEEDUP:g}", "--duration", f"{DURATION_S:g}",
                  "--epoch", f"{epoch:.6f}")

    everyone = [1, 2, 3]

    def check_alive() -> None:
        dead = [n for n in lab.procs if not lab.alive(n)]
        assert not dead, f"died early: {dead}: " + " | ".join(lab.log(n)[-500:] for n in dead)

    # The agents' jsonl is block-buffered (it shows up in ~8 KB chunks), so the run is
    # steered by the shared simulated clock (the vehicles' epoch) and the logs are read after.
    _wait(lambda: check_alive() or sim_now() >= CUT_AFTER_S, 2.0 + CUT_AFTER_S / SPEEDUP + 10.0,
          f"simulated t = {CUT_AFTER_S:g} s")
    # cut UAV 3's link at the bridge
    t_cut = sim_now()
    _ip("-n", lab.ns("r"), "link", "set", "vC", "down")
    _wait(lambda: check_alive() or sim_now() >= t_cut + CUT_FOR_S, CUT_FOR_S / SPEEDUP + 5.0,
          "the end of the cut")
    t_up = sim_now()
    _ip("-n", lab.ns("r"), "link", "set", "vC", "up")
    # the run ends by itself at the scenario's end: every process exits 0
    for name, proc in lab.procs.items():
        if name != "router":
            left = (DURATION_S - sim_now()) / SPEEDUP + 30.0
            assert proc.wait(timeout=max(left, 5.0)) == 0, f"{name}: {lab.log(name)[-2000:]}"

    rows = {uid: _read_jsonl(jsonl[uid]) for uid in HOSTS}
    for uid, r in rows.items():
        assert r, f"agent {uid}: empty jsonl"
        assert r[-1]["t_s"] >= DURATION_S - 3.0, f"agent {uid} stopped at {r[-1]['t_s']}"

    # before the cut: plans crossed and the formation had everyone
    for uid, r in rows.items():
        pre = [x for x in r if CUT_AFTER_S - 10.0 <= x["t_s"] < t_cut - 1.0]
        assert pre, f"agent {uid}: no steps before the cut"
        assert all(x["members"] == everyone for x in pre), f"agent {uid}: {pre}"
        assert all(set(everyone) - {uid} <= set(x["heard"]) for x in pre), f"agent {uid}"

    # during the cut: A and B see 3 leave (I6, members without 3); C finds itself alone
    leave_s, rejoin_s = {}, {}
    for uid in (1, 2):
        during = [x for x in rows[uid] if t_cut <= x["t_s"] < t_up + 1.0]
        gone = next((x for x in during if 6 in _events(x) and 3 not in x["members"]), None)
        assert gone is not None, f"agent {uid} never saw UAV 3 leave: {during}"
        assert gone["members"] == [1, 2]
        leave_s[uid] = gone["t_s"] - t_cut
        # it stays out until the link is back
        after_leave = [x for x in during if gone["t_s"] <= x["t_s"] < t_up]
        assert all(3 not in x["members"] for x in after_leave), after_leave
        assert all(3 not in x["heard"] for x in after_leave), after_leave
        # and comes back: I5, members with 3 again, its plans heard
        back = next((x for x in rows[uid] if x["t_s"] >= t_up and 5 in _events(x)
                     and x["members"] == everyone), None)
        assert back is not None, f"agent {uid} never saw UAV 3 rejoin"
        rejoin_s[uid] = back["t_s"] - t_up
        tail = [x for x in rows[uid] if x["t_s"] >= back["t_s"] + 2.0]
        assert tail and all(x["members"] == everyone for x in tail), f"agent {uid}: {tail}"
    during_c = [x for x in rows[3] if t_cut <= x["t_s"] < t_up]
    alone = next((x for x in during_c if 6 in _events(x) and x["members"] == [3]), None)
    assert alone is not None, f"agent 3 never found itself alone: {during_c}"
    leave_s[3] = alone["t_s"] - t_cut
    back_c = next((x for x in rows[3] if x["t_s"] >= t_up and 5 in _events(x)
                   and x["members"] == everyone), None)
    assert back_c is not None, "agent 3 never saw the others again"
    rejoin_s[3] = back_c["t_s"] - t_up
    print(f"\ncut at t={t_cut:.1f} s, up at t={t_up:.1f} s (simulated, speedup {SPEEDUP:g})")
    print("leave seen after (sim s): " + ", ".join(f"{u}: {s:.1f}" for u, s in leave_s.items()))
    print("rejoin seen after (sim s): " + ", ".join(f"{u}: {s:.1f}" for u, s in rejoin_s.items()))
    # plan_timeout_s decides the leave: no sooner, and not much later
    assert all(PLAN_TIMEOUT_S - 1.0 <= s <= PLAN_TIMEOUT_S + 4.0 for s in leave_s.values())

    # no separation violation: the agents' own states at the same control step
    by_t = [{x["t_s"]: x["state"] for x in rows[uid]} for uid in HOSTS]
    common = sorted(set(by_t[0]) & set(by_t[1]) & set(by_t[2]))
    assert len(common) >= 0.8 * DURATION_S, f"only {len(common)} common steps"
    d_min, at = math.inf, None
    for t in common:
        for i in range(3):
            for j in range(i + 1, 3):
                a, b = by_t[i][t], by_t[j][t]
                d = math.hypot(a[0] - b[0], a[1] - b[1])
                if d < d_min:
                    d_min, at = d, (t, i + 1, j + 1)
    print(f"closest pair: {d_min:.0f} m (t, uav, uav) = {at}; d_safe {D_SAFE_M:g} m")
    assert d_min >= D_SAFE_M, f"separation {d_min:.0f} m < d_safe at {at}"
