"""vehicle_sim's pure parts: autopilot, parameters, streams, mission, router (no sockets).

Messages go in as bytes (encoded by a stand-in ground station and decoded by the project's
codec) and come out as message objects.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from formation_core.scenario import load_scenario
from formation_core.vehicle import HEADING, SPEED, plant_advance
from vehicle_sim.autopilot import Autopilot, AutopilotConfig, advance_fleet
from vehicle_sim.messages import FAILSAFE, GUIDED, HOLD, Encoder, mavlink, split_datagram
from vehicle_sim.mission import MissionStore
from vehicle_sim.params import PARAMS
from vehicle_sim.router import Router
from vehicle_sim.streams import StreamSchedule

M = mavlink
ROOT = Path(__file__).resolve().parents[1]
SCENARIO = load_scenario(ROOT / "scenarios" / "paper.toml")
GCS = (255, 190)


def make(vid: int = 3) -> Autopilot:
    return Autopilot(AutopilotConfig.from_scenario(SCENARIO, vid))


def wire(msg: M.MAVLink_message, src: tuple[int, int] = GCS) -> M.MAVLink_message:
    """Through the codec: encoded by `src`, decoded as the vehicle does."""
    (fr,) = split_datagram(Encoder(*src).encode(msg), M.MAVLink(None))
    assert fr.msg is not None
    return fr.msg


def cmd(ap: Autopilot, command: int, *params: float, t: float | None = None,
        link: int = 0) -> list[M.MAVLink_message]:
    p = [*params, 0, 0, 0, 0, 0, 0, 0][:7]
    return ap.handle(wire(M.MAVLink_command_long_message(ap.sysid, 1, command, 0, *p)), link,
                     ap.t_s if t is None else t)


def ack_result(out: list[M.MAVLink_message], command: int) -> int:
    acks = [m for m in out if m.get_type() == "COMMAND_ACK"]
    assert len(acks) == 1 and acks[0].command == command
    assert (acks[0].target_system, acks[0].target_component) == GCS
    return int(acks[0].result)


def sp_local(ap: Autopilot, speed: float, heading_deg: float, mask: int = 2503,
             frame: int = M.MAV_FRAME_LOCAL_NED, t: float | None = None,
             yaw: float | None = None) -> None:
    h = math.radians(heading_deg)
    msg = M.MAVLink_set_position_target_local_ned_message(
        0, ap.sysid, 1, frame, mask, 0, 0, 0, speed * math.cos(h), speed * math.sin(h), 0,
        0, 0, 0, h if yaw is None else yaw, 0)
    assert ap.handle(wire(msg, (ap.sysid, 191)), 1, ap.t_s if t is None else t) == []


def texts(ap: Autopilot) -> list[str]:
    return [m.text for m in ap.take_announcements() if m.get_type() == "STATUSTEXT"]


def guided(ap: Autopilot) -> None:
    assert ack_result(cmd(ap, M.MAV_CMD_DO_SET_MODE, 1, GUIDED), 176) == M.MAV_RESULT_ACCEPTED
    assert ap.mode == GUIDED


# --------------------------------------------------------------------------- setpoints


def test_initial_state_from_scenario() -> None:
    ap = make(3)
    init = SCENARIO.vehicle(3)
    assert ap.state.tolist() == [init.north_m, init.east_m, init.speed_mps,
                                 pytest.approx(math.radians(init.heading_deg))]
    assert ap.mode == HOLD and ap.armed


def test_velocity_yaw_setpoint_follows_the_formation_core_plant() -> None:
    ap = make()
    guided(ap)
    x0 = ap.state.copy()
    sp_local(ap, 180.0, 104.0)
    cmd_u = ap.cmd.copy()  # float32 on the wire
    np.testing.assert_allclose(cmd_u, [180.0, math.radians(104.0)], atol=1e-4)
    h = ap.h_s
    for k in range(1, 241):  # 12 s, a setpoint every 0.2 s (keeps the failsafe away)
        if k % 4 == 0:
            sp_local(ap, 180.0, 104.0)
        ap.advance_to(k * h)
        expect = plant_advance(x0, cmd_u, ap.params.vehicle, k * h, h)
        np.testing.assert_allclose(ap.state, expect, rtol=0, atol=1e-9)
    # rate-limited at 5 deg/s while the error exceeds tau * rate = 10 deg, then the 2 s lag
    assert math.degrees(ap.state[HEADING]) == pytest.approx(104.0, abs=0.2)
    assert ap.state[SPEED] == pytest.approx(180.0, abs=0.5)


def test_velocity_only_setpoint_uses_the_course() -> None:
    ap = make()
    guided(ap)
    sp_local(ap, 150.0, 95.0, mask=3527, yaw=math.radians(10.0))  # yaw ignored
    assert ap.cmd[0] == pytest.approx(150.0)
    assert math.degrees(ap.cmd[1]) == pytest.approx(95.0)


def test_global_int_setpoint() -> None:
    ap = make()
    guided(ap)
    h = math.radians(85.0)
    msg = M.MAVLink_set_position_target_global_int_message(
        0, ap.sysid, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 2503, 0, 0, 0,
        130 * math.cos(h), 130 * math.sin(h), 0, 0, 0, 0, h, 0)
    ap.handle(wire(msg), 0, 0.0)
    assert ap.cmd.tolist() == [pytest.approx(130.0, abs=1e-4), pytest.approx(h, abs=1e-6)]
    assert ap.counters.sp_accepted == 1


def test_other_masks_and_frames_are_ignored_counted_and_said_once() -> None:
    ap = make()
    guided(ap)
    ap.take_announcements()
    before = ap.cmd.copy()
    for _ in range(3):
        sp_local(ap, 190.0, 100.0, mask=0)
        sp_local(ap, 190.0, 100.0, mask=3576)  # position only
    sp_local(ap, 190.0, 100.0, frame=M.MAV_FRAME_BODY_NED)
    assert ap.counters.sp_ignored_mask == 6 and ap.counters.sp_ignored_frame == 1
    said = texts(ap)
    assert sum("type_mask 0 " in s for s in said) == 1
    assert sum("type_mask 3576" in s for s in said) == 1
    assert ap.cmd.tolist() == before.tolist()


def test_non_finite_setpoints_are_ignored() -> None:
    ap = make()
    guided(ap)
    before = ap.cmd.copy()
    sp_local(ap, 150.0, 100.0, yaw=math.nan)
    assert ap.counters.sp_bad_value == 1 and ap.cmd.tolist() == before.tolist()


def test_setpoints_at_a_limit_are_not_reported_as_clamped() -> None:
    # an agent commanding exactly v_max and the heading bound: float32 on the wire makes
    # them 200.00001 m/s or 80.000004 deg; clamped silently, not reported, not counted
    ap = make()
    guided(ap)
    ap.take_announcements()
    for speed, heading in ((200.0, 80.0), (100.0, 110.0), (200.0, 110.0)):
        sp_local(ap, speed, heading)
    assert ap.counters.sp_clamped == 0 and texts(ap) == []
    assert ap.cmd[0] == pytest.approx(200.0) and ap.cmd[0] <= 200.0
    sp_local(ap, 200.01, 95.0)  # beyond the wire's rounding: a real clamp
    assert ap.counters.sp_clamped == 1


def test_out_of_range_setpoints_are_clamped_and_reported() -> None:
    ap = make()
    guided(ap)
    ap.take_announcements()
    sp_local(ap, 260.0, 130.0)  # paper limits: v <= 200, heading 80..110
    assert ap.cmd[0] == 200.0 and math.degrees(ap.cmd[1]) == pytest.approx(110.0)
    said = texts(ap)
    assert any("clamped to 200.0 m/s" in s for s in said)
    assert any("clamped to 110.0 deg" in s for s in said)
    sp_local(ap, 20.0, 60.0)  # again within a second: clamped, counted, not said again
    assert ap.cmd[0] == 100.0 and math.degrees(ap.cmd[1]) == pytest.approx(80.0)
    assert ap.counters.sp_clamped == 2 and texts(ap) == []


def test_setpoints_are_refused_outside_guided() -> None:
    ap = make()
    before = ap.cmd.copy()
    sp_local(ap, 180.0, 100.0)
    assert ap.counters.sp_not_guided == 1 and ap.cmd.tolist() == before.tolist()
    out = cmd(ap, M.MAV_CMD_GUIDED_CHANGE_SPEED, 0, 180.0)
    assert ack_result(out, 43000) == M.MAV_RESULT_DENIED


# --------------------------------------------------------------------------- failsafe


def test_failsafe_after_timeout_loiters_and_resumes() -> None:
    ap = make()
    guided(ap)
    sp_local(ap, 180.0, 108.0, t=0.0)
    ap.advance_to(0.95)
    assert ap.mode == GUIDED
    ap.advance_to(1.0)
    assert ap.mode == GUIDED  # the step that starts at 1.0 s checks it
    ap.advance_to(1.05)
    assert ap.mode == FAILSAFE and ap.counters.failsafe == 1
    assert ap.loiter is not None
    cn, ce, _, speed = ap.loiter  # about where the setpoints stopped, at the speed then
    assert math.hypot(ap.state[0] - cn, ap.state[1] - ce) < speed * 0.06
    assert speed < 180.0 and ap.cmd[0] == speed
    assert any("FAILSAFE" in s and "loiter" in s for s in texts(ap))
    chi_fs = float(ap.state[HEADING])
    ap.advance_to(5.0)  # it nearly holds its course at first (out from the loiter's centre)
    assert abs(ap.state[HEADING] - chi_fs) < math.radians(6.0)
    ap.advance_to(15.0)
    # into the loiter: UAV 3 starts left of the reference course, so counter-clockwise
    assert ap.loiter_direction == -1 and ap.state[HEADING] < chi_fs - math.radians(15.0)
    sp_local(ap, 150.0, 95.0, t=15.0)
    assert ap.mode == GUIDED and any("resumed" in s for s in texts(ap))


def test_failsafe_timeout_is_a_parameter_and_zero_disables_it() -> None:
    ap = make()
    ap.handle(wire(M.MAVLink_param_set_message(3, 1, b"FS_SP_TIMEOUT", 2.5, 9)), 0, 0.0)
    guided(ap)
    ap.advance_to(2.45)
    assert ap.mode == GUIDED
    ap.advance_to(2.6)
    assert ap.mode == FAILSAFE
    ap.handle(wire(M.MAVLink_param_set_message(3, 1, b"FS_SP_TIMEOUT", 0.0, 9)), 0, ap.t_s)
    guided(ap)
    ap.advance_to(60.0)
    assert ap.mode == GUIDED


# --------------------------------------------------------------------------- commands


def test_every_command_is_acked_and_unknown_ones_unsupported() -> None:
    ap = make()
    for c in (0, 1, 16, 20, 22, 31010, 43001, 65535):
        assert ack_result(cmd(ap, c), c) == M.MAV_RESULT_UNSUPPORTED
    assert ap.counters.cmd_unsupported == 8
    ci = M.MAVLink_command_int_message(3, 1, 0, 176, 0, 0, 1, GUIDED, 0, 0, 0, 0, 0)
    assert ack_result(ap.handle(wire(ci), 0, 0.0), 176) == M.MAV_RESULT_ACCEPTED


def test_set_mode_semantics() -> None:
    ap = make()
    assert ack_result(cmd(ap, 176, 0, GUIDED), 176) == M.MAV_RESULT_DENIED  # no custom flag
    assert ack_result(cmd(ap, 176, 1, FAILSAFE), 176) == M.MAV_RESULT_DENIED
    assert ack_result(cmd(ap, 176, 1, 2), 176) == M.MAV_RESULT_DENIED  # not a mode here
    assert ack_result(cmd(ap, 176, 1, math.nan), 176) == M.MAV_RESULT_DENIED
    assert ap.mode == HOLD
    guided(ap)
    assert ack_result(cmd(ap, 176, 1, HOLD), 176) == M.MAV_RESULT_ACCEPTED and ap.mode == HOLD
    sm = M.MAVLink_set_mode_message(3, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
    assert ack_result(ap.handle(wire(sm), 0, 0.0), 11) == M.MAV_RESULT_ACCEPTED
    assert ap.mode == GUIDED


def test_mode_numbers_read_as_arduplane_names_in_pymavlink() -> None:
    # MAVProxy names a fixed-wing's custom_mode by ArduPlane's table: the names must be true
    from pymavlink import mavutil

    names = {mode: mavutil.mode_string_v10(wire(M.MAVLink_heartbeat_message(
        M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_GENERIC, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        mode, M.MAV_STATE_ACTIVE, 3), (3, 1))) for mode in (HOLD, GUIDED, FAILSAFE)}
    assert names == {HOLD: "CRUISE", GUIDED: "GUIDED", FAILSAFE: f"Mode({FAILSAFE})"}


def test_ftp_requests_are_refused_at_once() -> None:
    ap = make()
    before = ap.counters.handled
    # OpenFileRO "@PARAM/param.pck" (what MAVProxy's parameter download sends first), seq 7
    header = (7).to_bytes(2, "little") + bytes([42, 4, 16, 0, 0, 0]) + bytes(4)
    req = M.MAVLink_file_transfer_protocol_message(
        0, 3, 1, list((header + b"@PARAM/param.pck").ljust(251, b"\0")))
    (nak,) = ap.handle(wire(req), 0, 0.0)
    assert nak.get_type() == "FILE_TRANSFER_PROTOCOL"
    assert (nak.target_system, nak.target_component) == GCS
    body = bytes(wire(nak, (3, 1)).payload)
    seq, session, opcode, size, req_opcode = int.from_bytes(body[:2], "little"), *body[2:6]
    assert (seq, session, opcode, size, req_opcode, body[12]) == (8, 42, 129, 1, 4, 7)
    assert ap.counters.handled == before + 1
    # a reply (ACK/NAK) is never answered
    assert ap.handle(wire(nak), 0, 0.0) == []
    assert ap.handle(wire(M.MAVLink_file_transfer_protocol_message(0, 3, 1, [0] * 251)), 0,
                     0.0) != []  # opcode 0 (None) is still a request: NAK
    assert ap.mode == HOLD and ap.state.tolist()[2] == SCENARIO.vehicle(3).speed_mps


def test_arm_disarm() -> None:
    ap = make()
    assert ack_result(cmd(ap, 400, 1), 400) == M.MAV_RESULT_ACCEPTED and ap.armed
    assert ack_result(cmd(ap, 400, 0), 400) == M.MAV_RESULT_DENIED and ap.armed
    guided(ap)
    assert ack_result(cmd(ap, 400, 0, 21196), 400) == M.MAV_RESULT_ACCEPTED
    assert not ap.armed and ap.mode == HOLD
    assert ack_result(cmd(ap, 176, 1, GUIDED), 176) == M.MAV_RESULT_DENIED
    assert ack_result(cmd(ap, 400, 1), 400) == M.MAV_RESULT_ACCEPTED and ap.armed


def test_guided_commands_and_change_speed() -> None:
    ap = make()
    out = cmd(ap, M.MAV_CMD_DO_CHANGE_SPEED, 0, 170.0)  # in HOLD: the held speed
    assert ack_result(out, 178) == M.MAV_RESULT_ACCEPTED and ap.cmd[0] == 170.0
    guided(ap)
    assert ack_result(cmd(ap, 43000, 0, 250.0), 43000) == M.MAV_RESULT_ACCEPTED
    assert ap.cmd[0] == 200.0 and ap.counters.sp_clamped == 1
    assert any("clamped to 200.0" in s for s in texts(ap))
    assert ack_result(cmd(ap, 43002, 0, 100.0), 43002) == M.MAV_RESULT_ACCEPTED
    assert math.degrees(ap.cmd[1]) == pytest.approx(100.0)
    assert ack_result(cmd(ap, 43002, 7, 100.0), 43002) == M.MAV_RESULT_DENIED
    assert ack_result(cmd(ap, 43000, 0, math.inf), 43000) == M.MAV_RESULT_DENIED
    assert ack_result(cmd(ap, 178, 0, -1.0), 178) == M.MAV_RESULT_ACCEPTED
    assert ap.cmd[0] == 200.0


def test_request_message_and_intervals() -> None:
    ap = make()
    out = cmd(ap, M.MAV_CMD_REQUEST_MESSAGE, 148)
    assert ack_result(out, 512) == M.MAV_RESULT_ACCEPTED
    (ver,) = [m for m in out if m.get_type() == "AUTOPILOT_VERSION"]
    assert ver.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 and ver.uid == 3
    out = cmd(ap, 512, M.MAVLINK_MSG_ID_HOME_POSITION)
    assert [m.get_type() for m in out] == ["COMMAND_ACK", "HOME_POSITION"]
    assert ack_result(cmd(ap, 512, 9999), 512) == M.MAV_RESULT_DENIED
    out = cmd(ap, 511, M.MAVLINK_MSG_ID_ATTITUDE, 250_000, link=1)
    assert ack_result(out, 511) == M.MAV_RESULT_ACCEPTED
    assert ap.streams[1].interval_s(M.MAVLINK_MSG_ID_ATTITUDE) == 0.25
    assert ap.streams[0].interval_s(M.MAVLINK_MSG_ID_ATTITUDE) == 0.1  # per link
    out = cmd(ap, 510, M.MAVLINK_MSG_ID_ATTITUDE, link=1)
    (mi,) = [m for m in out if m.get_type() == "MESSAGE_INTERVAL"]
    assert (mi.message_id, mi.interval_us) == (30, 250_000)
    assert ack_result(cmd(ap, 511, 0, 100_000), 511) == M.MAV_RESULT_DENIED  # heartbeat


def test_counters_on_demand() -> None:
    ap = make()
    cmd(ap, 12345)
    ap.take_announcements()
    assert ack_result(cmd(ap, M.MAV_CMD_USER_2), 31011) == M.MAV_RESULT_ACCEPTED
    said = " ".join(texts(ap))
    assert "cmd_unsupported=1" in said and "commands=2" in said


def test_timesync_answer() -> None:
    ap = make()
    (r,) = ap.handle(wire(M.MAVLink_timesync_message(0, 123456789)), 0, 2.5)
    assert (r.tc1, r.ts1) == (2_500_000_000, 123456789)
    assert ap.handle(wire(M.MAVLink_timesync_message(5, 1)), 0, 2.5) == []


# --------------------------------------------------------------------------- parameters


def test_param_list_read_and_set_change_the_plant() -> None:
    ap = make()
    out = ap.handle(wire(M.MAVLink_param_request_list_message(3, 1)), 0, 0.0)
    assert [m.param_index for m in out] == list(range(len(PARAMS)))
    assert {m.param_count for m in out} == {len(PARAMS)}
    assert all(len(m.param_id) <= 16 for m in out)
    (r,) = ap.handle(wire(M.MAVLink_param_request_read_message(3, 1, b"LIM_DHDG_MAX", -1)), 0, 0)
    assert r.param_value == pytest.approx(5.0) and r.param_index == 4
    (r,) = ap.handle(wire(M.MAVLink_param_request_read_message(3, 1, b"", 2)), 0, 0)
    assert r.param_id == "LIM_V_MAX"
    assert ap.handle(wire(M.MAVLink_param_request_read_message(3, 1, b"NOPE", -1)), 0, 0) == []

    ap.handle(wire(M.MAVLink_param_set_message(3, 1, b"LIM_DHDG_MAX", 10.0, 9)), 0, 0.0)
    (pv,) = [m for m in ap.take_announcements() if m.get_type() == "PARAM_VALUE"]
    assert pv.param_value == 10.0 and pv.param_id == "LIM_DHDG_MAX"
    assert ap.params.vehicle.dheading_max_rps == pytest.approx(math.radians(10.0))
    # the plant turns at the new rate: heading bounds off, 60 deg of turn
    ap.handle(wire(M.MAVLink_param_set_message(3, 1, b"LIM_HDG_EN", 0, 6)), 0, 0.0)
    ap.handle(wire(M.MAVLink_param_set_message(3, 1, b"LAG_ALPHA_HDG", 0.05, 9)), 0, 0.0)
    guided(ap)
    sp_local(ap, 152.0, 150.0)
    h0 = ap.state[HEADING]
    ap.advance_to(0.5)
    assert math.degrees(ap.state[HEADING] - h0) == pytest.approx(5.0, abs=0.01)


def test_param_set_refusals_keep_the_value() -> None:
    ap = make()
    for name, value in ((b"LIM_V_MIN", 250.0), (b"SYSID_THISMAV", 9.0),
                        (b"LIM_DV_MAX", math.nan), (b"LIM_HDG_MAX", 500.0)):
        ap.handle(wire(M.MAVLink_param_set_message(3, 1, name, value, 9)), 0, 0.0)
        out = ap.take_announcements()
        (pv,) = [m for m in out if m.get_type() == "PARAM_VALUE"]
        assert pv.param_value == ap.params.value(name.decode()) != value
        assert any(m.get_type() == "STATUSTEXT" for m in out)
    assert ap.counters.param_rejected == 4
    assert ap.params.vehicle.v_min_mps == 100.0


# --------------------------------------------------------------------------- fleet


def test_fleet_advance_equals_one_by_one() -> None:
    a, b = [make(i) for i in (1, 2)], [make(i) for i in (1, 2)]
    for ap in (*a, *b):
        guided(ap)
        sp_local(ap, 170.0, 100.0 if ap.sysid == 1 else 85.0)
    advance_fleet(a, 0.9)
    for ap in b:
        ap.advance_to(0.9)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x.state, y.state, atol=1e-12)


# --------------------------------------------------------------------------- streams


def test_stream_schedule_grid_and_skips() -> None:
    s = StreamSchedule(min_interval_s=0.05)
    assert M.MAVLINK_MSG_ID_HEARTBEAT in s.due(0.0)
    assert s.due(0.05) == []
    assert set(s.due(0.1)) == {30, 32, 33, 74}
    assert s.due(0.1) == []
    late = s.due(0.35)  # late wake: one message each, back on the grid
    assert late.count(33) == 1
    assert s.next_due_s() == pytest.approx(0.4)
    assert s.set_interval(33, 1000.0, 0.35) is None  # 1 ms asked, physics step granted
    assert s.interval_s(33) == 0.05
    assert s.set_interval(33, -1, 0.35) is None and s.interval_s(33) is None
    assert s.set_interval(33, 0, 0.35) is None and s.interval_s(33) == 0.1
    assert s.set_interval(148, 1e6, 0.0) is not None


# --------------------------------------------------------------------------- mission


def test_mission_upload_download_clear() -> None:
    ms = MissionStore()
    (r,) = ms.handle(wire(M.MAVLink_mission_request_list_message(3, 1, 0)), GCS)
    assert r.get_type() == "MISSION_COUNT" and r.count == 0
    (r,) = ms.handle(wire(M.MAVLink_mission_count_message(3, 1, 2, 0)), GCS)
    assert r.get_type() == "MISSION_REQUEST_INT" and r.seq == 0
    item = M.MAVLink_mission_item_int_message(3, 1, 0, 6, 16, 0, 1, 0, 0, 0, 0,
                                              474000000, 85000000, 100.0, 0)
    (r,) = ms.handle(wire(item), GCS)
    assert r.get_type() == "MISSION_REQUEST_INT" and r.seq == 1
    (r,) = ms.handle(wire(item), GCS)  # duplicate seq 0: asked again for 1
    assert r.seq == 1
    item.seq = 1
    (r,) = ms.handle(wire(item), GCS)
    assert r.get_type() == "MISSION_ACK" and r.type == M.MAV_MISSION_ACCEPTED
    assert ms.count() == 2
    (r,) = ms.handle(wire(M.MAVLink_mission_request_int_message(3, 1, 1, 0)), GCS)
    assert r.get_type() == "MISSION_ITEM_INT" and (r.seq, r.x, r.y) == (1, 474000000, 85000000)
    (r,) = ms.handle(wire(M.MAVLink_mission_request_int_message(3, 1, 5, 0)), GCS)
    assert r.type == M.MAV_MISSION_INVALID_SEQUENCE
    (r,) = ms.handle(wire(M.MAVLink_mission_count_message(3, 1, 60000, 0)), GCS)
    assert r.type == M.MAV_MISSION_NO_SPACE
    (r,) = ms.handle(wire(M.MAVLink_mission_clear_all_message(3, 1, 0)), GCS)
    assert r.type == M.MAV_MISSION_ACCEPTED and ms.count() == 0


# --------------------------------------------------------------------------- router


def test_router_rules() -> None:
    gcs_link, api_link = 0, 1
    r = Router(3, 1, 2, companion_link=api_link)
    # broadcast / no target: local and to the other link
    assert r.route(gcs_link, None).forward == (api_link,) and r.route(gcs_link, None).local
    assert r.route(api_link, (0, 0)).forward == (gcs_link,)
    # for us only
    assert r.route(gcs_link, (3, 1)) == r.route(gcs_link, (3, 1)).__class__(local=True)
    # to the agent before it was heard: the companion link by default
    assert r.route(gcs_link, (3, 191)).forward == (api_link,)
    assert not r.route(gcs_link, (3, 191)).local
    # component broadcast of our system: local and to the agent's link
    rt = r.route(gcs_link, (3, 0))
    assert rt.local and rt.forward == (api_link,)
    # agent answering a ground station not heard yet: upstream
    assert r.route(api_link, (255, 190)).forward == (gcs_link,)
    # another system from the GCS side, never heard: dropped as a wrong target
    rt = r.route(gcs_link, (7, 1))
    assert rt.wrong_target and not rt.local and rt.forward == ()
    r.learn(gcs_link, 255, 190)
    r.learn(api_link, 3, 191)
    assert r.route(api_link, (255, 190)).forward == (gcs_link,)
    assert r.route(gcs_link, (255, 190)).wrong_target  # never back out of its own link
    r.learn(api_link, 7, 1)
    assert r.route(gcs_link, (7, 1)).forward == (api_link,)
    r.learn(gcs_link, 3, 1)  # our own identity is never learned
    assert r.link_of(3, 1) is None
