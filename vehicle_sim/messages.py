"""The vehicle's MAVLink messages as plain data; no socket, no clock.

The codec (Encoder, scan_datagram, decode_frame, split_datagram) and the shared numbers are
the one in :mod:`wire.mavlink`, re-exported here for the vehicle's modules.

- Builders (:func:`heartbeat`, :func:`telemetry`, ...) turn a :class:`Snapshot` of the vehicle
  into the message objects the vehicle streams.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from formation_core.geometry import ned_to_geodetic, wrap_2pi, wrap_pi
from wire.mavlink import (
    AUTO,
    CUSTOM_MODE_NAMES,
    FAILSAFE,
    GUIDED,
    HOLD,
    MASK_VELOCITY_YAW,
    Encoder,
    Frame,
    decode_frame,
    mavlink,
    scan_datagram,
    split_datagram,
)

__all__ = [
    "AUTO",
    "CUSTOM_MODE_NAMES",
    "FAILSAFE",
    "GUIDED",
    "HOLD",
    "STREAM_IDS",
    "TARGETED_IDS",
    "Encoder",
    "Frame",
    "Snapshot",
    "autopilot_version",
    "decode_frame",
    "ftp_nak",
    "heartbeat",
    "mavlink",
    "scan_datagram",
    "split_datagram",
    "statustext",
    "target_of",
    "telemetry",
]

GRAVITY_MPS2 = 9.80665
UINT16_MAX = 65535

# streamed messages, in the order they are built when several are due at once
STREAM_IDS = (
    mavlink.MAVLINK_MSG_ID_HEARTBEAT,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    mavlink.MAVLINK_MSG_ID_ATTITUDE,
    mavlink.MAVLINK_MSG_ID_VFR_HUD,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION,
)

CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
)
FLIGHT_SW_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | mavlink.FIRMWARE_VERSION_TYPE_DEV  # 0.1.0

SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
)
# No geofence, so none is breached: the GEOFENCE health bit is set as ArduPilot sets it
# (MAVProxy announces "fence breach" for a vehicle whose health lacks it).
NO_BREACH = mavlink.MAV_SYS_STATUS_GEOFENCE


def target_of(msg: mavlink.MAVLink_message) -> tuple[int, int] | None:
    """(target_system, target_component) of a message, None when it has no target fields.

    A message with only `target_system` has component 0 (all components).
    """
    ts = getattr(msg, "target_system", None)
    if ts is None:
        ts = getattr(msg, "target", None) if msg.get_msgId() in _TARGET_ONLY else None
        if ts is None:
            return None
    tc = getattr(msg, "target_component", 0)
    return int(ts), int(tc)


_TARGET_ONLY = frozenset({mavlink.MAVLINK_MSG_ID_MANUAL_CONTROL})
# the messages `target_of` finds a target in
TARGETED_IDS = frozenset(
    mid for mid, cls in mavlink.mavlink_map.items()
    if "target_system" in cls.fieldnames or mid in _TARGET_ONLY)


# --------------------------------------------------------------------------- building


@dataclass(frozen=True)
class Snapshot:
    """What the vehicle's streams report, at simulated time `t_s` (plain values)."""

    t_s: float
    north_m: float
    east_m: float
    speed_mps: float
    heading_rad: float
    turn_rate_rps: float
    speed_cmd_mps: float
    heading_cmd_rad: float
    lat0_deg: float
    lon0_deg: float
    alt_m: float
    home_north_m: float
    home_east_m: float
    v_min_mps: float
    v_max_mps: float
    mode: int
    armed: bool
    errors_comm: int = 0

    @property
    def time_boot_ms(self) -> int:
        return round(self.t_s * 1000.0) & 0xFFFFFFFF

    @property
    def time_usec(self) -> int:
        return round(self.t_s * 1e6)


