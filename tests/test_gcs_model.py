"""The live-view model and its off-screen rendering, fed synthetic MAVLink (no sockets)."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from formation_core.geometry import ned_to_geodetic
from formation_core.scenario import load_scenario
from gcs.link import Codec
from gcs.model import GcsModel, link_state
from gcs.view import render_text
from wire.telemetry import parse_fsm_text

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"


@pytest.fixture(scope="module")
def paper():
    return load_scenario(PAPER)


def wire(msg: mavlink2.MAVLink_message, sysid: int, compid: int) -> mavlink2.MAVLink_message:
    """Encode and decode, so the model sees exactly what the link would hand it."""
    (out,) = Codec().decode(Codec(sysid, compid).encode(msg))
    return out


def vehicle_hb(sysid: int) -> mavlink2.MAVLink_message:
    return wire(mavlink2.MAVLink_heartbeat_message(
        mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_GENERIC, 137, 2, 4, 3), sysid, 1)


def agent_hb(sysid: int, fsm: int) -> mavlink2.MAVLink_message:
    return wire(mavlink2.MAVLink_heartbeat_message(
        mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, fsm, 4, 3),
        sysid, 191)


def gpi(sysid: int, scen, north: float, east: float, speed: float = 150.0,
        hdg_deg: float = 90.0, t_s: float = 1.0) -> mavlink2.MAVLink_message:
    lat, lon = ned_to_geodetic(scen.origin.lat_deg, scen.origin.lon_deg, north, east)
    h = math.radians(hdg_deg)
    return wire(mavlink2.MAVLink_global_position_int_message(
        int(t_s * 1000), round(float(lat) * 1e7), round(float(lon) * 1e7), 0, 0,
        int(speed * math.cos(h) * 100), int(speed * math.sin(h) * 100), 0, int(hdg_deg * 100)),
        sysid, 1)


def nvi(sysid: int, name: str, value: int) -> mavlink2.MAVLink_message:
    return wire(mavlink2.MAVLink_named_value_int_message(0, name.encode(), value), sysid, 191)


def nvf(sysid: int, name: str, value: float) -> mavlink2.MAVLink_message:
    return wire(mavlink2.MAVLink_named_value_float_message(0, name.encode(), value), sysid, 191)


def text(sysid: int, s: str, compid: int = 191, severity: int = 5) -> mavlink2.MAVLink_message:
    return wire(mavlink2.MAVLink_statustext_message(severity, s.encode()), sysid, compid)


def test_parse_fsm_text() -> None:
    assert parse_fsm_text("FSM S2>S3 I2 t=12.0") == (2, 3, 2, 12.0)
    assert parse_fsm_text("FSM S3>S1 I9 t=104.5") == (3, 1, 9, 104.5)
    assert parse_fsm_text("FSM S3>S1 I9") is None
    assert parse_fsm_text("FSM S6>S1 I9 t=1") is None
    assert parse_fsm_text("failsafe: no setpoint") is None


def test_link_state_thresholds() -> None:
    assert link_state(None) == "NONE"
    assert link_state(1.5) == "OK"
    assert link_state(1.6) == "STALE"
    assert link_state(3.5) == "STALE"
    assert link_state(3.6) == "LOST"


def test_discovery_by_heartbeat_and_fsm_from_agent(paper) -> None:
    m = GcsModel()
    assert m.uav_ids() == []
    m.feed(gpi(2, paper, 100.0, 200.0), 0.0)  # data before discovery are kept, not listed
    assert m.uav_ids() == []
    ev = m.feed(vehicle_hb(2), 0.1)
    assert [e.kind for e in ev] == ["vehicle"]
    assert m.uav_ids() == [2]
    assert m.rows(0.2)[0].fsm_state is None
    ev = m.feed(agent_hb(2, 3), 0.2)
    assert [e.kind for e in ev] == ["agent"]
    assert m.rows(0.3)[0].fsm_state == 3
    m.feed(nvi(2, "FSM", 4), 0.4)  # NAMED_VALUE_INT FSM also moves it
    assert m.rows(0.5)[0].fsm_state == 4
    assert m.rows(0.5)[0].fsm_name == "S4"
    # a GCS heartbeat (QGC beside us) is not a UAV
    m.feed(wire(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 255, 190), 0.5)
    m.feed(wire(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 254, 190), 0.5)
    assert m.uav_ids() == [2]
    assert (254, 190) in m.other_gcs


def test_position_speed_heading_role_setpoint(paper) -> None:
    m = GcsModel(paper)
    m.feed(vehicle_hb(1), 0.0)
    m.feed(gpi(1, paper, 8200.0, 3800.0, speed=152.0, hdg_deg=95.0), 0.0)
    m.feed(nvi(1, "ROLE", 0b10), 0.0)
    m.feed(nvi(1, "SLOT", 3), 0.0)
    m.feed(wire(mavlink2.MAVLink_position_target_local_ned_message(
        0, 1, 3527, 0, 0, 0, 0.0, 160.0, 0, 0, 0, 0, 0, 0), 1, 1), 0.0)
    r = m.rows(0.1)[0]
    assert r.north_m == pytest.approx(8200.0, abs=0.5)
    assert r.east_m == pytest.approx(3800.0, abs=0.5)
    assert r.speed_mps == pytest.approx(152.0, abs=0.1)
    assert r.heading_deg == pytest.approx(95.0, abs=0.01)
    assert r.role_text == "jam ADR1"  # bit 1 = second radar = the paper's ADR (EWRs first)
    assert r.slot == 3
    assert (r.setpoint_source, r.setpoint_speed_mps) == ("vehicle", pytest.approx(160.0))
    assert r.setpoint_heading_deg == pytest.approx(90.0)  # yaw ignored: course of v
    m.feed(nvf(1, "VCMD", 170.0), 0.2)
    m.feed(nvf(1, "HDGCMD", 100.0), 0.2)
    r = m.rows(0.3)[0]
    assert (r.setpoint_source, r.setpoint_speed_mps) == ("agent", pytest.approx(170.0))
    assert r.setpoint_heading_deg == pytest.approx(100.0)
    assert m.rows(10.0)[0].setpoint_source == "vehicle"  # the agent's command went stale


def test_link_state_ages_like_qgc() -> None:
    m = GcsModel()
    m.feed(vehicle_hb(3), 10.0)
    m.feed(agent_hb(3, 1), 10.0)
    assert m.rows(11.0)[0].link == "OK"
    assert [e.kind for e in m.tick(11.0)] == []
    assert m.rows(12.0)[0].link == "STALE"
    assert [e.text for e in m.tick(12.0)] == ["UAV 3: link STALE"]
    row = m.rows(14.0)[0]
    assert (row.link, row.agent_link) == ("LOST", "LOST")
    assert row.heartbeat_age_s == pytest.approx(4.0)
    assert [e.text for e in m.tick(14.0)] == ["UAV 3: link LOST"]
    m.feed(vehicle_hb(3), 14.5)
    assert m.rows(14.6)[0].link == "OK"
    assert m.rows(14.6)[0].agent_link == "LOST"
    assert [e.text for e in m.tick(14.6)] == ["UAV 3: link OK"]


def test_separation_and_comm_alarms(paper) -> None:
    m = GcsModel(paper)  # d_safe 500 m, d_com 2000 m, comm = connected
    for vid in (1, 2, 3):
        m.feed(vehicle_hb(vid), 0.0)
    m.feed(gpi(1, paper, 0.0, 0.0), 0.0)
    m.feed(gpi(2, paper, 0.0, 1000.0), 0.0)
    m.feed(gpi(3, paper, 0.0, 2500.0), 0.0)
    f = m.formation(0.1)
    assert f.n == 3
    assert f.min_separation_m == pytest.approx(1000.0, abs=1.0)
    assert f.max_pair_distance_m == pytest.approx(2500.0, abs=1.0)
    assert f.max_pair == (1, 3)
    assert f.connected is True  # 1-2 and 2-3 are within 2 km
    assert f.alarms == ()
    m.feed(gpi(3, paper, 0.0, 1300.0), 0.2)  # 300 m from UAV2: too close
    f = m.formation(0.3)
    assert f.separation_alarm and f.min_pair == (2, 3)
    assert [e.kind for e in m.tick(0.3)] == ["alarm"]
    m.feed(gpi(3, paper, 0.0, 6000.0), 0.4)  # far away: the link graph splits
    f = m.formation(0.5)
    assert f.connected is False and f.comm_alarm and not f.separation_alarm
    # a LOST vehicle no longer counts
    assert m.formation(5.0).n == 0
    # all_pairs: the pair distance itself is the alarm
    m2 = GcsModel(d_safe_m=500.0, d_com_m=2000.0, comm="all_pairs")
    for vid, east in ((1, 0.0), (2, 1500.0), (3, 3000.0)):
        m2.feed(vehicle_hb(vid), 0.0)
        m2.feed(wire(mavlink2.MAVLink_local_position_ned_message(
            0, 0.0, east, 0, 0, 0, 0), vid, 1), 0.0)
    f2 = m2.formation(0.1)
    assert f2.connected is True and f2.comm_alarm


def test_statustext_and_transitions() -> None:
    m = GcsModel(max_statustexts=3)
    m.feed(vehicle_hb(2), 0.0)
    ev = m.feed(text(2, "FSM S2>S3 I2 t=12.0"), 0.1)
    assert [e.kind for e in ev] == ["transition"]
    assert m.rows(0.2)[0].fsm_state == 3
    (tr,) = m.transitions
    assert (tr.t_s, tr.uav, tr.from_state, tr.to_state, tr.event) == (12.0, 2, 2, 3, 2)
    ev = m.feed(text(2, "failsafe: no setpoint", compid=1, severity=4), 0.2)
    assert ev[0].kind == "statustext" and "[2/1] WARN failsafe" in ev[0].text
    for k in range(4):
        m.feed(text(2, f"note {k}"), 0.3 + k)
    assert [s.text for s in m.statustexts] == ["note 1", "note 2", "note 3"]
    assert {(s.sysid, s.compid) for s in m.statustexts} == {(2, 191)}


def test_ack_recorded() -> None:
    m = GcsModel()
    m.feed(vehicle_hb(4), 0.0)
    ev = m.feed(wire(mavlink2.MAVLink_command_ack_message(31010, 0, 0, 0, 255, 190), 4, 191), 0.1)
    assert ev[0].kind == "ack" and "ACCEPTED" in ev[0].text
    assert m.acks[-1].result_name == "ACCEPTED"


def test_view_off_screen_lists_every_uav_with_its_fsm_state(paper) -> None:
    m = GcsModel(paper)
    states = {1: 3, 2: 3, 3: 2, 4: 4, 5: 1}
    for vid, fsm in states.items():
        m.feed(vehicle_hb(vid), 0.0)
        m.feed(agent_hb(vid, fsm), 0.0)
        m.feed(gpi(vid, paper, 8000.0 + 400 * vid, 3000.0 + 100 * vid), 0.0)
    m.feed(text(1, "FSM S2>S3 I2 t=12.0"), 0.0)
    out = render_text(m, 0.5, width=180)
    for vid, fsm in states.items():
        assert re.search(rf"│\s*{vid} │ S{fsm} ", out), f"UAV {vid} / S{fsm} not in:\n{out}"
    assert "FSM S2>S3 I2 t=12.0" in out
    assert "min separation" in out and "d_safe 500 m" in out
    assert "5 UAV(s)" in out


def test_view_lists_scenario_uavs_not_heard_yet(paper) -> None:
    m = GcsModel(paper)
    out = render_text(m, 0.0)
    assert m.uav_ids() == [1, 2, 3, 4, 5]
    assert out.count("NONE") >= 5
