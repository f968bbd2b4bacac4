"""Issue 14: a UAV whose agent dies stays safe - its vehicle loiters, its position stays
known, and the others never forget it.

Pure parts against analytic references (the loiter guidance converges to its circle; the
agents' prediction of it stays close to the plant's flight), the autopilot's failsafe as
bytes in/out free logic, the agent's neighbour prediction, and `sim` runs with the scenario
fault `agent_crash` (the same code as lockstep `up`, see tests/test_sitl_e2e.py).
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from formation_core.agent import FormationAgent
from formation_core.membership import KnownState, LoiterCircle, Traffic
from formation_core.prediction import FAILSAFE_ASSUMED_S
from formation_core.scenario import load_scenario
from formation_core.vehicle import (
    VehicleParams,
    loiter_direction_clear_of,
    loiter_heading,
    loiter_lead_rad,
    loiter_params,
    loiter_radius_m,
    loiter_track,
    plant_step,
)
from vehicle_sim.autopilot import Autopilot, AutopilotConfig
from vehicle_sim.messages import FAILSAFE, GUIDED, Encoder, mavlink, split_datagram
from wire.lockstep import LockstepPayloadError, VehicleStep, decode_vehicle_step, encode
from wire.runfile import load_record

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
SC = load_scenario(PAPER)
VP = VehicleParams.from_limits(SC.limits, SC.dt_s)
H = SC.dmpc.physics_dt_s


def fly_loiter(x0: np.ndarray, center: tuple[float, float], radius: float, speed: float,
               seconds: float, direction: int = 1) -> np.ndarray:
    """The plant under the loiter guidance, sampled every control step."""
    x = np.array(x0, float)
    out = []
    steps = round(SC.dt_s / H)
    vp = loiter_params(VP)  # the paper's 80-110 deg corridor does not bind a failsafe
    lead = loiter_lead_rad(VP, speed, radius)
    for _ in range(round(seconds / SC.dt_s)):
        for _ in range(steps):
            cmd = np.array([speed, loiter_heading(x[0], x[1], *center, radius, x[3], lead,
                                                  direction)])
            x = plant_step(x, cmd, vp, H)
        out.append(x.copy())
    return np.array(out)


def test_loiter_radius_is_wider_than_the_tightest_turn() -> None:
    tightest = 150.0 / VP.dheading_max_rps  # v / chi_dot_max, 1719 m at 5 deg/s
    assert loiter_radius_m(VP, 150.0) == pytest.approx(1.5 * tightest)
    assert loiter_radius_m(VP, 150.0, min_radius_m=9000.0) == 9000.0


def test_loiter_guidance_points_along_the_clockwise_tangent_on_the_circle() -> None:
    # on the circle due north of the centre, clockwise (seen from above) is due east
    assert loiter_heading(1000.0, 0.0, 0.0, 0.0, 1000.0, 0.0) == pytest.approx(math.pi / 2)
    assert loiter_heading(0.0, 1000.0, 0.0, 0.0, 1000.0, 0.0) == pytest.approx(math.pi)
    # far outside it points inward (towards the centre)
    chi_far = loiter_heading(1e6, 0.0, 0.0, 0.0, 1000.0, 0.0)
    assert abs(abs(chi_far) - math.pi) < 0.01
    # from the centre it flies straight on, bending onto the circle as it nears it
    assert loiter_heading(0.0, 0.0, 0.0, 0.0, 1000.0, 0.7) == pytest.approx(0.7)
    assert loiter_heading(1.0, 0.0, 0.0, 0.0, 1000.0, 0.0) == pytest.approx(0.0, abs=1e-5)
    assert loiter_heading(500.0, 0.0, 0.0, 0.0, 1000.0, 0.0) == pytest.approx(math.pi / 8)
    assert loiter_heading(999.999, 0.0, 0.0, 0.0, 1000.0, 0.0) == pytest.approx(
        loiter_heading(1000.0, 0.0, 0.0, 0.0, 1000.0, 0.0), abs=1e-5)  # continuous at R


def test_counter_clockwise_loiter_is_the_mirror_image() -> None:
    # on the circle due north of the centre, counter-clockwise is due west
    assert loiter_heading(1000.0, 0.0, 0.0, 0.0, 1000.0, 0.0, 0.1, -1) == pytest.approx(
        -math.pi / 2 - 0.1)
    for n, e, chi in ((300.0, 200.0, 0.4), (2500.0, -900.0, 2.0), (-40.0, 700.0, -1.0)):
        cw = loiter_heading(n, e, 0.0, 0.0, 1000.0, chi, 0.05, 1)
        ccw = loiter_heading(n, -e, 0.0, 0.0, 1000.0, -chi, 0.05, -1)  # mirrored in east
        assert ccw == pytest.approx(-cw)


@pytest.mark.parametrize("direction", [1, -1])
@pytest.mark.parametrize("heading_deg", [0.0, 90.0, 200.0])
def test_the_plant_settles_on_the_loiter_circle_from_its_centre(heading_deg: float,
                                                                direction: int) -> None:
    speed = 150.0
    radius = loiter_radius_m(VP, speed)
    x0 = np.array([0.0, 0.0, speed, math.radians(heading_deg)])
    track = fly_loiter(x0, (0.0, 0.0), radius, speed, 300.0, direction)
    d = np.hypot(track[:, 0], track[:, 1])
    settled = d[120:]
    print(f"loiter from its centre, heading {heading_deg:g}, dir {direction}: overshoot "
          f"{d.max() / radius - 1:.1%}, settled within {np.abs(settled / radius - 1).max():.2%}")
    assert np.abs(settled - radius).max() < 0.05 * radius, (settled.min(), settled.max())
    assert d.max() < 1.5 * radius  # getting there it overshoots (measured: docs/VEHICLE.md)
    np.testing.assert_allclose(track[:, 2], speed, atol=1e-6)  # at the speed flown
    # it holds its course at first: 15 deg off it only after 0.4 R of flight
    turned = np.abs(np.degrees((track[:, 3] - x0[3] + math.pi) % (2 * math.pi) - math.pi))
    first = int(np.argmax(turned > 15.0))
    assert np.hypot(*track[first, :2]) > 0.35 * radius, first
    # in the sense asked: n ve - e vn about the centre is > 0 clockwise (north up, east right)
    chi = track[150:, 3]
    r_x_v = track[150:, 0] * np.sin(chi) - track[150:, 1] * np.cos(chi)
    assert np.all(np.sign(r_x_v) == direction)


def test_the_agents_prediction_of_a_loiter_stays_close_to_the_flight() -> None:
    speed = 150.0
    radius = loiter_radius_m(VP, speed)
    x0 = np.array([500.0, -300.0, speed, 0.3])
    flown = fly_loiter(x0, (500.0, -300.0), radius, speed, 120.0)
    predicted = loiter_track(x0, (500.0, -300.0), radius, speed, VP, 120)
    err = np.hypot(*(flown[:, :2] - predicted[:, :2]).T)
    print(f"loiter: predictor vs plant over 120 s: max {err.max():.0f} m, "
          f"at 30 s {err[29]:.0f} m (d_safe {SC.formation.d_safe_m:g} m)")
    assert err[:30].max() < 0.5 * SC.formation.d_safe_m
    assert err.max() < SC.formation.d_safe_m


def test_autopilot_failsafe_loiters_about_where_the_setpoints_stopped() -> None:
    ap = Autopilot(AutopilotConfig.from_scenario(SC, 1))
    mode = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                                mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                                GUIDED, 0, 0, 0, 0, 0)
    (frame,) = split_datagram(Encoder(255, 190).encode(mode), mavlink.MAVLink(None))
    ap.handle(frame.msg, 0, 0.0)  # as bytes from a ground station, decoded by the vehicle
    assert ap.mode == GUIDED
    ap.advance_to(0.9)
    assert ap.mode == GUIDED
    ap.advance_to(1.05)  # FS_SP_TIMEOUT 1 s without a setpoint
    assert ap.mode == FAILSAFE and ap.loiter is not None
    cn, ce, radius, speed = ap.loiter
    assert (cn, ce) == pytest.approx(tuple(ap.state[:2]), abs=speed * 0.06)
    assert radius == pytest.approx(loiter_radius_m(VP, speed))
    texts = [m.text for m in ap.take_announcements() if m.get_type() == "STATUSTEXT"]
    assert any(f"loiter r={radius:.0f}m" in t for t in texts), texts
    ap.advance_to(301.0)
    d = math.hypot(ap.state[0] - cn, ap.state[1] - ce)
    assert abs(d - radius) < 0.05 * radius


def test_a_broadcast_carries_the_loiter() -> None:
    vs = VehicleStep(uav=2, k=90, state=(1.0, 2.0, 150.0, 0.5), applied=79, mode=FAILSAFE,
                     t_s=90.0, loiter=(10.0, 20.0, 2578.1))
    assert decode_vehicle_step(encode(vs)) == vs
    plain = VehicleStep(uav=2, k=1, state=(1.0, 2.0, 150.0, 0.5), t_s=1.0)
    assert decode_vehicle_step(encode(plain)).loiter is None
    ccw = VehicleStep(uav=3, k=9, state=(1.0, 2.0, 150.0, 0.5), mode=FAILSAFE, t_s=9.0,
                      loiter=(10.0, 20.0, -2578.1))
    assert decode_vehicle_step(encode(ccw)).loiter == (10.0, 20.0, -2578.1)
    for radius in (0.0, -0.5):  # not a circle: dropped (and counted) by the receiver
        with pytest.raises(LockstepPayloadError, match="radius_m"):
            decode_vehicle_step(encode(VehicleStep(uav=3, k=9, state=(1.0, 2.0, 150.0, 0.5),
                                                   loiter=(10.0, 20.0, radius))))


def test_an_agent_never_forgets_a_silent_vehicle_whose_agent_is_gone() -> None:
    agent = FormationAgent(SC, 1)
    sc = SC
    x2 = (5000.0, 0.0, 150.0, 0.0)  # last news of UAV 2, at t = 10 s
    agent.known[2] = KnownState(10.0, *x2)
    agent.alive_ids = frozenset({3, 4, 5})  # its agent is gone
    times = 200.0 + sc.dt_s * np.arange(1, sc.dmpc.horizon + 1)
    track = agent.prediction.track(2, 200.0, times, {})
    entry_n = x2[0] + x2[2] * FAILSAFE_ASSUMED_S  # it held its heading for the timeout
    radius = loiter_radius_m(VP, x2[2])
    d = np.hypot(track[:, 0] - entry_n, track[:, 1] - x2[1])
    assert np.all(np.abs(d - radius) < 0.1 * radius), d  # on its loiter, 190 s later
    # while its agent is alive, a silent UAV is extrapolated, then forgotten after the memory
    agent.alive_ids = frozenset({2, 3, 4, 5})
    straight = agent.prediction.track(2, 12.0, 12.0 + np.arange(1, 3.0), {})
    assert straight[0, 0] == pytest.approx(x2[0] + 150.0 * 3.0)
    # and a broadcast newer than the relayed news wins, with the loiter it announces
    agent.traffic[2] = Traffic(30.0, (100.0, 100.0, 150.0, 1.0), LoiterCircle(0.0, 0.0, 2578.0))
    agent.alive_ids = frozenset({3, 4, 5})
    flown = agent.prediction.track(2, 30.0, 30.0 + np.arange(1, 9.0), {})
    expect = loiter_track(np.array([100.0, 100.0, 150.0, 1.0]), (0.0, 0.0), 2578.0, 150.0,
                          VP, 8)
    np.testing.assert_allclose(flown, expect)


def test_a_vehicle_that_will_not_give_way_holds_the_tasks_layouts_back() -> None:
    """While a vehicle whose agent is gone is near the reference point, everyone flies the
    slots: a jammer's station may lie where it loiters (paper, the lead lost at its station
    at 80 s: going round it took the next jammer into zone 2). Far off, the station is back."""
    from formation_core.jamming import noncooperative_hold_radius
    from formation_core.plan import S4, FormationView

    agent = FormationAgent(SC, 2)
    view = FormationView(state=S4, members=frozenset({2, 3, 4, 5}),
                         slots=((2, 1), (3, 2), (4, 3), (5, 4)), jammers=(("ewr0", 3),))
    agent.view = view
    t = 20.0
    ref = agent.reference().at(t)
    now = np.array([t])
    station = agent.places.desired(view, 3, now)[0]
    agent.places.hold_slots = True
    slot = agent.places.desired(view, 3, now)[0]
    agent.places.hold_slots = False
    assert math.hypot(*(station[:2] - slot[:2])) > 300.0  # the station leads the others
    reach = noncooperative_hold_radius(SC)
    agent.alive_ids = frozenset({2, 3, 4, 5})  # agent 1 is gone
    for off_m, near in ((0.5 * reach, True), (2.0 * reach, False)):
        agent.known[1] = KnownState(t, ref[0] + off_m, ref[1], 150.0, math.pi / 2)
        assert agent._noncooperative_near(t) is near, off_m
    agent.known[1] = KnownState(t, ref[0] + 0.5 * reach, ref[1], 150.0, math.pi / 2)
    agent.alive_ids = frozenset({1, 2, 3, 4, 5})
    assert not agent._noncooperative_near(t), "its agent alive: it gives way, no hold"


# --------------------------------------------------------------------------- sim


def crash_scenario(tmp: Path, uav: int, t_s: float, extra: str = "") -> Path:
    """The paper scenario with agent `uav` crashing at `t_s`, run to 70 s after the crash (at
    most the mission's 200 s): long enough for a loiter lap and the others to re-form."""
    path = tmp / f"crash{uav}_{t_s:g}.toml"
    duration = min(SC.duration_s, t_s + 70.0)
    text = re.sub(r"(?m)^duration_s = .*$", f"duration_s = {duration:.1f}", PAPER.read_text())
    path.write_text(text + f'\n[[events]]\nt_s = {t_s:.1f}\nevent = "agent_crash"\n'
                    f"id = {uav}\n" + extra)
    return path


@pytest.mark.parametrize(("uav", "t_s", "extra", "sense"), [
    # the lead, the EWR's jammer, at its station left of the course: it turns away from the
    # formation (counter-clockwise, -1); the next jammer's station lay on its loiter
    (1, 80.0, "", -1),
    # the lead's agent lost leading the ADR strobe, and UAV 3 at 80 s in the detour (left of
    # the course: counter-clockwise): both failed with the stations before the hold and the
    # way out (issue 27)
    (1, 140.0, "", 1),
    (3, 80.0, "", -1),
    # the left front, 1.4 km from no-fly zone 2 on its left, its broadcast blacked out too:
    # it must loiter clockwise (away from the zone) and the others predict that
    (3, 140.0, "\n[network]\n[[network.blackouts]]\nstart_s = 140.0\nend_s = 200.0\nid = 3\n", 1),
])  # every agent at 30, 80 and 140 s, with loss and latency too: docs/SITL.md (measured)
def test_sim_agent_crash_keeps_everyone_apart(tmp_path: Path, uav: int, t_s: float,
                                              extra: str, sense: int) -> None:
    scenario = crash_scenario(tmp_path, uav, t_s, extra)
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "formation_sitl_cli", "sim", str(scenario),
                        "--out", str(out), "--no-figures"], cwd=ROOT, capture_output=True,
                       text=True, timeout=900)
    assert p.returncode in (0, 4), p.stderr
    rep = json.loads((out / "report.json").read_text())
    print(f"agent {uav} crashes at {t_s:g} s {extra.strip()[:40]!r}:",
          {k: rep[k] for k in ("separation_violations", "separation_violations_nonmember",
                               "min_separation_m", "nfz_incursions", "comm_violations")})
    assert rep["deaths"] == [{"uav": uav, "process": f"agent{uav}", "k": round(t_s),
                              "at_sim_s": t_s, "reason": "agent_crash"}]
    assert rep["separation_violations"] == 0 and rep["nfz_incursions"] == 0
    assert rep["min_separation_m"] > SC.formation.d_safe_m
    rec = load_record(out / "trajectories.npz")
    col = list(rec.ids).index(uav)
    k0 = round(t_s / SC.dt_s)
    assert rec.alive[:, col].all(), "its vehicle is in the air, and counted, to the end"
    assert rec.acting[:k0, col].all() and not rec.acting[k0:, col].any()
    # its vehicle loiters: after the failsafe it stays within its loiter's reach
    x = rec.states[k0, col]
    radius = loiter_radius_m(VP, float(x[2]))
    later = rec.states[k0 + 2:, col, :2]
    d = np.hypot(later[:, 0] - x[0], later[:, 1] - x[1])
    assert d.max() < 2.2 * radius, d.max()
    # in the sense its place asks (away from the formation) unless that enters a zone
    on = rec.states[k0 + 40:, col]
    r_x_v = (on[:, 0] - x[0]) * np.sin(on[:, 3]) - (on[:, 1] - x[1]) * np.cos(on[:, 3])
    assert np.all(sense * r_x_v > 0), "clockwise" if sense > 0 else "counter-clockwise"
    # the others saw it leave: I6, or (inside a detour) a leave without a transition
    leaves = [tr for tr in rep["fsm_timeline"] if tr["event"] == "I6" and tr["t_s"] >= t_s]
    assert leaves or any(tr["to"] == "S5" and tr["t_s"] <= t_s for tr in rep["fsm_timeline"])


