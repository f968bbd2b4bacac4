"""The key space by cells (wire/cells.py): who hears whom, the bound that makes every
in-range message heard, the step-indexed rule both transports apply, and one zenoh session
shared by the agents of a process (onboard/mesh_hub.py)."""

from __future__ import annotations

import math
from collections.abc import Iterator
from types import SimpleNamespace

import numpy as np
import pytest
import zenoh
from mesh_support import free_tcp_endpoint, make_plan, unique_formation, wait_for

from formation_core.radio import RadioModel
from formation_core.scenario import load_scenario
from onboard.mesh import Mesh
from onboard.mesh_config import MeshConfig
from onboard.mesh_hub import MeshHub
from onboard.mesh_memory import MemoryBus, MemoryMesh
from onboard.router import EmbeddedRouter
from wire.cells import LEAD_STEPS, Cell, CellGrid, ListenPlan
from wire.keys import alive_key, parse_uav_key, plan_key
from wire.lockstep import Tick, decode_tick, encode
from wire.plan_codec import encode_plan

GRID = CellGrid(width_m=1000.0, reach_m=1000.0, dt_s=1.0)


def test_the_grid_of_a_scenario_covers_range_and_the_flight_before_the_judging_poll() -> None:
    sc = load_scenario("scenarios/paper.toml")
    grid = CellGrid.of(sc)
    flight = (LEAD_STEPS + 1) * sc.dt_s * sc.limits.v_max_mps
    assert grid.reach_m > sc.formation.d_com_m + flight
    assert grid.width_m == grid.reach_m / 2 and grid.dt_s == sc.dt_s
    assert 16 <= len(grid.around(0.3, 0.7)) <= 25
    assert CellGrid().cell(1e9, -1e9) == Cell(0, 0)  # no partition: one cell
    assert CellGrid().around(5.0, 5.0) == frozenset({Cell(0, 0)})
    with pytest.raises(ValueError, match="width_m"):
        CellGrid(width_m=0.0)


def test_cells_floor_and_around_is_every_cell_within_reach() -> None:
    assert GRID.cell(0.0, 0.0) == Cell(0, 0)
    assert GRID.cell(-0.1, 999.9) == Cell(-1, 0)
    assert GRID.cell(math.nan, 0.0) == Cell(0, 0)
    rng = np.random.default_rng(1)
    for _ in range(300):
        n, e = rng.uniform(-5000, 5000, 2)
        heard = GRID.around(n, e)
        assert len(heard) <= 9
        for _ in range(20):  # every point within reach lies in a heard cell
            a, r = rng.uniform(0, 2 * math.pi), GRID.reach_m * math.sqrt(rng.uniform())
            assert GRID.cell(n + r * math.cos(a), e + r * math.sin(a)) in heard
        for c in heard:  # and every heard cell comes within reach
            dn = max(c.north_ix * 1000.0 - n, 0.0, n - (c.north_ix + 1) * 1000.0)
            de = max(c.east_ix * 1000.0 - e, 0.0, e - (c.east_ix + 1) * 1000.0)
            assert math.hypot(dn, de) <= GRID.reach_m


def test_a_receiver_hears_every_sender_in_range_at_the_judging_poll() -> None:
    """The bound of wire/cells.py, by simulation: receivers fly at the fastest speed with
    random turns; what is sent in step m and judged at step m + 1 by range (d_com_m) comes
    from a cell that the receiver fixed at step m - LEAD_STEPS."""
    sc = load_scenario("scenarios/paper.toml")
    grid, d_com, v = CellGrid.of(sc), sc.formation.d_com_m, sc.limits.v_max_mps
    rng = np.random.default_rng(7)
    for _ in range(200):
        pos = rng.uniform(-20000, 20000, 2)
        track = [pos.copy()]
        for _ in range(LEAD_STEPS + 1):  # positions at m - LEAD .. m + 1
            a = rng.uniform(0, 2 * math.pi)
            pos = pos + v * sc.dt_s * np.array([math.cos(a), math.sin(a)])
            track.append(pos.copy())
        heard = grid.around(*track[0])
        judge = track[-1]
        for _ in range(30):
            a, r = rng.uniform(0, 2 * math.pi), d_com * math.sqrt(rng.uniform())
            sender = judge + r * np.array([math.cos(a), math.sin(a)])
            assert grid.cell(*sender) in heard


