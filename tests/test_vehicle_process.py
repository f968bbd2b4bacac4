"""A real `formation-sitl vehicle` process on loopback, seen by pymavlink-codec clients.

Bars of issue 3: identity and position of vehicle 3, the parameter list, AUTOPILOT_VERSION,
an ACK for every command, routing to and from the agent, setpoints against the model, and
the setpoint-loss failsafe. Ports are chosen free at test time.
"""

from __future__ import annotations

import itertools
import math
import signal
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from formation_core.geometry import ned_to_geodetic
from formation_core.scenario import load_scenario
from formation_core.vehicle import VehicleParams, plant_advance
from vehicle_sim import cli
from vehicle_sim.messages import FAILSAFE, GUIDED, HOLD, mavlink
from vehicle_sim.params import PARAMS
from vehicle_sim.testing import MavClient, Received, VehicleProcess

M = mavlink
ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
SCENARIO = load_scenario(PAPER)
SPEEDUP = 4.0


class Rig:
    def __init__(self, proc: VehicleProcess, gcs: MavClient, api: MavClient) -> None:
        self.proc, self.gcs, self.api = proc, gcs, api
        self.gcs_addr = gcs.vehicle(3)
        self.api_addr = api.vehicle(3)


def start(extra: list[str] = (), vid: int = 3) -> tuple[VehicleProcess, MavClient, MavClient]:  # type: ignore[assignment]
    gcs, api = MavClient(), MavClient(sysid=vid, compid=191)
    proc = VehicleProcess(["--id", str(vid), "--scenario", str(PAPER),
                           "--gcs-url", f"udpout:127.0.0.1:{gcs.port}",
                           "--api-url", f"udpout:127.0.0.1:{api.port}",
                           "--speedup", str(SPEEDUP), *extra])
    return proc, gcs, api


@pytest.fixture
def rig() -> Iterator[Rig]:
    proc, gcs, api = start()
    try:
        yield Rig(proc, gcs, api)
    finally:
        proc.stop()
        gcs.close()
        api.close()


@pytest.fixture(scope="module")
def shared() -> Iterator[Rig]:
    """One vehicle for the read-mostly tests."""
    proc, gcs, api = start()
    try:
        yield Rig(proc, gcs, api)
    finally:
        proc.stop()
        gcs.close()
        api.close()


def test_heartbeat_identity(shared: Rig) -> None:
    r = shared.gcs.wait(lambda r: r.type == "HEARTBEAT" and r.sysid == 3)
    hb = r.msg
    assert (r.sysid, r.compid) == (3, 1)
    assert hb.type == M.MAV_TYPE_FIXED_WING and hb.autopilot == M.MAV_AUTOPILOT_GENERIC
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert r.raw[0] == 0xFD  # MAVLink 2
    # on the API link too
    r = shared.api.wait(lambda r: r.type == "HEARTBEAT")
    assert (r.sysid, r.compid, r.msg.type) == (3, 1, M.MAV_TYPE_FIXED_WING)


def test_global_position_matches_scenario_origin_and_initial_state(shared: Rig) -> None:
    init = SCENARIO.vehicle(3)
    for _ in range(5):
        r = shared.gcs.wait(lambda r: r.type == "GLOBAL_POSITION_INT")
        m = r.msg
        t = m.time_boot_ms / 1000.0
        # HOLD from the start: straight along the initial heading (90 deg = east)
        north = init.north_m + init.speed_mps * math.cos(math.radians(init.heading_deg)) * t
        east = init.east_m + init.speed_mps * math.sin(math.radians(init.heading_deg)) * t
        lat, lon = ned_to_geodetic(SCENARIO.origin.lat_deg, SCENARIO.origin.lon_deg, north, east)
        assert abs(m.lat - float(lat) * 1e7) <= 2 and abs(m.lon - float(lon) * 1e7) <= 2
        assert m.alt == round(SCENARIO.origin.alt_m * 1000)
        assert m.hdg == 9000 and math.hypot(m.vx, m.vy) == pytest.approx(15200, abs=2)
    home = shared.gcs.wait(lambda r: r.type == "HOME_POSITION", timeout_s=3)
    lat, lon = ned_to_geodetic(SCENARIO.origin.lat_deg, SCENARIO.origin.lon_deg,
                               init.north_m, init.east_m)
    assert abs(home.msg.latitude - float(lat) * 1e7) <= 1


