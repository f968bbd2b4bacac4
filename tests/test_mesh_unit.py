"""Mesh logic without a network: keys, config, drop accounting, radio at poll, presence.

The zenoh callbacks hand samples to ``Mesh.handle_plan_bytes`` / ``Mesh.handle_liveliness``;
driving those directly makes every branch deterministic.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mesh_support import make_plan

from formation_core.errors import ConfigError
from formation_core.radio import RadioModel
from formation_core.scenario import Blackout
from onboard.mesh import Mesh, MeshConfig, zenoh_config
from onboard.mesh_inbox import COUNTER_KEYS, MAX_QUEUED
from wire.cells import Cell
from wire.keys import (
    ANY,
    UavKey,
    agent_step_key,
    alive_key,
    all_plans_key,
    all_vehicle_steps_key,
    clock_alive_key,
    parse_uav_key,
    plan_key,
    tick_key,
    uav_liveliness_key,
    vehicle_alive_key,
    vehicle_step_key,
)
from wire.plan_codec import encode_plan

FID = "unit"
HERE = (0.0, 0.0)


def mesh(uav: int = 1, radio: RadioModel | None = None, timeout_s: float = 3.0) -> Mesh:
    return Mesh(MeshConfig(FID, uav, plan_timeout_s=timeout_s), radio)


def feed(m: Mesh, sender: int, seq: int, t0_s: float, key_id: int | None = None,
         fid: str = FID, **kw: float) -> None:
    key = plan_key(fid, sender if key_id is None else key_id)
    m.handle_plan_bytes(key, encode_plan(make_plan(sender, seq, t0_s, **kw)))


def join(m: Mesh, *uavs: int) -> None:
    for u in uavs:
        m.handle_liveliness(alive_key(FID, u), True)


def changed(m: Mesh, before: dict[str, int]) -> dict[str, int]:
    after = m.counters
    return {k: after[k] - before[k] for k in after if after[k] != before[k]}


# --------------------------------------------------------------------------- keys, config


def test_keys() -> None:
    assert plan_key("paper", 3, Cell(2, -1)) == "formation/paper/cell/2/-1/uav/3/plan"
    assert plan_key("paper", 3) == "formation/paper/cell/0/0/uav/3/plan"
    assert alive_key("paper", 3) == "formation/paper/uav/3/alive"
    assert agent_step_key("paper", 3) == "formation/paper/uav/3/step"
    assert vehicle_step_key("paper", 3, Cell(-4, 0)) == (
        "formation/paper/cell/-4/0/uav/3/vehicle/step")
    assert vehicle_alive_key("paper", 3) == "formation/paper/uav/3/vehicle/alive"
    assert tick_key("paper") == "formation/paper/clock/tick"
    assert clock_alive_key("paper") == "formation/paper/clock/alive"
    # the subscribers' wildcards
    assert all_plans_key(ANY) == "formation/*/cell/*/*/uav/*/plan"
    assert plan_key("paper", ANY, Cell(1, 1)) == "formation/paper/cell/1/1/uav/*/plan"
    assert all_vehicle_steps_key("p") == "formation/p/cell/*/*/uav/*/vehicle/step"
    assert alive_key("paper", ANY) == "formation/paper/uav/*/alive"
    assert uav_liveliness_key("paper") == "formation/paper/uav/**"
    assert parse_uav_key("formation/paper/cell/0/-12/uav/3/plan") == UavKey(
        "paper", 3, "plan", Cell(0, -12))
    assert parse_uav_key("formation/paper/uav/254/alive") == UavKey("paper", 254, "alive")
    assert parse_uav_key(vehicle_step_key("p", 7, Cell(5, 6))) == UavKey(
        "p", 7, "vehicle/step", Cell(5, 6))
    for bad in ("formation/paper/cell/0/0/uav/03/plan", "formation/paper/cell/0/0/uav/0/plan",
                "formation/paper/cell/0/0/uav/255/plan", "formation/paper/cell/0/0/uav/x/plan",
                "formations/paper/cell/0/0/uav/3/plan", "formation/paper/cell/0/0/ugv/3/plan",
                "formation/paper/cell/00/0/uav/3/plan", "formation/paper/cell/-0/0/uav/3/plan",
                "formation/paper/cell/0/uav/3/plan", "formation/paper/cell/0/0/uav/3/alive",
                "formation/paper/uav/3/plan",  # plans live in cells
                "formation/paper/uav/3", "formation/paper/uav/3/"):
        assert parse_uav_key(bad) is None, bad
    for other_leaf in ("formation/paper/uav/3/alive", "formation/paper/uav/3/plan/x"):
        assert parse_uav_key(other_leaf).leaf != "plan"  # type: ignore[union-attr]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"formation_id": "a/b"}, {"formation_id": "a*"}, {"formation_id": ""},
        {"formation_id": "a b"}, {"uav_id": 0}, {"uav_id": 255}, {"uav_id": True},
        {"mode": "router"}, {"mode": "client"}, {"lease_s": 0.0}, {"lease_s": float("nan")},
        {"connect": ("127.0.0.1:7447",)}, {"plan_timeout_s": 0.0},
        {"connect_timeout_s": -1.0},
    ],
)
def test_config_validation(kwargs: dict) -> None:
    base = {"formation_id": "f", "uav_id": 1}
    base.update(kwargs)
    with pytest.raises(ConfigError):
        MeshConfig(**base)


def test_zenoh_config_defaults_and_overrides(tmp_path: Path) -> None:
    conf = zenoh_config(MeshConfig("f", 1, connect=["tcp/127.0.0.1:7447"]))
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 2000
    assert json.loads(conf.get_json("transport/link/tx/keep_alive")) == 4
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("transport/link/tx/queue/size/interactive_high")) == 16

    client = zenoh_config(MeshConfig("f", 1, mode="client", connect=["tcp/127.0.0.1:1"],
                                     lease_s=0.5, connect_timeout_s=3.0))
    assert json.loads(client.get_json("mode")) == "client"
    assert json.loads(client.get_json("transport/link/tx/lease")) == 500
    assert json.loads(client.get_json("connect/timeout_ms")) == 3000

    file = tmp_path / "z.json5"
    file.write_text('{ mode: "client", connect: { endpoints: ["tcp/10.0.0.1:7447"] },'
                    ' transport: { link: { tx: { lease: 5000 } } } }')
    from_file = zenoh_config(MeshConfig("f", 1, config_file=file))
    assert json.loads(from_file.get_json("mode")) == "client"
    assert json.loads(from_file.get_json("transport/link/tx/lease")) == 5000
    assert json.loads(from_file.get_json("connect/endpoints")) == ["tcp/10.0.0.1:7447"]
    over = zenoh_config(MeshConfig("f", 1, config_file=file, lease_s=1.0,
                                   connect=["tcp/10.0.0.2:7447"]))
    assert json.loads(over.get_json("transport/link/tx/lease")) == 1000
    assert json.loads(over.get_json("connect/endpoints")) == ["tcp/10.0.0.2:7447"]


def test_no_session_puts_payloads_in_shared_memory(tmp_path: Path) -> None:
    """zenoh 1.x hands payloads of 3072 bytes and more over shared memory between local
    processes; plans of 200 UAVs and more are that big, and a 250-UAV `up` on 2 cores lost
    such plans when the SHM watchdogs starved. Every session of ours goes over its link,
    a config file asking for SHM notwithstanding."""
    from onboard.router import router_config
    from wire.session import client_config

    file = tmp_path / "shm.json5"
    file.write_text("{ transport: { shared_memory: { enabled: true } } }")
    confs = [zenoh_config(MeshConfig("f", 1)), zenoh_config(MeshConfig("f", 1, lockstep=True)),
             zenoh_config(MeshConfig("f", 1, config_file=file)),
             client_config(["tcp/127.0.0.1:7447"]),
             client_config(["tcp/127.0.0.1:7447"], config_file=str(file)),
             router_config(["tcp/127.0.0.1:7447"]),
             router_config(["tcp/127.0.0.1:7447"], config_file=file)]
    assert [json.loads(c.get_json("transport/shared_memory/enabled")) for c in confs] == [
        False] * len(confs)


def test_lockstep_sessions_are_not_given_up_for_seconds_of_silence() -> None:
    """In lockstep a starved process is slow, not dead (a dead one goes with its TCP
    connection): the agents, the vehicles and the clock take the 30 s lockstep lease."""
    from wire.session import LOCKSTEP_LEASE_MS, client_config

    assert LOCKSTEP_LEASE_MS == 30000
    lock = zenoh_config(MeshConfig("f", 1, lockstep=True))
    assert json.loads(lock.get_json("transport/link/tx/lease")) == LOCKSTEP_LEASE_MS
    asked = zenoh_config(MeshConfig("f", 1, lockstep=True, lease_s=3.0))
    assert json.loads(asked.get_json("transport/link/tx/lease")) == 3000
    client = client_config(["tcp/127.0.0.1:7447"])
    assert json.loads(client.get_json("transport/link/tx/lease")) == LOCKSTEP_LEASE_MS


# --------------------------------------------------------------------------- drops


def test_every_bad_sample_is_dropped_and_counted_once() -> None:
    m = mesh(uav=1)
    good = encode_plan(make_plan(2, 1, 0.0))
    before = m.counters
    key2 = plan_key(FID, 2)
    assert m.handle_plan_bytes(key2, b"garbage") is None
    assert m.handle_plan_bytes(key2, b"FP\x09" + good[3:]) is None
    assert m.handle_plan_bytes(key2, good + b"x") is None
    assert m.handle_plan_bytes(key2, b"FP\x01" + bytes(5000)) is None
    assert m.handle_plan_bytes(key2, None) is None  # a DELETE on a plan key
    assert m.handle_plan_bytes(plan_key(FID, 3), good) is None  # sender 2 on uav 3's key
    assert m.handle_plan_bytes("formation/unit/cell/0/0/uav/02/plan", good) is None
    assert m.handle_plan_bytes(plan_key("other", 2), good) is None
    assert m.handle_plan_bytes(plan_key(FID, 1), encode_plan(make_plan(1, 1, 0.0))) is None
    assert m.handle_plan_bytes(key2, good) is not None
    assert changed(m, before) == {
        "received": 10, "decoded": 3, "dropped_malformed": 3, "dropped_version": 1,
        "dropped_oversize": 1, "dropped_key_mismatch": 2, "dropped_formation": 1,
        "dropped_self": 1,
    }
    assert set(m.counters) == set(COUNTER_KEYS)


def test_old_seq_dropped_restart_and_leave_reset_the_sequence() -> None:
    m = mesh()
    feed(m, 2, 10, 5.0)
    feed(m, 2, 10, 5.0)  # duplicate
    feed(m, 2, 9, 4.0)  # older
    feed(m, 2, 11, 5.5)
    assert m.counters["dropped_old_seq"] == 2
    feed(m, 2, 1, 6.0)  # seq went back but time moved on: a restarted agent
    assert m.counters["restarts"] == 1 and m.counters["dropped_old_seq"] == 2
    feed(m, 2, 1, 1.0)
    assert m.counters["dropped_old_seq"] == 3
    m.handle_liveliness(alive_key(FID, 2), False)  # the sender left: its sequence restarts
    feed(m, 2, 0, 0.0)
    assert m.counters["dropped_old_seq"] == 3
    assert m.counters["decoded"] == 7


def test_liveliness_of_self_and_other_formations_is_ignored() -> None:
    m = mesh(uav=1)
    assert m.handle_liveliness(alive_key(FID, 1), True) is None
    assert m.handle_liveliness(alive_key("other", 2), True) is None
    assert m.handle_liveliness("formation/unit/uav/x/alive", True) is None
    assert m.poll(0.0, HERE).events == ()


# --------------------------------------------------------------------------- poll


def test_join_then_latest_plan_with_age() -> None:
    m = mesh()
    join(m, 2, 3)
    feed(m, 2, 1, 9.0)
    feed(m, 2, 2, 9.5)
    feed(m, 3, 1, 9.5)
    inbox = m.poll(10.0, HERE)
    assert [(e.kind, e.uav_id, e.reason) for e in inbox.events] == [
        ("join", 2, "liveliness"), ("join", 3, "liveliness")]
    assert inbox.members == {2, 3} and inbox.updated == {2, 3}
    assert inbox.plans[2].plan.seq == 2 and inbox.plans[2].age_s == 0.5
    assert inbox.plans[2].delivered_t_s == 10.0
    again = m.poll(10.5, HERE)
    assert again.events == () and again.updated == frozenset()
    assert again.plans[2].age_s == 1.0  # same plan, older


def test_plans_before_the_token_wait_for_it() -> None:
    m = mesh()
    feed(m, 2, 1, 0.0)
    inbox = m.poll(0.0, HERE)
    assert inbox.plans == {} and inbox.members == frozenset() and inbox.events == ()
    join(m, 2)
    inbox = m.poll(0.5, HERE)
    assert inbox.members == {2} and inbox.plans[2].plan.seq == 1


def test_latency_in_simulated_time() -> None:
    m = mesh(radio=RadioModel(latency_s=1.0))
    join(m, 2)
    feed(m, 2, 1, 10.0)
    first = m.poll(10.0, HERE)
    assert 2 not in first.plans and m.counters["delayed"] == 1
    assert 2 not in m.poll(10.99, HERE).plans
    later = m.poll(11.0, HERE)
    assert later.plans[2].plan.seq == 1 and later.plans[2].delivered_t_s == 11.0
    assert later.updated == {2}
    # two in flight: each appears at its own delivery time
    feed(m, 2, 2, 11.0)
    m.poll(11.0, HERE)
    feed(m, 2, 3, 11.5)
    m.poll(11.5, HERE)
    assert m.poll(12.2, HERE).plans[2].plan.seq == 2
    assert m.poll(12.5, HERE).plans[2].plan.seq == 3


def test_range_from_plan_state0_or_positions_of() -> None:
    m = mesh(radio=RadioModel(d_com_m=2000.0))
    join(m, 2)
    feed(m, 2, 1, 0.0, north_m=2500.0)
    assert m.poll(0.0, HERE).plans == {} and m.counters["dropped_range"] == 1
    feed(m, 2, 2, 0.1, north_m=2500.0)
    assert m.poll(0.1, (1000.0, 0.0)).plans[2].plan.seq == 2  # I moved closer
    feed(m, 2, 3, 0.2, north_m=0.0)
    assert m.poll(0.2, HERE, positions_of=lambda uav, plan: (9e3, 0.0)).plans[2].plan.seq == 2
    assert m.counters["dropped_range"] == 2


def test_loss_is_reproducible_from_the_seed() -> None:
    def run(seed: int) -> list[int]:
        m = mesh(radio=RadioModel(loss=0.5, seed=seed))
        join(m, 2)
        got = []
        for k in range(100):
            feed(m, 2, k, float(k))
            inbox = m.poll(float(k), HERE)
            if 2 in inbox.updated:
                got.append(k)
        assert m.counters["dropped_loss"] == 100 - len(got)
        return got

    assert run(3) == run(3) and run(3) != run(4)
    assert 30 < len(run(3)) < 70


def test_blackout_then_timeout_leave_and_rejoin_on_fresh_plans() -> None:
    radio = RadioModel(blackouts=(Blackout(10.0, 20.0, id=2),))
    m = mesh(radio=radio, timeout_s=3.0)
    join(m, 2)
    events = []
    for k in range(0, 30):
        t = float(k)
        feed(m, 2, k, t)
        inbox = m.poll(t, HERE)
        events += [(e.t_s, e.kind, e.reason) for e in inbox.events]
        if 10 <= k < 13:
            assert inbox.members == {2} and inbox.plans[2].plan.seq == 9  # stale but in time
            assert inbox.plans[2].age_s == t - 9.0
        if 13 <= k < 20:
            assert inbox.members == frozenset() and inbox.plans == {}
    assert events == [(0.0, "join", "liveliness"), (13.0, "leave", "timeout"),
                      (20.0, "join", "plan")]
    assert m.counters["dropped_blackout"] == 10 and m.counters["timeouts"] == 1


def test_token_without_plans_times_out_from_when_it_appeared() -> None:
    m = mesh(timeout_s=3.0)
    m.poll(5.0, HERE)
    join(m, 2)
    assert m.poll(6.0, HERE).members == {2}
    assert m.poll(9.0, HERE).members == {2}
    inbox = m.poll(9.5, HERE)
    assert [(e.kind, e.reason) for e in inbox.events] == [("leave", "timeout")]


def test_liveliness_delete_is_a_leave_and_clears_plans_in_flight() -> None:
    m = mesh(radio=RadioModel(latency_s=2.0))
    join(m, 2)
    feed(m, 2, 1, 0.0)
    m.poll(0.0, HERE)
    assert m.poll(2.0, HERE).plans[2].plan.seq == 1
    feed(m, 2, 2, 2.0)
    m.poll(2.0, HERE)
    m.handle_liveliness(alive_key(FID, 2), False)
    inbox = m.poll(2.5, HERE)
    assert [(e.kind, e.reason) for e in inbox.events] == [("leave", "liveliness")]
    assert inbox.events[0].rx_monotonic_s is not None
    join(m, 2)
    inbox = m.poll(5.0, HERE)  # seq 2 was in flight from before the leave: gone
    assert [(e.kind, e.reason) for e in inbox.events] == [("join", "liveliness")]
    assert inbox.plans == {} and inbox.members == {2}


def test_leave_and_return_within_one_poll_reports_both() -> None:
    m = mesh()
    join(m, 2)
    feed(m, 2, 5, 0.0)
    m.poll(0.0, HERE)
    m.handle_liveliness(alive_key(FID, 2), False)
    join(m, 2)
    feed(m, 2, 0, 0.5)  # restarted agent, sequence from 0
    inbox = m.poll(0.5, HERE)
    assert [(e.kind, e.uav_id) for e in inbox.events] == [("leave", 2), ("join", 2)]
    assert inbox.plans[2].plan.seq == 0
    assert m.counters["joins"] == 2 and m.counters["leaves"] == 1


def test_queue_is_bounded_when_nobody_polls() -> None:
    m = mesh()
    join(m, 2)
    for k in range(MAX_QUEUED + 10):
        feed(m, 2, k, float(k))
    assert m.counters["dropped_overflow"] == 11  # the token's entry counts towards the bound
    inbox = m.poll(float(MAX_QUEUED + 9), HERE)
    assert inbox.members == {2} and inbox.plans[2].plan.seq == MAX_QUEUED + 9
    assert m.counters["delivered"] == MAX_QUEUED - 1


def test_undeclare_all_goes_in_order_skipping_none_and_what_is_gone() -> None:
    import zenoh

    from wire.session import undeclare_all

    done: list[str] = []

    class Entity:
        def __init__(self, name: str, gone: bool = False) -> None:
            self.name, self.gone = name, gone

        def undeclare(self) -> None:
            done.append(self.name)
            if self.gone:
                raise zenoh.ZError("already gone with its session")

    undeclare_all([Entity("token"), None, Entity("publisher", gone=True), Entity("sub")])
    assert done == ["token", "publisher", "sub"]