def test_listen_plan_is_indexed_by_step_and_keeps_what_can_still_arrive() -> None:
    a, b, c = frozenset({Cell(0, 0)}), frozenset({Cell(1, 0)}), frozenset({Cell(2, 0)})
    lp = ListenPlan(a)
    lp.listen(5, b)
    assert lp.cells_at(4) == a and lp.cells_at(5) == b and lp.cells_at(None) == b
    lp.listen(3, c)  # a later decision replaces what was set for those steps
    assert lp.cells_at(2) == a and lp.cells_at(3) == c and lp.cells_at(9) == c
    assert lp.subscribed() == a | c
    for k in range(4, 40):
        lp.listen(k, frozenset({Cell(k, 0)}))
    assert lp.cells_at(38) == {Cell(38, 0)}
    assert lp.cells_at(39 - ListenPlan.KEEP + 1) == {Cell(39 - ListenPlan.KEEP + 1, 0)}
    assert len(lp.subscribed()) <= ListenPlan.KEEP + 1


def _mesh(bus: MemoryBus, uav: int, cells: frozenset[Cell]) -> MemoryMesh:
    m = MemoryMesh(MeshConfig("f", uav, lockstep=True, cells=GRID), RadioModel(), bus).open()
    m.listening = ListenPlan(cells)
    return m


def test_the_bus_hands_a_plan_only_to_the_meshes_that_hear_its_cell_in_its_step() -> None:
    bus = MemoryBus()
    near = _mesh(bus, 2, frozenset({Cell(0, 0)}))
    far = _mesh(bus, 3, frozenset({Cell(5, 5)}))
    sender = _mesh(bus, 1, frozenset({Cell(0, 0)}))
    near.listening.listen(3, frozenset({Cell(9, 9)}))  # from step 3 on it hears elsewhere
    for t0 in (1.0, 3.0):
        assert sender.publish(make_plan(1, int(t0), t0)) == Cell(0, 0)
    assert near.counters["received"] == 1  # step 1: heard; step 3: not its cell any more
    assert far.counters["received"] == 0
    assert sender.counters["published"] == 2 and sender.counters["received"] == 0
    near.end_step = 1  # nothing sent from its last step on is counted
    sender.publish(make_plan(1, 4, 1.0))
    assert near.counters["received"] == 1


def test_ticks_carry_each_named_plan_and_broadcast_cell() -> None:
    tick = Tick(k=4, t_s=4.0, alive=(1, 2, 3), plans=((1, 3), (2, 3)), vehicles=(1, 2, 3),
                plan_cells=(Cell(0, 0), Cell(-3, 2)), vehicle_cells=(Cell(0, 0),) * 3)
    back = decode_tick(encode(tick))
    assert back == tick
    assert back.heard_plans(lambda c: c == Cell(-3, 2)) == [(2, 3)]
    assert back.heard_vehicles(lambda c: False) == []
    assert Tick(k=1, t_s=1.0, alive=(1,), plans=((1, 0),)).heard_plans(lambda c: False) == [
        (1, 0)]  # cells not known: every plan counts as heard
    with pytest.raises(ValueError, match="one cell"):
        Tick(k=1, t_s=1.0, alive=(1,), plans=((1, 0),), plan_cells=(Cell(0, 0),) * 2)
    bad = encode(tick).replace(b'"pc":[[0,0]', b'"pc":[[0.5,0]')
    with pytest.raises(Exception, match="pc"):
        decode_tick(bad)


# --------------------------------------------------------------------------- the hub


@pytest.fixture
def endpoint() -> Iterator[str]:
    for _ in range(5):
        ep = free_tcp_endpoint()
        router = EmbeddedRouter([ep], lease_s=2.0)
        try:
            router.open()
        except zenoh.ZError:
            continue
        try:
            yield ep
        finally:
            router.close()
        return
    raise RuntimeError("no router could listen")


