"""The ground station's one reading of telemetry: a MAVLink message in, a typed sample out.

Both the live model (`gcs.model`) and the tlog replay (`gcs.tlog`) read messages through
:func:`decode`, so a field means the same in the live view, the replay and the report:
units in the names (degrees and radians, metres, m/s), MAVLink's scalings applied
(1e-7 deg, cm/s, cdeg, ms), "unknown" values as None. What each consumer does with a
sample (which frame a position is placed in, how long a command stays fresh) is its own.

The agent's named values keep their wire names (`wire.telemetry.INT_NAMES`,
`FLOAT_NAMES`); `NamedFloat.value_si` is the value in SI units (HDGCMD in radians).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

from pymavlink.dialects.v20 import common as mavlink2

from gcs.link import AGENT_COMPID, AUTOPILOT_COMPID
from wire.telemetry import named_value, parse_fsm_text, text_of

__all__ = ["AGENT_COMPID", "AUTOPILOT_COMPID", "Attitude", "CommandAck", "Decoded",
           "FloatArray", "FsmChange", "GlobalPosition", "Heartbeat", "HomePosition", "Hud",
           "LocalPosition", "NamedFloat", "NamedInt", "Sample", "StatusText", "VehicleTarget",
           "decode", "fsm_state"]

UINT16_UNKNOWN = 65535  # GLOBAL_POSITION_INT.hdg when the heading is not known
POSITION_TARGET_YAW_IGNORE = 1024  # POSITION_TARGET_LOCAL_NED.type_mask: yaw not set
DEGREE_VALUES = frozenset({"HDGCMD"})  # named floats sent in degrees


def fsm_state(value: int) -> int | None:
    """An FSM state S1..S5 as its number; anything else (0: not reported) None."""
    return int(value) if 1 <= value <= 5 else None


@dataclass(frozen=True)
class Heartbeat:
    # "gcs": another ground station; "agent": compid 191 or an onboard controller;
    # "vehicle": the autopilot (compid 1); "other": any other component
    source: Literal["gcs", "agent", "vehicle", "other"]
    custom_mode: int
    system_status: int

    @property
    def fsm_state(self) -> int | None:
        """An agent's FSM state (its `custom_mode`), None from anything else."""
        return fsm_state(self.custom_mode) if self.source == "agent" else None


@dataclass(frozen=True)
class GlobalPosition:
    lat_deg: float
    lon_deg: float
    speed_mps: float  # horizontal, |(vx, vy)|
    heading_rad: float | None  # `hdg`; None when the vehicle does not know it
    course_rad: float  # of the horizontal velocity


@dataclass(frozen=True)
class LocalPosition:
    north_m: float
    east_m: float
    speed_mps: float
    course_rad: float


@dataclass(frozen=True)
class HomePosition:
    lat_deg: float
    lon_deg: float


@dataclass(frozen=True)
class Hud:
    """VFR_HUD."""

    groundspeed_mps: float
    heading_rad: float


@dataclass(frozen=True)
class Attitude:
    yaw_rad: float  # as sent, -pi..pi


@dataclass(frozen=True)
class VehicleTarget:
    """The vehicle's POSITION_TARGET_LOCAL_NED: the setpoint it flies."""

    speed_mps: float
    heading_rad: float  # its yaw, or the course of its velocity when the yaw is ignored


@dataclass(frozen=True)
class NamedInt:
    name: str
    value: int

    @property
    def fsm_state(self) -> int | None:
        """The agent's ``FSM`` value as a state, None for any other name or value."""
        return fsm_state(self.value) if self.name == "FSM" else None


@dataclass(frozen=True)
class NamedFloat:
    name: str
    value: float  # as sent
    value_si: float  # in SI units: radians for the `DEGREE_VALUES`


@dataclass(frozen=True)
class FloatArray:
    """One DEBUG_FLOAT_ARRAY chunk (`wire.telemetry.ArrayAssembler` makes arrays of them)."""

    name: str
    time_usec: int
    array_id: int
    data: tuple[float, ...]


@dataclass(frozen=True)
class FsmChange:
    """An agent's ``FSM Sa>Sb Ik t=..`` STATUSTEXT: a transition at its own simulated time."""

    from_state: int
    to_state: int
    event: int
    t_s: float