def test_full_parameter_list_with_consistent_count(shared: Rig) -> None:
    gcs = shared.gcs
    gcs.drain()
    gcs.send(M.MAVLink_param_request_list_message(3, 1), shared.gcs_addr)
    got: dict[int, Received] = {}
    while len(got) < len(PARAMS):
        r = gcs.wait(lambda r: r.type == "PARAM_VALUE" and r.sysid == 3)
        got[r.msg.param_index] = r
    assert sorted(got) == list(range(len(PARAMS)))
    assert {r.msg.param_count for r in got.values()} == {len(PARAMS)}
    names = [got[i].msg.param_id for i in range(len(PARAMS))]
    assert names == [p.name for p in PARAMS]
    values = {got[i].msg.param_id: got[i].msg.param_value for i in got}
    assert values["LIM_V_MAX"] == SCENARIO.limits.v_max_mps
    assert values["LIM_DHDG_MAX"] == pytest.approx(SCENARIO.limits.dheading_max_dps)
    assert values["FS_SP_TIMEOUT"] == 1.0 and values["SYSID_THISMAV"] == 3
    gcs.send(M.MAVLink_param_request_read_message(3, 1, b"LAG_ALPHA_V", -1), shared.gcs_addr)
    r = gcs.wait(lambda r: r.type == "PARAM_VALUE" and r.msg.param_id == "LAG_ALPHA_V")
    assert r.msg.param_value == SCENARIO.limits.alpha_v


def test_autopilot_version_after_request_message(shared: Rig) -> None:
    ack = shared.gcs.command(shared.gcs_addr, (3, 1), M.MAV_CMD_REQUEST_MESSAGE,
                             [M.MAVLINK_MSG_ID_AUTOPILOT_VERSION])
    assert ack.result == M.MAV_RESULT_ACCEPTED
    r = shared.gcs.wait(lambda r: r.type == "AUTOPILOT_VERSION")
    assert r.sysid == 3 and r.msg.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2


@pytest.mark.parametrize(("command", "params", "result"), [
    (M.MAV_CMD_REQUEST_MESSAGE, [M.MAVLINK_MSG_ID_HOME_POSITION], M.MAV_RESULT_ACCEPTED),
    (M.MAV_CMD_REQUEST_MESSAGE, [12345], M.MAV_RESULT_DENIED),
    (M.MAV_CMD_DO_SET_MODE, [1, HOLD], M.MAV_RESULT_ACCEPTED),
    (M.MAV_CMD_COMPONENT_ARM_DISARM, [1], M.MAV_RESULT_ACCEPTED),
    (M.MAV_CMD_COMPONENT_ARM_DISARM, [0], M.MAV_RESULT_DENIED),
    (M.MAV_CMD_GET_MESSAGE_INTERVAL, [33], M.MAV_RESULT_ACCEPTED),
    (M.MAV_CMD_GUIDED_CHANGE_SPEED, [0, 150], M.MAV_RESULT_DENIED),  # not in GUIDED
    (M.MAV_CMD_GET_HOME_POSITION, [], M.MAV_RESULT_ACCEPTED),
    (M.MAV_CMD_USER_2, [], M.MAV_RESULT_ACCEPTED),
    (M.MAV_CMD_NAV_TAKEOFF, [], M.MAV_RESULT_UNSUPPORTED),
    (M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, [1], M.MAV_RESULT_UNSUPPORTED),
    (54321, [], M.MAV_RESULT_UNSUPPORTED),
])
def test_every_command_gets_an_ack(shared: Rig, command: int, params: list[float],
                                   result: int) -> None:
    ack = shared.gcs.command(shared.gcs_addr, (3, 1), command, params)
    assert ack.result == result
    assert (ack.target_system, ack.target_component) == (255, 190)


def test_message_interval_changes_the_measured_rate(shared: Rig) -> None:
    gcs = shared.gcs
    ack = gcs.command(shared.gcs_addr, (3, 1), M.MAV_CMD_SET_MESSAGE_INTERVAL,
                      [M.MAVLINK_MSG_ID_ATTITUDE, 250_000])
    assert ack.result == M.MAV_RESULT_ACCEPTED
    ack = gcs.command(shared.gcs_addr, (3, 1), M.MAV_CMD_GET_MESSAGE_INTERVAL,
                      [M.MAVLINK_MSG_ID_ATTITUDE])
    mi = gcs.wait(lambda r: r.type == "MESSAGE_INTERVAL")
    assert mi.msg.interval_us == 250_000
    gcs.drain()
    stamps = [r.msg.time_boot_ms for r in gcs.collect(3.0 / SPEEDUP * 4)
              if r.type == "ATTITUDE" and r.sysid == 3]
    assert len(stamps) >= 5 and set(np.diff(stamps).tolist()) == {250}
    gcs.command(shared.gcs_addr, (3, 1), M.MAV_CMD_SET_MESSAGE_INTERVAL, [30, 0])  # default