def test_one_session_per_process_decodes_once_and_hands_plans_to_who_hears(
        endpoint: str) -> None:
    fid = unique_formation()

    def cfg(uav: int) -> MeshConfig:
        return MeshConfig(fid, uav, mode="client", connect=(endpoint,), lockstep=True,
                          cells=GRID)

    with MeshHub(cfg(1)) as hub_a, MeshHub(cfg(3)) as hub_b:
        one = Mesh(cfg(1), RadioModel(), transport=hub_a).open()
        two = Mesh(cfg(2), RadioModel(), transport=hub_a).open()  # same process as one
        three = Mesh(cfg(3), RadioModel(), transport=hub_b).open()
        four = Mesh(cfg(4), RadioModel(), transport=hub_b).open()  # hears another cell
        for m in (one, two, three):
            m.listen_from_start(10.0, 10.0)
        four.listen_from_start(9500.0, 9500.0)
        assert set(hub_a._cells) == one.listening.subscribed()
        plan = make_plan(1, 1, 1.0)
        one.publish(plan)
        wait_for(lambda: three.counters["received"] == 1, 10.0, "the plan at three")
        assert two.counters["received"] == 1  # in memory, from its own process
        assert four.counters["received"] == 0  # its cell is not the plan's
        assert one.counters["received"] == 0
        key = plan_key(fid, 1, Cell(0, 0))
        assert parse_uav_key(key).cell == Cell(0, 0)  # type: ignore[union-attr]
        # a bad payload from elsewhere: counted by each mesh that hears the cell, once
        with zenoh.open(zenoh_client(endpoint)) as raw:
            raw.put(key, b"garbage")
            raw.put(key, encode_plan(make_plan(1, 2, 2.0)))
            wait_for(lambda: two.counters["received"] == 3, 10.0, "both samples at two")
        assert two.counters["dropped_malformed"] == 1 == three.counters["dropped_malformed"]
        assert four.counters["received"] == 0
        assert hub_a.counters["callback_errors"] == 0
        for m in (one, two, three, four):
            m.close()
        assert hub_a._cells == {}


def zenoh_client(endpoint: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    return conf


def test_agents_of_one_process_see_each_other_join_and_leave(endpoint: str) -> None:
    """Free-running presence needs the tokens: those of the hub's own meshes reach its
    other meshes (zenoh or not), each change once; a late mesh hears those alive before."""
    fid = unique_formation()
    cfg = MeshConfig(fid, 1, mode="client", connect=(endpoint,))
    with MeshHub(cfg) as hub:
        one = Mesh(cfg, RadioModel(), transport=hub).open()
        two = Mesh(MeshConfig(fid, 2, mode="client", connect=(endpoint,)), RadioModel(),
                   transport=hub).open()
        one.publish(make_plan(1, 1, 0.0))
        two.publish(make_plan(2, 1, 0.0))
        assert two.poll(0.0, (0.0, 0.0)).members == {1}
        assert one.poll(0.0, (0.0, 0.0)).members == {2}
        wait_for(lambda: hub.counters["callback_errors"] == 0 and len(hub._alive) == 2, 5.0,
                 "both tokens")
        assert one.counters["liveliness_put"] == 1 == two.counters["liveliness_put"]
        two.close()
        events = one.poll(0.5, (0.0, 0.0)).events
        assert [(e.kind, e.uav_id, e.reason) for e in events] == [("leave", 2, "liveliness")]
        assert one.counters["liveliness_delete"] == 1
        # zenoh's echo of the token may come after the local delete (seen on a loaded CI
        # host): it must not revive the leaver nor count a second leave
        two_key = alive_key(fid, 2)
        hub._on_alive_sample(SimpleNamespace(key_expr=two_key, kind=zenoh.SampleKind.PUT))
        hub._on_alive_sample(SimpleNamespace(key_expr=two_key, kind=zenoh.SampleKind.DELETE))
        assert (one.counters["liveliness_put"], one.counters["liveliness_delete"]) == (1, 1)
        # a token of another process still counts
        hub._on_alive_sample(SimpleNamespace(key_expr=alive_key(fid, 3),
                                             kind=zenoh.SampleKind.PUT))
        assert one.counters["liveliness_put"] == 2
        one.close()
