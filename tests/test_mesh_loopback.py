"""Meshes on loopback through an EmbeddedRouter: plans, bad payloads, liveliness, radio.

Multicast scouting is off everywhere; the router listens on a port picked at test time.
Each test uses its own formation id, so the module can share one router.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator

import pytest
import zenoh
from mesh_support import (
    LineReader,
    free_tcp_endpoint,
    make_plan,
    stop_process,
    unique_formation,
    wait_for,
)

from formation_core.radio import RadioModel
from onboard.mesh import Mesh, MeshConfig
from onboard.mesh_inbox import MeshInbox
from onboard.router import EmbeddedRouter
from wire.keys import plan_key
from wire.plan_codec import encode_plan

LEASE_S = 2.0
HERE = (0.0, 0.0)


@pytest.fixture(scope="module")
def router_endpoint() -> Iterator[str]:
    last: Exception | None = None
    for _ in range(5):  # the port was free a moment ago; another test may have taken it
        endpoint = free_tcp_endpoint()
        router = EmbeddedRouter([endpoint], lease_s=LEASE_S)
        try:
            router.open()
        except zenoh.ZError as exc:
            last = exc
            continue
        try:
            yield endpoint
        finally:
            router.close()
        return
    raise RuntimeError(f"no router could listen: {last}")


MeshFactory = Callable[..., Mesh]


@pytest.fixture
def meshes(router_endpoint: str) -> Iterator[MeshFactory]:
    """Open meshes of one fresh formation; every one is closed at teardown."""
    fid = unique_formation()
    opened: list[Mesh] = []

    def open_mesh(uav: int, radio: RadioModel | None = None, **kw: object) -> Mesh:
        kw.setdefault("mode", "client")
        kw.setdefault("connect", (router_endpoint,))
        m = Mesh(MeshConfig(fid, uav, lease_s=LEASE_S, **kw), radio)  # type: ignore[arg-type]
        opened.append(m)
        return m.open()

    open_mesh.formation_id = fid  # type: ignore[attr-defined]
    try:
        yield open_mesh
    finally:
        for m in opened:
            m.close()


@pytest.fixture
def raw_session(router_endpoint: str) -> Iterator[zenoh.Session]:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", f'["{router_endpoint}"]')
    with zenoh.open(conf) as session:
        yield session


def poll_until(m: Mesh, t_s: float, ok: Callable[[MeshInbox], bool], timeout_s: float = 5.0,
               what: str = "") -> list[MeshInbox]:
    """Poll (at fixed simulated time) until ok(inbox); returns every inbox seen."""
    seen: list[MeshInbox] = []

    def step() -> bool:
        seen.append(m.poll(t_s, HERE))
        return ok(seen[-1])

    wait_for(step, timeout_s, what)
    return seen


def wait_members(m: Mesh, uavs: set[int], t_s: float = 0.0) -> None:
    poll_until(m, t_s, lambda ib: ib.members == uavs, what=f"members {uavs} at {m.config.uav_id}")


# --------------------------------------------------------------------------- exchange


def test_three_meshes_exchange_plans_client_and_peer(meshes: MeshFactory) -> None:
    a = meshes(1)
    b = meshes(2)
    c = meshes(3, mode="peer", listen=("tcp/127.0.0.1:0",))  # a peer behind the same router
    group = {1: a, 2: b, 3: c}
    for uav, m in group.items():
        wait_members(m, set(group) - {uav})
    sent = {uav: make_plan(uav, 1, 0.0, north_m=10.0 * uav) for uav in group}
    for uav, m in group.items():
        m.publish(sent[uav])
    for uav, m in group.items():
        others = set(group) - {uav}
        inbox = poll_until(m, 0.0, lambda ib, o=others: set(ib.plans) == o)[-1]
        for o in others:
            got = inbox.plans[o].plan
            assert got.seq == 1 and got.view == sent[o].view
            assert got.states.tobytes() == sent[o].states.tobytes()
            assert got.state0.tobytes() == sent[o].state0.tobytes()
        assert m.counters["delivered"] == 2 and m.counters["dropped_malformed"] == 0


def test_bad_payloads_are_counted_and_dropped_while_good_ones_arrive(
    meshes: MeshFactory, raw_session: zenoh.Session
) -> None:
    a = meshes(1)
    b = meshes(2)
    wait_members(a, {2})
    fid = meshes.formation_id  # type: ignore[attr-defined]
    good = encode_plan(make_plan(2, 1000, 0.0))
    bad = [
        (plan_key(fid, 2), b"not a plan"),
        (plan_key(fid, 2), b"FP\x09" + good[3:]),  # version 9 (this build reads 1 and 2)
        (plan_key(fid, 2), good[:-3]),  # truncated
        (plan_key(fid, 2), b"FP\x01" + bytes(6000)),  # oversize
        (plan_key(fid, 7), good),  # sender 2 on uav 7's key
        (plan_key(fid + "x", 2), good),  # another formation
    ]
    # a new session's puts before its route to `a` exists are lost: publish through
    # publishers that zenoh reports as matched by a subscriber
    block = zenoh.CongestionControl.BLOCK
    pubs = {key: raw_session.declare_publisher(key, congestion_control=block) for key, _ in bad}
    wait_for(lambda: all(p.matching_status.matching for p in pubs.values()), 5.0,
             "the raw publishers matched")
    sent = 0

    def arrived() -> bool:
        # one sample in flight at a time: plans are published with congestion control
        # Drop, and a burst on a loaded 2-core machine can overflow a link queue
        a.poll(5.0, HERE)
        return a.counters["received"] >= sent

    for k in range(1, 21):
        b.publish(make_plan(2, k, 0.1 * k))
        sent += 1
        wait_for(arrived, 10.0, f"plan {k} received")
        if k <= len(bad):
            key, payload = bad[k - 1]
            pubs[key].put(payload)
            sent += 1
            wait_for(arrived, 10.0, f"bad sample {k} received")
    pubs[plan_key(fid, 2)].delete()
    sent += 1
    wait_for(arrived, 10.0, "the delete received")
    expect = {"received": 27, "decoded": 21, "dropped_malformed": 3, "dropped_version": 1,
              "dropped_oversize": 1, "dropped_key_mismatch": 1, "dropped_formation": 1}
    counts = a.counters
    assert {k: counts[k] for k in expect} == expect
    assert a.counters["callback_errors"] == 0
    assert a.poll(5.0, HERE).plans[2].plan.seq == 20
    assert a.counters["delivered"] == 20 and a.counters["dropped_old_seq"] == 0


# --------------------------------------------------------------------------- liveliness


def measure_leave(m: Mesh, uav: int, since: float, timeout_s: float) -> float:
    def left() -> float | None:
        for e in m.poll(0.0, HERE).events:
            if e.kind == "leave" and e.uav_id == uav:
                assert e.reason == "liveliness"
                return time.monotonic() - since
        return None

    return wait_for(left, timeout_s, f"leave of {uav} at {m.config.uav_id}")


def test_close_is_a_leave_within_the_lease_and_reopen_a_join(meshes: MeshFactory) -> None:
    a, b, c = meshes(1), meshes(2), meshes(3)
    for m, others in ((a, {2, 3}), (b, {1, 3})):
        wait_members(m, others)
    c.publish(make_plan(3, 50, 0.0))
    poll_until(a, 0.0, lambda ib: 3 in ib.plans)
    t_close = time.monotonic()
    c.close()
    took = [measure_leave(m, 3, t_close, LEASE_S) for m in (a, b)]
    print(f"\nleave seen after close: {', '.join(f'{t * 1e3:.1f} ms' for t in took)}")
    assert max(took) < LEASE_S
    c2 = meshes(3)
    for m in (a, b):
        inbox = poll_until(m, 0.0, lambda ib: 3 in ib.members)[-1]
        assert [(e.kind, e.reason) for e in inbox.events] == [("join", "liveliness")]
    c2.publish(make_plan(3, 1, 0.0))  # the new session's sequence restarts: accepted
    poll_until(a, 0.0, lambda ib: 3 in ib.plans and ib.plans[3].plan.seq == 1)
    assert a.counters["dropped_old_seq"] == 0


def test_killed_agent_process_is_seen_leaving(meshes: MeshFactory, router_endpoint: str) -> None:
    a = meshes(1)
    fid = meshes.formation_id  # type: ignore[attr-defined]
    proc = subprocess.Popen(
        [sys.executable, "-m", "onboard.meshprobe", "--formation", fid, "--id", "9",
         "--connect", router_endpoint, "--rate-hz", "20"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        probe = LineReader(proc)
        probe.wait(lambda o: o["event"] == "status" and o["members"] == [1], 15.0,
                   "the probe to see uav 1")
        poll_until(a, time.monotonic(), lambda ib: 9 in ib.plans)
        t_kill = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        took = measure_leave(a, 9, t_kill, LEASE_S + 1.0)
        print(f"\nleave seen after SIGKILL: {took * 1e3:.1f} ms")
    finally:
        stop_process(proc)


# --------------------------------------------------------------------------- radio end to end


def send_and_wait(sender: Mesh, receiver: Mesh, plan: object) -> None:
    before = receiver.counters["received"]
    sender.publish(plan)  # type: ignore[arg-type]
    wait_for(lambda: receiver.counters["received"] > before, 5.0, "the plan to arrive")


def test_latency_and_loss_end_to_end_match_the_model(meshes: MeshFactory) -> None:
    latency_s, loss, dt = 0.5, 0.3, 0.1
    a = meshes(1, RadioModel(latency_s=latency_s, loss=loss, seed=11))
    b = meshes(2)
    wait_members(a, {2})
    replay = RadioModel(latency_s=latency_s, loss=loss, seed=11)
    admitted_at: dict[int, float] = {}
    visible: list[tuple[float, int | None]] = []
    ages: list[float] = []
    for k in range(120):
        t = round(k * dt, 6)
        send_and_wait(b, a, make_plan(2, k + 1, t))
        inbox = a.poll(t, HERE)
        delivery = replay.admit(t, 2, 1, HERE, HERE, seq=k + 1)  # the plan's seq
        if delivery is not None:
            admitted_at[k + 1] = delivery
        visible.append((t, inbox.plans[2].plan.seq if 2 in inbox.plans else None))
        ages += [r.age_s for r in inbox.plans.values()]
    # at every poll, the visible plan is the newest admitted one whose delivery time passed
    for t, seq in visible:
        due = [s for s, d in admitted_at.items() if d <= t + 1e-9]
        assert seq == (max(due) if due else None), t
    counts = a.counters
    assert counts["dropped_loss"] == replay.counters["loss"]
    assert 20 < counts["dropped_loss"] < 55
    assert counts["delayed"] == len(admitted_at)
    # what the agent sees is at least the latency old
    assert ages and min(ages) >= latency_s - 1e-9


def test_range_drop_timeout_leave_and_rejoin_end_to_end(meshes: MeshFactory) -> None:
    a = meshes(1, RadioModel(d_com_m=2000.0), plan_timeout_s=3.0)
    b = meshes(2)
    wait_members(a, {2})
    events = []
    for k in range(12):
        t = float(k)
        far = 3 <= k < 8
        send_and_wait(b, a, make_plan(2, k + 1, t, north_m=5000.0 if far else 100.0))
        inbox = a.poll(t, HERE)
        events += [(e.t_s, e.kind, e.reason) for e in inbox.events]
    # joined at t=0 (token, seen by wait_members), out of range from t=3, stale after
    # t=2+3: leave at 6, back in range at 8
    assert events == [(6.0, "leave", "timeout"), (8.0, "join", "plan")]
    assert a.counters["dropped_range"] == 5


def test_client_without_a_router_fails_to_open_and_leaves_nothing_open() -> None:
    m = Mesh(MeshConfig(unique_formation(), 1, mode="client", connect=(free_tcp_endpoint(),),
                        connect_timeout_s=0.3))
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError):
        m.open()
    assert time.monotonic() - t0 < 5.0
    assert not m.is_open
    with pytest.raises(RuntimeError):
        m.publish(make_plan(1, 1, 0.0))