@dataclass(frozen=True)
class StatusText:
    severity: int
    text: str
    fsm: FsmChange | None  # the transition it announces, if it is an FSM text


@dataclass(frozen=True)
class CommandAck:
    command: int
    result: int


Sample = (Heartbeat | GlobalPosition | LocalPosition | HomePosition | Hud | Attitude
          | VehicleTarget | NamedInt | NamedFloat | FloatArray | StatusText | CommandAck)


@dataclass(frozen=True)
class Decoded:
    """One message: who sent it, its simulated time if it carries one, what it says."""

    sysid: int
    compid: int
    t_boot_s: float | None  # `time_boot_ms` in s; None for a message without one
    sample: Sample | None  # None: a message the ground station does not read


def _heartbeat(msg: Any, compid: int) -> Heartbeat:
    if msg.type == mavlink2.MAV_TYPE_GCS:
        source: Literal["gcs", "agent", "vehicle", "other"] = "gcs"
    elif compid == AGENT_COMPID or msg.type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER:
        source = "agent"
    elif compid == AUTOPILOT_COMPID:
        source = "vehicle"
    else:
        source = "other"
    return Heartbeat(source, int(msg.custom_mode), int(msg.system_status))


def _global_position(msg: Any) -> GlobalPosition:
    heading = math.radians(msg.hdg / 100.0) if msg.hdg != UINT16_UNKNOWN else None
    return GlobalPosition(msg.lat * 1e-7, msg.lon * 1e-7, math.hypot(msg.vx, msg.vy) / 100.0,
                          heading, math.atan2(msg.vy, msg.vx))


def _vehicle_target(msg: Any) -> VehicleTarget:
    if msg.type_mask & POSITION_TARGET_YAW_IGNORE:
        heading = math.atan2(msg.vy, msg.vx)
    else:
        heading = float(msg.yaw)
    return VehicleTarget(math.hypot(msg.vx, msg.vy), heading)


def _named(msg: Any) -> NamedInt | NamedFloat:
    name, value = named_value(msg)
    if isinstance(value, int):
        return NamedInt(name, value)
    return NamedFloat(name, value, math.radians(value) if name in DEGREE_VALUES else value)


def _status_text(msg: Any) -> StatusText:
    text = text_of(msg.text)
    parsed = parse_fsm_text(text)
    return StatusText(int(msg.severity), text, None if parsed is None else FsmChange(*parsed))


_READERS = {
    "GLOBAL_POSITION_INT": _global_position,
    "LOCAL_POSITION_NED": lambda m: LocalPosition(
        m.x, m.y, math.hypot(m.vx, m.vy), math.atan2(m.vy, m.vx)),
    "HOME_POSITION": lambda m: HomePosition(m.latitude * 1e-7, m.longitude * 1e-7),
    "VFR_HUD": lambda m: Hud(float(m.groundspeed), math.radians(m.heading)),
    "ATTITUDE": lambda m: Attitude(float(m.yaw)),
    "POSITION_TARGET_LOCAL_NED": _vehicle_target,
    "NAMED_VALUE_INT": _named,
    "NAMED_VALUE_FLOAT": _named,
    "DEBUG_FLOAT_ARRAY": lambda m: FloatArray(
        text_of(m.name), int(m.time_usec), int(m.array_id), tuple(m.data)),
    "STATUSTEXT": _status_text,
    "COMMAND_ACK": lambda m: CommandAck(int(m.command), int(m.result)),
}


def decode(msg: mavlink2.MAVLink_message) -> Decoded:
    """The sample one decoded MAVLink message carries (`Decoded.sample` None for a kind the
    ground station does not read; its `time_boot_ms` is still reported)."""
    compid = int(msg.get_srcComponent())
    kind = msg.get_type()
    t_boot = msg.time_boot_ms / 1000.0 if hasattr(msg, "time_boot_ms") else None
    if kind == "HEARTBEAT":
        sample: Sample | None = _heartbeat(msg, compid)
    else:
        reader = _READERS.get(kind)
        sample = reader(msg) if reader is not None else None
    return Decoded(int(msg.get_srcSystem()), compid, t_boot, sample)