def test_mission_protocol_for_ground_stations(shared: Rig) -> None:
    gcs, addr = shared.gcs, shared.gcs_addr
    gcs.send(M.MAVLink_mission_request_list_message(3, 1, 0), addr)
    r = gcs.wait(lambda r: r.type == "MISSION_COUNT")
    assert r.msg.count == 0
    gcs.send(M.MAVLink_mission_count_message(3, 1, 1, 0), addr)
    r = gcs.wait(lambda r: r.type == "MISSION_REQUEST_INT")
    gcs.send(M.MAVLink_mission_item_int_message(3, 1, 0, 6, 16, 0, 1, 0, 0, 0, 0,
                                                474000000, 85000000, 100, 0), addr)
    r = gcs.wait(lambda r: r.type == "MISSION_ACK")
    assert r.msg.type == M.MAV_MISSION_ACCEPTED
    gcs.send(M.MAVLink_mission_clear_all_message(3, 1, 0), addr)
    assert gcs.wait(lambda r: r.type == "MISSION_ACK").msg.type == M.MAV_MISSION_ACCEPTED


def test_timesync_is_answered_in_simulated_time(shared: Rig) -> None:
    gcs = shared.gcs
    gcs.send(M.MAVLink_timesync_message(0, 42), shared.gcs_addr)
    r = gcs.wait(lambda r: r.type == "TIMESYNC" and r.msg.ts1 == 42)
    gps = gcs.wait(lambda r: r.type == "GLOBAL_POSITION_INT")
    assert abs(r.msg.tc1 / 1e6 - gps.msg.time_boot_ms) < 1000


def test_routing_between_ground_station_and_agent(shared: Rig) -> None:
    gcs, api = shared.gcs, shared.api
    api.drain()
    raw = gcs.send(M.MAVLink_command_long_message(3, 191, 31010, 0, 1, 0, 0, 0, 0, 0, 0),
                   shared.gcs_addr)
    got = api.wait(lambda r: r.type == "COMMAND_LONG" and r.sysid == 255)
    assert got.raw == raw  # the same bytes
    sent = [
        api.send(M.MAVLink_heartbeat_message(18, 8, 0, 2, 4, 3), shared.api_addr),
        api.send(M.MAVLink_statustext_message(5, b"FSM S1>S2 I1 t=0.0"), shared.api_addr),
        api.send(M.MAVLink_named_value_float_message(0, b"SOLVE_MS", 12.5), shared.api_addr),
        api.send(M.MAVLink_named_value_int_message(0, b"FSM", 2), shared.api_addr),
        api.send(M.MAVLink_command_ack_message(31010, 0, 0, 0, 255, 190), shared.api_addr),
    ]
    seen = set()
    while len(seen) < len(sent):
        r = gcs.wait(lambda r: r.compid == 191)
        assert r.sysid == 3 and r.raw in sent
        seen.add(r.raw)
    # a command for the vehicle itself is not forwarded to the agent
    api.drain()
    gcs.command(shared.gcs_addr, (3, 1), M.MAV_CMD_GET_HOME_POSITION)
    assert not [r for r in api.collect(0.3) if r.type == "COMMAND_LONG"]


# --------------------------------------------------------------------------- setpoints


def lpn_state(r: Received) -> tuple[float, np.ndarray]:
    m = r.msg
    return m.time_boot_ms / 1000.0, np.array([m.x, m.y, math.hypot(m.vx, m.vy),
                                              math.atan2(m.vy, m.vx)])


def setpoint(speed: float, heading_deg: float) -> M.MAVLink_message:
    h = math.radians(heading_deg)
    return M.MAVLink_set_position_target_local_ned_message(
        0, 3, 1, M.MAV_FRAME_LOCAL_NED, 2503, 0, 0, 0, speed * math.cos(h), speed * math.sin(h),
        0, 0, 0, 0, h, 0)