def heartbeat(mode: int, armed: bool) -> mavlink.MAVLink_heartbeat_message:
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    if mode == GUIDED:
        base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    elif mode == AUTO:
        base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
    status = mavlink.MAV_STATE_CRITICAL if mode == FAILSAFE else mavlink.MAV_STATE_ACTIVE
    return mavlink.MAVLink_heartbeat_message(
        type=mavlink.MAV_TYPE_FIXED_WING, autopilot=mavlink.MAV_AUTOPILOT_GENERIC,
        base_mode=base, custom_mode=mode, system_status=status, mavlink_version=3,
    )


def _geodetic(s: Snapshot, north_m: float, east_m: float) -> tuple[int, int]:
    lat, lon = ned_to_geodetic(s.lat0_deg, s.lon0_deg, north_m, east_m)
    return round(float(lat) * 1e7), round(float(lon) * 1e7)


def _cdeg(angle_rad: float) -> int:
    return round(math.degrees(float(wrap_2pi(angle_rad))) * 100.0) % 36000


def telemetry(msgid: int, s: Snapshot) -> mavlink.MAVLink_message:
    """The streamed message `msgid` built from the snapshot (HEARTBEAT included)."""
    vn = s.speed_mps * math.cos(s.heading_rad)
    ve = s.speed_mps * math.sin(s.heading_rad)
    if msgid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
        return heartbeat(s.mode, s.armed)
    if msgid == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
        lat, lon = _geodetic(s, s.north_m, s.east_m)
        return mavlink.MAVLink_global_position_int_message(
            time_boot_ms=s.time_boot_ms, lat=lat, lon=lon, alt=round(s.alt_m * 1000),
            relative_alt=0, vx=round(vn * 100), vy=round(ve * 100), vz=0,
            hdg=_cdeg(s.heading_rad),
        )
    if msgid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
        return mavlink.MAVLink_local_position_ned_message(
            time_boot_ms=s.time_boot_ms, x=s.north_m, y=s.east_m, z=0.0, vx=vn, vy=ve, vz=0.0,
        )
    if msgid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
        roll = math.atan(s.speed_mps * s.turn_rate_rps / GRAVITY_MPS2)
        return mavlink.MAVLink_attitude_message(
            time_boot_ms=s.time_boot_ms, roll=roll, pitch=0.0, yaw=float(wrap_pi(s.heading_rad)),
            rollspeed=0.0, pitchspeed=0.0, yawspeed=s.turn_rate_rps,
        )
    if msgid == mavlink.MAVLINK_MSG_ID_VFR_HUD:
        span = max(s.v_max_mps - s.v_min_mps, 1e-9)
        throttle = round(100.0 * min(max((s.speed_mps - s.v_min_mps) / span, 0.0), 1.0))
        return mavlink.MAVLink_vfr_hud_message(
            airspeed=s.speed_mps, groundspeed=s.speed_mps,
            heading=_cdeg(s.heading_rad) // 100, throttle=throttle, alt=s.alt_m, climb=0.0,
        )
    if msgid == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
        return mavlink.MAVLink_sys_status_message(
            onboard_control_sensors_present=SENSORS, onboard_control_sensors_enabled=SENSORS,
            onboard_control_sensors_health=SENSORS | NO_BREACH, load=100,
            voltage_battery=UINT16_MAX,
            current_battery=-1, battery_remaining=-1, drop_rate_comm=0,
            errors_comm=min(s.errors_comm, UINT16_MAX), errors_count1=0, errors_count2=0,
            errors_count3=0, errors_count4=0,
        )
    if msgid == mavlink.MAVLINK_MSG_ID_GPS_RAW_INT:
        lat, lon = _geodetic(s, s.north_m, s.east_m)
        return mavlink.MAVLink_gps_raw_int_message(
            time_usec=s.time_usec, fix_type=mavlink.GPS_FIX_TYPE_3D_FIX, lat=lat, lon=lon,
            alt=round(s.alt_m * 1000), eph=100, epv=150, vel=round(s.speed_mps * 100),
            cog=_cdeg(s.heading_rad), satellites_visible=12,
        )
    if msgid == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
        return mavlink.MAVLink_extended_sys_state_message(
            vtol_state=mavlink.MAV_VTOL_STATE_UNDEFINED,
            landed_state=mavlink.MAV_LANDED_STATE_IN_AIR,
        )
    if msgid == mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
        return mavlink.MAVLink_position_target_local_ned_message(
            time_boot_ms=s.time_boot_ms, coordinate_frame=mavlink.MAV_FRAME_LOCAL_NED,
            type_mask=MASK_VELOCITY_YAW, x=0.0, y=0.0, z=0.0,
            vx=s.speed_cmd_mps * math.cos(s.heading_cmd_rad),
            vy=s.speed_cmd_mps * math.sin(s.heading_cmd_rad), vz=0.0, afx=0.0, afy=0.0,
            afz=0.0, yaw=float(wrap_pi(s.heading_cmd_rad)), yaw_rate=0.0,
        )
    if msgid == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
        lat, lon = _geodetic(s, s.home_north_m, s.home_east_m)
        return mavlink.MAVLink_home_position_message(
            latitude=lat, longitude=lon, altitude=round(s.alt_m * 1000),
            x=s.home_north_m, y=s.home_east_m, z=0.0, q=(1.0, 0.0, 0.0, 0.0),
            approach_x=0.0, approach_y=0.0, approach_z=0.0, time_usec=s.time_usec,
        )
    raise ValueError(f"not a streamed message id: {msgid}")


