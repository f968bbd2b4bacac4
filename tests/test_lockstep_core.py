"""The lockstep clock without processes: its messages as bytes, its logic, the agents' gate.

The clock's logic (clock/core.py) is what both `sim` and `formation-sitl clock` run; these
tests pin who is waited for, what a death does and what the record gets.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from clock.core import LockstepClock
from formation_core.plan import FormationView, Plan
from formation_core.radio import RadioModel, link_uniform
from formation_core.scenario import load_scenario
from onboard.mesh import MeshConfig
from onboard.mesh_memory import MemoryBus, MemoryMesh
from wire.lockstep import (
    AgentStep,
    LockstepPayloadError,
    Tick,
    TickBox,
    VehicleStep,
    decode_agent_step,
    decode_tick,
    decode_vehicle_step,
    encode,
)
from wire.ports import api_port

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = load_scenario(ROOT / "scenarios" / "paper.toml")
IDS = list(SCENARIO.ids)


def agent_step(uav: int, k: int, seq: int | None = None, fsm: int = 2) -> AgentStep:
    return AgentStep(uav=uav, k=k, seq=k if seq is None else seq, t_s=k * SCENARIO.dt_s,
                     command=(150.0, 0.1 * uav), desired=(1.0, 2.0, 150.0, 0.0), fsm=fsm,
                     jammers=(("ewr0", 3),), transitions=((1, 2, 1),) if k == 0 else (),
                     solved=True, cost=1.5, violation=0.0, solve_ms=4.0,
                     reference=(10.0, 20.0, 150.0, 0.0), heard=len(IDS) - 1,
                     formation_cost=2.25)


def vehicle_step(uav: int, k: int, applied: int | None = None) -> VehicleStep:
    return VehicleStep(uav=uav, k=k, state=(100.0 * uav + k, 0.1 * k, 150.0, math.pi / 3),
                       applied=k if applied is None else applied, mode=15)


# --------------------------------------------------------------------------- messages


def test_messages_round_trip_bit_for_bit() -> None:
    tick = Tick(k=7, t_s=7.0, alive=(1, 2, 5), plans=((1, 6), (2, 6)), end=False,
                view=((1, 3, 4),))
    assert decode_tick(encode(tick)) == tick
    vs = VehicleStep(uav=3, k=9, state=(0.1 + 0.2, -1e-300, 123.456789012345678, -3.1),
                     applied=8, mode=9)
    back = decode_vehicle_step(encode(vs))
    assert back == vs and back.state[0] == 0.1 + 0.2  # float64 bits survive JSON
    a = agent_step(2, 4)
    assert decode_agent_step(encode(a)) == a
    nan = AgentStep(**{**a.__dict__, "desired": (math.nan,) * 4, "cost": math.nan,
                       "formation_cost": math.nan})
    assert math.isnan(decode_agent_step(encode(nan)).desired[0])
    assert math.isnan(decode_agent_step(encode(nan)).formation_cost)
    # a step from a sender without the formation cost: not measured, not an error
    old = json.loads(encode(a))
    del old["fcost"]
    assert math.isnan(decode_agent_step(json.dumps(old).encode()).formation_cost)


@pytest.mark.parametrize("data", [
    b"", b"\xff\xfe", b"[]", b'{"v": 2, "k": 1}', b'{"v": 1, "k": -1, "t": 0, "alive": [],'
    b' "plans": [], "end": false}', b'{"v": 1, "k": 1, "t": 0, "alive": [0], "plans": [],'
    b' "end": false}', b'{"v": 1, "k": 1, "t": "x", "alive": [], "plans": [], "end": false}',
    b'{"v": 1, "k": 1, "t": 1, "alive": [], "plans": [[1]], "end": false}',
    b'{"v": 1, "k": 1, "t": 1, "alive": [], "plans": [], "end": 1}', b"x" * 70000,
])
def test_bad_ticks_raise_one_error_and_are_counted_by_a_tick_box(data: bytes) -> None:
    with pytest.raises(LockstepPayloadError):
        decode_tick(data)
    box = TickBox()
    box.add_bytes(data)
    assert box.counters["dropped_tick"] == 1 and box.counters["ticks"] == 0


def test_bad_step_reports_raise() -> None:
    good = encode(agent_step(1, 1)).decode()
    for bad in (good.replace('"id":1', '"id":255'), good.replace('"solved":true', '"solved":1'),
                good.replace('"cmd":[', '"cmd":[1,')):
        with pytest.raises(LockstepPayloadError):
            decode_agent_step(bad.encode())
    with pytest.raises(LockstepPayloadError):
        decode_vehicle_step(encode(vehicle_step(1, 1)).replace(b'"x":[', b'"x":[1,'))


def test_port_layout_keeps_px4s_first_ten_and_never_meets_the_gcs() -> None:
    assert [api_port(i) for i in (1, 10)] == [14540, 14549]
    ports = [api_port(i) for i in range(1, 251)]
    assert len(set(ports)) == 250 and not {14550, 14551, 7447} & set(ports)
    assert api_port(11) == 14600 and api_port(3, base=15000) == 15002


# --------------------------------------------------------------------------- the clock


def complete_step(clock: LockstepClock, k: int, ids: list[int]) -> None:
    for i in ids:
        clock.on_vehicle(vehicle_step(i, k, applied=-1))
    for i in ids:
        clock.on_agent(agent_step(i, k))
        clock.on_vehicle(vehicle_step(i, k))


def test_a_step_completes_only_when_every_uav_has_acted() -> None:
    clock = LockstepClock(SCENARIO)
    tick = clock.tick()
    assert tick.k == 0 and tick.alive == tuple(IDS) and tick.plans == () and not tick.end
    assert clock.waiting_for() == [("vehicle", i) for i in IDS]
    for i in IDS:
        clock.on_vehicle(vehicle_step(i, 0, applied=-1))
    assert clock.waiting_for() == [("agent", i) for i in IDS]
    for i in IDS:
        clock.on_agent(agent_step(i, 0))
    # reported, but the vehicles have not applied the setpoints of step 0 yet
    assert clock.waiting_for() == [("setpoint", i) for i in IDS]
    for i in IDS[:-1]:
        clock.on_vehicle(vehicle_step(i, 0))
    assert not clock.complete() and clock.waiting_for() == [("setpoint", IDS[-1])]
    clock.on_vehicle(vehicle_step(IDS[-1], 0))
    assert clock.complete()
    nxt = clock.advance()
    assert nxt is not None and nxt.k == 1 and nxt.t_s == SCENARIO.dt_s
    assert nxt.plans == tuple((i, 0) for i in IDS)  # what was put in step 0
    assert nxt.view == tuple((i, 2, len(IDS) - 1) for i in IDS)


def test_reports_for_another_step_or_uav_are_counted_not_used() -> None:
    clock = LockstepClock(SCENARIO)
    clock.on_agent(agent_step(1, 5))
    clock.on_vehicle(vehicle_step(99, 0))
    assert clock.counters == {"stale": 1, "unknown": 1, "late_dead": 0}
    assert ("agent", 1) in clock.waiting_for() or ("vehicle", 1) in clock.waiting_for()


def test_a_dead_agent_is_not_waited_for_and_its_vehicle_still_is() -> None:
    clock = LockstepClock(SCENARIO)
    complete_step(clock, 0, IDS)
    clock.advance()
    clock.mark_dead(3, "agent", "liveliness")
    others = [i for i in IDS if i != 3]
    complete_step(clock, 1, others)
    assert clock.waiting_for() == [("vehicle", 3)]
    clock.on_vehicle(vehicle_step(3, 1, applied=0))  # flies on, no new setpoint
    assert clock.complete()
    tick = clock.advance()
    assert tick is not None and 3 not in tick.alive and 3 not in dict(tick.plans)
    assert [d.as_dict() for d in clock.deaths] == [
        {"uav": 3, "process": "agent3", "k": 1, "at_sim_s": 1.0, "reason": "liveliness"}]


def test_a_dead_vehicle_takes_its_uav_out() -> None:
    clock = LockstepClock(SCENARIO)
    clock.mark_dead(2, "vehicle", "liveliness")
    complete_step(clock, 0, [i for i in IDS if i != 2])
    assert clock.complete()
    assert {(d.kind, d.uav) for d in clock.deaths} == {("vehicle", 2), ("agent", 2)}


def test_the_last_step_is_a_sample_and_leaving_after_it_is_no_death() -> None:
    sc = load_scenario(ROOT / "scenarios" / "paper.toml")
    clock = LockstepClock(sc)
    for k in range(sc.steps):
        complete_step(clock, k, IDS)
        assert clock.advance() is not None
    end = clock.tick()
    assert end.end and end.k == sc.steps
    assert clock.waiting_for() == [("vehicle", i) for i in IDS]  # no agent acts on it
    for i in IDS:
        clock.mark_dead(i, "agent", "liveliness")  # agents stop at the end
    for i in IDS:
        clock.on_vehicle(vehicle_step(i, sc.steps, applied=sc.steps - 1))
    clock.mark_dead(1, "vehicle", "liveliness")  # after its last state: not a death
    assert clock.complete() and clock.advance() is None and clock.done
    assert clock.deaths == []
    rec = clock.record.build()
    assert rec.states.shape == (sc.steps + 1, len(IDS), 4)
    assert rec.states[-1, 0, 0] == 100.0 + sc.steps  # the last sample's exact state
    assert np.isnan(rec.commands[-1]).all() and (rec.fsm_state[-1] == rec.fsm_state[-2]).all()
    assert rec.transitions[0].t_s == 0.0 and len(rec.transitions) == len(IDS)
    assert rec.alive[:-1].all() and rec.agree.all()
    assert (rec.jammer[:-1, 0] == 3).all()  # the lead agent's roles


# --------------------------------------------------------------------------- the radio


def test_loss_draws_depend_on_link_and_step_only() -> None:
    u = link_uniform(7, 2, 1, 40)
    assert u == link_uniform(7, 2, 1, 40) and 0.0 <= u < 1.0
    assert len({link_uniform(7, s, r, q) for s in (1, 2) for r in (1, 2) for q in (1, 2)}) == 8
    draws = [link_uniform(3, 1, 2, q) for q in range(20000)]
    assert abs(np.mean(draws) - 0.5) < 0.01
    a, b = RadioModel(loss=0.5, seed=9), RadioModel(loss=0.5, seed=9)
    here = (0.0, 0.0)
    forward = [a.admit(0.0, 2, 1, here, here, seq=q) for q in range(50)]
    backward = [b.admit(0.0, 2, 1, here, here, seq=q) for q in reversed(range(50))][::-1]
    assert forward == backward  # arrival order does not change what is lost


# --------------------------------------------------------------------------- lockstep mesh


def plan(sender: int, seq: int, t0_s: float) -> Plan:
    x = np.array([0.0, 0.0, 150.0, 0.0])
    return Plan(sender=sender, seq=seq, t0_s=t0_s, dt_s=1.0, state0=x,
                states=np.tile(x, (8, 1)), view=FormationView())


def test_lockstep_mesh_hears_at_t_only_what_was_put_before_t() -> None:
    bus = MemoryBus()
    cfgs = [MeshConfig(formation_id="f", uav_id=i, lockstep=True) for i in (1, 2)]
    one, two = (MemoryMesh(c, RadioModel(), bus).open() for c in cfgs)
    one.set_alive([1, 2])
    two.publish(plan(2, 4, 4.0))
    two.publish(plan(2, 5, 5.0))  # a faster agent already acted on step 5
    assert one.missing([(2, 4)]) == [] and one.missing([(2, 6)]) == [(2, 6)]
    inbox = one.poll(5.0, (0.0, 0.0))
    assert inbox.plans[2].plan.seq == 4  # step 5's plan waits for the poll at 6
    assert one.poll(6.0, (0.0, 0.0)).plans[2].plan.seq == 5
    one.set_alive([1])  # the clock says 2 is gone: a leave, whatever liveliness says
    one.handle_liveliness("formation/f/uav/2/alive", True)
    assert one.poll(7.0, (0.0, 0.0)).members == frozenset()
    one.close()
    two.close()


# --------------------------------------------------------------------------- compute delay


def test_compute_delay_applies_a_setpoint_that_long_after_its_stamp() -> None:
    from dataclasses import replace

    from vehicle_sim.autopilot import Autopilot, AutopilotConfig
    from vehicle_sim.messages import GUIDED, Encoder, mavlink, split_datagram

    def wire(msg: object, src: tuple[int, int]) -> object:
        (fr,) = split_datagram(Encoder(*src).encode(msg), mavlink.MAVLink(None))
        return fr.msg

    cfg = replace(AutopilotConfig.from_scenario(SCENARIO, 1), compute_delay_s=0.3)
    ap = Autopilot(cfg)
    ap.handle(wire(mavlink.MAVLink_command_long_message(
        1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED, 0, 0, 0, 0, 0), (255, 190)), 0, 0.0)
    held = ap.cmd.copy()
    h = math.radians(100.0)
    sp = mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 2503, 0, 0, 0, 180 * math.cos(h),
        180 * math.sin(h), 0, 0, 0, 0, h, 0)  # stamped t = 0
    ap.handle(wire(sp, (1, 191)), 1, 0.0)
    ap.advance_to(0.25)
    assert np.array_equal(ap.cmd, held)  # the state it was computed from is 0.3 s old then
    ap.advance_to(0.35)
    assert ap.cmd[0] == pytest.approx(180.0, abs=1e-3) and ap.cmd[1] == pytest.approx(h)
    assert ap.setpoint_stamp_ms == 0 and ap.mode == GUIDED


def test_compute_delay_is_a_scenario_key_below_one_step(tmp_path: Path) -> None:
    from formation_core.errors import ScenarioError

    text = (ROOT / "scenarios" / "paper.toml").read_text()
    ok = tmp_path / "ok.toml"
    ok.write_text(text + "\n[network]\ncompute_delay_ms = 250.0\n")
    assert load_scenario(ok).network.compute_delay_ms == 250.0
    bad = tmp_path / "bad.toml"
    bad.write_text(text + "\n[network]\ncompute_delay_ms = 1000.0\n")
    with pytest.raises(ScenarioError, match=r"network\.compute_delay_ms"):
        load_scenario(bad)


def test_the_clock_enacts_a_scenarios_agent_crash_at_its_step(tmp_path: Path) -> None:
    path = tmp_path / "crash.toml"
    path.write_text((ROOT / "scenarios" / "paper.toml").read_text()
                    + '\n[[events]]\nt_s = 2.5\nevent = "agent_crash"\nid = 4\n')
    clock = LockstepClock(load_scenario(path))
    for k in range(3):
        assert 4 in clock.tick().alive, k
        complete_step(clock, k, IDS)
        clock.advance()
    tick = clock.tick()  # step 3: the first at or after 2.5 s
    assert tick.k == 3 and 4 not in tick.alive
    assert [(d.uav, d.kind, d.k, d.reason) for d in clock.deaths] == [(4, "agent", 3,
                                                                        "agent_crash")]
