"""gcs.decode: the one reading of telemetry shared by the live model and the tlog replay."""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink2

from gcs.decode import (
    FsmChange,
    GlobalPosition,
    Heartbeat,
    NamedFloat,
    NamedInt,
    StatusText,
    VehicleTarget,
    decode,
)
from gcs.link import Codec
from wire.telemetry import format_fsm_text


def wire(msg, sysid: int = 3, compid: int = 191):
    """`msg` as it arrives: encoded by (sysid, compid) and decoded by the station's codec."""
    data = Codec(sysid, compid).encode(msg)
    (rx,) = Codec(255, 190).decode(data)
    return rx


def test_positions_and_targets_in_si_units() -> None:
    d = decode(wire(mavlink2.MAVLink_global_position_int_message(
        12500, 473977420, 85455940, 0, 0, 300, -400, 0, 65535), compid=1))
    assert (d.sysid, d.compid, d.t_boot_s) == (3, 1, 12.5)
    s = d.sample
    assert isinstance(s, GlobalPosition)
    assert math.isclose(s.lat_deg, 47.397742) and math.isclose(s.lon_deg, 8.545594)
    assert s.speed_mps == 5.0 and s.heading_rad is None  # hdg unknown: the course instead
    assert s.course_rad == math.atan2(-400, 300)
    ignore_yaw = decode(wire(mavlink2.MAVLink_position_target_local_ned_message(
        0, 1, 1024, 0, 0, 0, 0.0, 2.0, 0, 0, 0, 0, 1.0, 0), compid=1)).sample
    assert ignore_yaw == VehicleTarget(2.0, math.pi / 2)


def test_agent_values_heartbeats_and_fsm_texts() -> None:
    hdg = decode(wire(mavlink2.MAVLink_named_value_float_message(1000, b"HDGCMD", 90.0)))
    assert hdg.sample == NamedFloat("HDGCMD", 90.0, math.pi / 2)
    fsm = decode(wire(mavlink2.MAVLink_named_value_int_message(1000, b"FSM", 3))).sample
    assert isinstance(fsm, NamedInt) and fsm.fsm_state == 3
    assert NamedInt("FSM", 0).fsm_state is None and NamedInt("ROLE", 3).fsm_state is None
    agent = decode(wire(mavlink2.MAVLink_heartbeat_message(
        mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, 8, 0, 2, 4, 3))).sample
    assert agent == Heartbeat("agent", 2, 4) and agent.fsm_state == 2
    vehicle = decode(wire(mavlink2.MAVLink_heartbeat_message(1, 0, 137, 2, 4, 3), compid=1))
    assert vehicle.sample == Heartbeat("vehicle", 2, 4) and vehicle.sample.fsm_state is None
    gcs = decode(wire(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 255, 190))
    assert gcs.sample.source == "gcs" and gcs.t_boot_s is None
    text = decode(wire(mavlink2.MAVLink_statustext_message(
        5, format_fsm_text(2, 3, 2, 9.0).encode()))).sample
    assert text == StatusText(5, "FSM S2>S3 I2 t=9.0", FsmChange(2, 3, 2, 9.0))


def test_a_message_the_station_does_not_read_still_has_its_time() -> None:
    d = decode(wire(mavlink2.MAVLink_system_time_message(0, 4200)))
    assert d.sample is None and d.t_boot_s == 4.2