def stream(rig: Rig, sp: M.MAVLink_message | None, sim_s: float, keep: list[Received],
           every_s: float = 0.2) -> tuple[float, float]:
    """Send `sp` every `every_s` simulated s for `sim_s` (None: just listen).

    Returns the vehicle time (from telemetry) last seen at the first and at the last send (or
    at the end, when listening). Telemetry received is appended to `keep`.
    """
    keep.extend(rig.gcs.collect(0.0))  # whatever is queued: the newest is "now"
    last_seen = max((r.msg.time_boot_ms for r in keep if r.type == "LOCAL_POSITION_NED"),
                    default=0) / 1000.0
    if last_seen == 0.0:
        r = rig.gcs.wait(lambda r: r.type == "LOCAL_POSITION_NED", keep=keep)
        last_seen = r.msg.time_boot_ms / 1000.0
    t_end = last_seen + sim_s
    first = last = None
    while last_seen < t_end:
        if sp is not None:
            rig.api.send(sp, rig.api_addr)
            first = last_seen if first is None else first
            last = last_seen
        for r in rig.gcs.collect(every_s / SPEEDUP):
            keep.append(r)
            if r.type == "LOCAL_POSITION_NED":
                last_seen = max(last_seen, r.msg.time_boot_ms / 1000.0)
    if first is None or last is None:
        return last_seen, last_seen
    return first, last


def test_velocity_yaw_setpoint_turns_at_model_rates_then_failsafe(rig: Rig) -> None:
    ack = rig.api.command(rig.api_addr, (3, 1), M.MAV_CMD_DO_SET_MODE, [1, GUIDED])
    assert ack.result == M.MAV_RESULT_ACCEPTED
    keep: list[Received] = []
    sp = setpoint(180.0, 104.0)
    first, _ = stream(rig, sp, 12.0, keep)
    vp = VehicleParams.from_limits(SCENARIO.limits, SCENARIO.dt_s)
    h_s = SCENARIO.dmpc.physics_dt_s
    u = np.array([math.hypot(np.float32(sp.vx), np.float32(sp.vy)), float(np.float32(sp.yaw))])
    samples = [lpn_state(r) for r in keep if r.type == "LOCAL_POSITION_NED"]
    # start from a sample taken once the command was surely in effect, predict the rest
    t0, x0 = next(s for s in samples if s[0] >= first + 1.0)
    later = [s for s in samples if s[0] > t0]
    assert len(later) > 50
    for t, x in later:
        expect = plant_advance(x0, u, vp, t - t0, h_s)
        assert np.abs(x[:2] - expect[:2]).max() < 0.2, (t, x, expect)
        assert x[2] == pytest.approx(expect[2], abs=0.01)
        assert x[3] == pytest.approx(expect[3], abs=1e-4)
    x_end = samples[-1][1]
    assert math.degrees(x_end[3]) == pytest.approx(104.0, abs=0.2)
    assert x_end[2] == pytest.approx(180.0, abs=0.2)
    # the turn took the time the turn-rate limit and lag allow (not instantaneous)
    t_half = next(t for t, x in samples if math.degrees(x[3]) > 97.0)
    assert t_half - first >= 7.0 / SCENARIO.limits.dheading_max_dps - 0.2

    # failsafe: a new target for a moment, then silence
    keep.clear()
    _, last_sp = stream(rig, setpoint(120.0, 81.0), 0.6, keep)
    stream(rig, None, 3.0, keep)
    samples = [lpn_state(r) for r in keep if r.type == "LOCAL_POSITION_NED"]
    # turning left towards 81 deg at the rate limit until the failsafe; then the loiter,
    # which from its centre flies out along the course: the turn stops
    rates = [(tb, (b[3] - a[3]) / (tb - ta))
             for (ta, a), (tb, b) in itertools.pairwise(samples) if tb > ta]
    assert min(r for t, r in rates if t <= last_sp + 0.5) < -math.radians(3.0)
    t_loiter = min(t for t, r in rates if t > last_sp and abs(r) < math.radians(1.0))
    # not before the 1 s timeout (step and sample quantisation: 0.2 s); the client's view of
    # the vehicle clock can only lag, so the upper bound is loose
    assert 0.8 <= t_loiter - last_sp <= 1.8, (t_loiter, last_sp)
    after = [x[3] for t, x in samples if t > t_loiter + 0.1]
    assert after and max(after) - min(after) < math.radians(2.0)
    assert math.degrees(min(x[3] for _, x in samples)) > 85.0  # well short of 81 deg
    hb = rig.gcs.wait(lambda r: r.type == "HEARTBEAT" and r.sysid == 3, keep=keep)
    assert hb.msg.custom_mode == FAILSAFE and hb.msg.system_status == M.MAV_STATE_CRITICAL
    assert any(r.type == "STATUSTEXT" and "FAILSAFE" in r.msg.text for r in keep)

    # a setpoint resumes GUIDED
    stream(rig, setpoint(150.0, 95.0), 1.2, keep)
    hb = rig.gcs.wait(lambda r: r.type == "HEARTBEAT", keep=keep)
    assert hb.msg.custom_mode == GUIDED and hb.msg.base_mode & M.MAV_MODE_FLAG_GUIDED_ENABLED

    # the timeout is the FS_SP_TIMEOUT parameter
    rig.gcs.send(M.MAVLink_param_set_message(3, 1, b"FS_SP_TIMEOUT", 2.0, 9), rig.gcs_addr)
    pv = rig.gcs.wait(lambda r: r.type == "PARAM_VALUE" and r.msg.param_id == "FS_SP_TIMEOUT")
    assert pv.msg.param_value == 2.0
    keep.clear()
    _, last_sp = stream(rig, setpoint(150.0, 108.0), 0.4, keep)
    stream(rig, None, 3.5, keep)
    samples = [lpn_state(r) for r in keep if r.type == "LOCAL_POSITION_NED"]
    # what it flies to (POSITION_TARGET_LOCAL_NED, 2 Hz): the setpoint's 108 deg until the
    # failsafe, 2 s after the last setpoint, then its loiter's heading command
    targets = [(r.msg.time_boot_ms / 1000.0, math.degrees(r.msg.yaw)) for r in keep
               if r.type == "POSITION_TARGET_LOCAL_NED" and r.sysid == 3]
    t_fs = min(t for t, yaw in targets if t > last_sp and abs(yaw - 108.0) > 0.5)
    assert 1.8 <= t_fs - last_sp <= 2.8 + 0.5, (t_fs, last_sp, targets)
    assert any(r.type == "STATUSTEXT" and "FAILSAFE: no setpoint for 2s" in r.msg.text
               for r in keep)
    result = rig.proc.stop()
    assert result is not None
    c = result["vehicles"]["3"]["counters"]
    assert c["failsafe"] >= 2 and c["sp_accepted"] > 60