def autopilot_version(sysid: int) -> mavlink.MAVLink_autopilot_version_message:
    return mavlink.MAVLink_autopilot_version_message(
        capabilities=CAPABILITIES, flight_sw_version=FLIGHT_SW_VERSION,
        middleware_sw_version=0, os_sw_version=0, board_version=0,
        flight_custom_version=list(b"fsitl\x00\x00\x00"), middleware_custom_version=[0] * 8,
        os_custom_version=[0] * 8, vendor_id=0, product_id=0, uid=sysid,
    )


# MAVLink FTP (FILE_TRANSFER_PROTOCOL): the vehicle has no files to serve (it does not
# advertise MAV_PROTOCOL_CAPABILITY_FTP), so it refuses every request at once with NAK
# UnknownCommand, as the FTP spec has a server answer an opcode it does not support; clients
# that try FTP first (MAVProxy's parameter download) then fall back without waiting for
# their timeouts.
FTP_ACK, FTP_NAK = 128, 129
FTP_ERR_UNKNOWN_COMMAND = 7
_FTP_HEADER = struct.Struct("<HBBBBBBI")  # seq, session, opcode, size, req_opcode,
#                                            burst_complete, padding, offset; then data


def ftp_nak(request: mavlink.MAVLink_file_transfer_protocol_message, src: tuple[int, int],
            ) -> mavlink.MAVLink_file_transfer_protocol_message | None:
    """The NAK (UnknownCommand) for an FTP request from `src`; None for a reply or a runt."""
    data = bytes(request.payload)
    if len(data) < _FTP_HEADER.size:
        return None
    seq, session, opcode = _FTP_HEADER.unpack_from(data)[:3]
    if opcode in (FTP_ACK, FTP_NAK):
        return None  # never answer an answer
    body = _FTP_HEADER.pack((seq + 1) & 0xFFFF, session, FTP_NAK, 1, opcode, 0, 0, 0)
    payload = body + bytes([FTP_ERR_UNKNOWN_COMMAND])
    return mavlink.MAVLink_file_transfer_protocol_message(
        target_network=0, target_system=src[0], target_component=src[1],
        payload=list(payload.ljust(251, b"\0")))


def statustext(severity: int, text: str) -> mavlink.MAVLink_statustext_message:
    """STATUSTEXT, cut to the 50 bytes the field holds."""
    return mavlink.MAVLink_statustext_message(
        severity=severity, text=text.encode("ascii", "replace")[:50],
    )