# --------------------------------------------------------------------------- loiter sense


def test_each_vehicle_loiters_away_from_the_formation_by_default(tmp_path: Path) -> None:
    # paper: the reference flies east from (2800, 8200); UAVs 3 and 5 start north of it (left)
    assert {v.id: v.loiter_direction for v in SC.vehicles} == {1: 1, 2: 1, 3: -1, 4: 1, 5: -1}
    text = PAPER.read_text().replace("id = 2\n", 'id = 2\nloiter = "ccw"\n', 1)
    path = tmp_path / "ccw.toml"
    path.write_text(text)
    assert load_scenario(path).vehicle(2).loiter_direction == -1
    path.write_text(PAPER.read_text().replace("id = 2\n", 'id = 2\nloiter = "left"\n', 1))
    p = subprocess.run([sys.executable, "-m", "formation_sitl_cli", "sim", str(path)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert "vehicles[1].loiter" in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_a_left_hand_vehicle_loiters_counter_clockwise_and_says_so() -> None:
    ap = Autopilot(AutopilotConfig.from_scenario(SC, 3))
    assert ap.params.fs_loiter_direction == -1
    ap.mode = GUIDED
    ap.advance_to(1.05)
    assert ap.mode == FAILSAFE and ap.loiter_direction == -1
    texts = [m.text for m in ap.take_announcements() if m.get_type() == "STATUSTEXT"]
    assert any(t.endswith(" ccw") for t in texts), texts
    heading0 = float(ap.state[3])
    ap.advance_to(40.0)
    # counter-clockwise: it has turned left (north of its easterly course)
    assert float(ap.state[3]) < heading0 - math.radians(20)


def test_the_agents_predict_a_silent_vehicle_in_its_declared_sense() -> None:
    agent = FormationAgent(SC, 1)
    x3 = (8700.0, 5000.0, 150.0, math.pi / 2)  # UAV 3, heading east, at t = 10 s
    agent.known[3] = KnownState(10.0, *x3)
    agent.alive_ids = frozenset({1, 2, 4, 5})
    times = 10.0 + SC.dt_s * np.arange(1, 41)
    track = agent.prediction.track(3, 10.0, times, {})
    assert track[-1, 0] > x3[0] + 300.0, "counter-clockwise from an easterly course: north"
    agent.known[2] = KnownState(10.0, 7700.0, 5000.0, 150.0, math.pi / 2)
    agent.alive_ids = frozenset({1, 4, 5})
    assert agent.prediction.track(2, 10.0, times, {})[-1, 0] < 7700.0 - 300.0  # cw: south
    # a broadcast's negative radius is counter-clockwise too
    agent.traffic[2] = Traffic(30.0, (100.0, 100.0, 150.0, 1.0), LoiterCircle(0.0, 0.0, -2578.0))
    flown = agent.prediction.track(2, 30.0, 30.0 + np.arange(1, 9.0), {})
    expect = loiter_track(np.array([100.0, 100.0, 150.0, 1.0]), (0.0, 0.0), 2578.0, 150.0,
                          VP, 8, -1)
    np.testing.assert_allclose(flown, expect)


def test_a_dead_agents_vehicle_is_planned_against_well_clear() -> None:
    agent = FormationAgent(SC, 1)
    agent.known[2] = KnownState(10.0, 7700.0, 5000.0, 150.0, math.pi / 2)
    agent.known[3] = KnownState(10.0, 8700.0, 5000.0, 150.0, math.pi / 2)
    agent.alive_ids = frozenset({1, 3, 4, 5})
    own = np.array([8200.0, 5000.0, 150.0, math.pi / 2])
    desired = np.tile(own, (SC.dmpc.horizon, 1))
    prob = agent._problem(10.0, own, desired, {})
    clearance = dict(zip((2, 3), prob.clearance().tolist(), strict=True))
    assert clearance == {2: SC.dmpc.noncooperative_clearance_m, 3: 0.0}
    assert SC.dmpc.noncooperative_clearance_m == 300.0


def test_the_loiter_turns_away_from_a_no_fly_zone() -> None:
    x = np.array([0.0, 0.0, 150.0, math.pi / 2])  # heading east
    radius = loiter_radius_m(VP, 150.0)
    north_zone = np.array([[radius + 2000.0, 1000.0, 2500.0]])  # north of it: to its left
    assert loiter_direction_clear_of(x, (0.0, 0.0), radius, 150.0, VP, north_zone, -1) == 1
    assert loiter_direction_clear_of(x, (0.0, 0.0), radius, 150.0, VP, -north_zone * [1, 1, -1],
                                     1) == -1  # the mirror: a zone to the south
    far = np.array([[1e6, 0.0, 1000.0]])
    for pref in (1, -1):
        assert loiter_direction_clear_of(x, (0.0, 0.0), radius, 150.0, VP, far, pref) == pref
        assert loiter_direction_clear_of(x, (0.0, 0.0), radius, 150.0, VP, np.zeros((0, 3)),
                                         pref) == pref


def test_the_sense_follows_the_place_its_agent_last_gave_it() -> None:
    """A UAV moved to the other side (slots reassigned, a jammer station) must loiter away
    from the formation from there: its agent sets FS_LOIT_DIR by its place, and the others
    predict it by the place in its newest plan's view."""
    from formation_core.plan import S3, FormationView, Plan

    agent = FormationAgent(SC, 1)
    members = frozenset(SC.ids)
    declared = FormationView(state=S3, members=members,
                             slots=((1, 0), (2, 1), (3, 2), (4, 3), (5, 4)))
    swapped = FormationView(state=S3, members=members,
                            slots=((1, 0), (2, 2), (3, 1), (4, 3), (5, 4)))
    # slot 1 is right of the course (cw), slot 2 left (ccw); the lead's slot is on it (cw)
    assert [agent.failsafe_sense(declared, i, 10.0) for i in (1, 2, 3)] == [1, 1, -1]
    assert [agent.failsafe_sense(swapped, i, 10.0) for i in (2, 3)] == [-1, 1]
    assert agent.failsafe_sense(FormationView(state=S3, members=members), 2, 10.0) is None
    # UAV 2's newest plan put it in the left-hand slot; then its agent went silent
    x2 = np.array([8700.0, 5000.0, 150.0, math.pi / 2])
    plan = Plan(sender=2, seq=9, t0_s=10.0, dt_s=SC.dt_s, state0=x2,
                states=np.tile(x2, (SC.dmpc.horizon, 1)), view=swapped)
    agent._merge(10.0, np.array([8200.0, 5000.0, 150.0, math.pi / 2]), {2: plan})
    agent.alive_ids = frozenset({1, 3, 4, 5})
    times = 10.0 + SC.dt_s * np.arange(1, 41)
    track = agent.prediction.track(2, 10.0, times, {})
    assert track[-1, 0] > x2[0] + 300.0, "counter-clockwise from an easterly course: north"
    # the vehicle takes the same sense from its FS_LOIT_DIR
    ap = Autopilot(AutopilotConfig.from_scenario(SC, 2))
    assert ap.params.fs_loiter_direction == 1
    assert ap.params.set("FS_LOIT_DIR", -1.0) is None
    ap.mode = GUIDED
    ap.advance_to(1.05)
    assert ap.mode == FAILSAFE and ap.loiter_direction == -1


def test_the_agent_keeps_fs_loit_dir_on_its_vehicle() -> None:
    """PARAM_SET FS_LOIT_DIR when the sense changes, before the setpoint; again every 2
    simulated seconds until the vehicle's PARAM_VALUE confirms it; then nothing more."""
    from clock.core import LockstepClock
    from engine.assembly import build_uavs
    from vehicle_sim.host import API

    uavs = build_uavs(SC, LockstepClock(SC), optimizer="rqpso", seed=1, compiled=True,
                      capture=False, timer=lambda: 0.0)
    u = uavs[2]
    agent = u.agent
    agent.handshake_done = True  # as after GUIDED

    def param_sets() -> list[float]:
        """What reached the vehicle (which then handles it): the PARAM_SET values."""
        batch = u.vehicle_end.recv_batch(1 << 30)
        got = [fr.msg.param_value for data, _ in batch
               for fr in split_datagram(data, mavlink.MAVLink(None))
               if fr.msg is not None and fr.msg.get_type() == "PARAM_SET"]
        u.fleet.on_datagrams(u.node, API, batch)
        return got

    assert agent.loiter_sense == 1  # UAV 2 starts right of the course
    agent._set_loiter_sense(1, 10.0)
    assert param_sets() == []  # unchanged: nothing to say
    agent._set_loiter_sense(-1, 11.0)
    u.vehicle_end._inbox.clear()  # that PARAM_SET is lost
    assert u.node.autopilot.params.fs_loiter_direction == 1
    agent._set_loiter_sense(-1, 12.0)
    assert param_sets() == []  # unconfirmed, but within the retry interval
    agent._set_loiter_sense(-1, 13.0)
    assert param_sets() == [-1.0]  # the retry
    assert u.node.autopilot.params.fs_loiter_direction == -1
    agent.feed()  # the vehicle's PARAM_VALUE
    assert agent.loiter_sense_confirmed
    agent._set_loiter_sense(-1, 20.0)
    assert param_sets() == []
    assert agent.stats.loiter_sense_sets == 2
    # someone else (a ground station) sets it later: its PARAM_VALUE is not fought
    ap = u.node.autopilot
    assert ap.params.set("FS_LOIT_DIR", 1.0) is None
    ap._announce.append(ap._param_value(ap.params.index("FS_LOIT_DIR")))
    u.node.flush_announcements()
    agent.feed()
    agent._set_loiter_sense(-1, 30.0)
    assert param_sets() == [] and ap.params.fs_loiter_direction == 1