def test_clamped_setpoint_is_reported(rig: Rig) -> None:
    rig.api.command(rig.api_addr, (3, 1), M.MAV_CMD_DO_SET_MODE, [1, GUIDED])
    rig.api.send(setpoint(300.0, 100.0), rig.api_addr)
    st = rig.gcs.wait(lambda r: r.type == "STATUSTEXT" and "clamped" in r.msg.text)
    assert "200.0" in st.msg.text
    tgt = rig.gcs.wait(lambda r: r.type == "POSITION_TARGET_LOCAL_NED"
                       and math.hypot(r.msg.vx, r.msg.vy) > 199)
    assert math.hypot(tgt.msg.vx, tgt.msg.vy) == pytest.approx(200.0, abs=0.01)
    result = rig.proc.stop()
    assert result is not None and result["vehicles"]["3"]["counters"]["sp_clamped"] == 1


# --------------------------------------------------------------------------- CLI


def test_sigint_exits_cleanly_with_summary() -> None:
    proc, gcs, api = start()
    try:
        gcs.vehicle(3)
        proc.proc.send_signal(signal.SIGINT)
        result = proc.wait_exit(10.0)
        assert proc.returncode == 0 and result is not None
        assert result["event"] == "vehicle_exit" and "3" in result["vehicles"]
        assert "frames ok" in proc.stderr()
    finally:
        proc.stop()
        gcs.close()
        api.close()


def test_duration_ends_the_run() -> None:
    proc, gcs, api = start(["--duration", "2"])
    try:
        result = proc.wait_exit(10.0)
        assert proc.returncode == 0 and result is not None and result["t_s"] == 2.0
        # HOLD: straight east at the initial speed for 2 simulated seconds
        assert result["vehicles"]["3"]["east_m"] == pytest.approx(
            SCENARIO.vehicle(3).east_m + 2 * 152.0, abs=1e-3)
    finally:
        proc.stop()
        gcs.close()
        api.close()


@pytest.mark.parametrize("argv", [
    ["--scenario", str(PAPER)],
    ["--id", "0", "--scenario", str(PAPER)],
    ["--id", "9", "--scenario", str(PAPER)],
    ["--id", "3", "--scenario", "/nonexistent.toml"],
    ["--id", "3", "--scenario", str(PAPER), "--gcs-url", "tcp:1.2.3.4:5"],
    ["--id", "3", "--scenario", str(PAPER), "--speedup", "0"],
    ["--id", "3", "--scenario", str(PAPER), "--count", "4"],  # id 6 missing
    ["--id", "3", "--scenario", str(PAPER), "--signing-key", "/nonexistent.key"],
    ["--id", "3", "--scenario", str(PAPER), "--bogus"],
])
def test_bad_flags_exit_2_with_one_line(argv: list[str], capsys: pytest.CaptureFixture[str],
                                        ) -> None:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("formation-sitl vehicle: ")
