"""The vehicle's parameters: the MAVLink parameter table backed by the real VehicleParams.

Every parameter is a value the plant or the autopilot uses, so setting one changes the vehicle
(a new :class:`formation_core.vehicle.VehicleParams` is built and validated as a whole). Names
are at most 16 characters (the PARAM_VALUE id field). Angles are degrees on the wire, radians
inside. Integers travel C-cast in the float field (AUTOPILOT_VERSION declares
MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from formation_core.limits import MAX_UAV_ID
from formation_core.vehicle import VehicleParams

__all__ = ["DEFAULT_FS_TIMEOUT_S", "PARAMS", "ParamSpec", "ParamTable"]

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavlink.MAV_PARAM_TYPE_INT32
DEFAULT_FS_TIMEOUT_S = 1.0  # like PX4 COM_OF_LOSS_T


@dataclass(frozen=True)
class ParamSpec:
    name: str
    ptype: int
    lo: float
    hi: float
    unit: str
    doc: str
    readonly: bool = False


PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("SYSID_THISMAV", INT32, 1, MAX_UAV_ID, "", "MAVLink system id (set by --id)", True),
    ParamSpec("LIM_V_MIN", REAL32, 0.1, 1000, "m/s", "minimum speed"),
    ParamSpec("LIM_V_MAX", REAL32, 0.1, 1000, "m/s", "maximum speed"),
    ParamSpec("LIM_DV_MAX", REAL32, 0.01, 1000, "m/s^2", "maximum speed rate"),
    ParamSpec("LIM_DHDG_MAX", REAL32, 0.01, 360, "deg/s", "maximum turn rate"),
    ParamSpec("LIM_HDG_EN", INT32, 0, 1, "", "1: absolute heading bounds apply"),
    ParamSpec("LIM_HDG_MIN", REAL32, -360, 360, "deg", "lower heading bound"),
    ParamSpec("LIM_HDG_MAX", REAL32, -360, 360, "deg", "upper heading bound"),
    ParamSpec("LAG_ALPHA_V", REAL32, 0.01, 1000, "steps", "speed lag (x LAG_STEP_S = tau)"),
    ParamSpec("LAG_ALPHA_HDG", REAL32, 0.01, 1000, "steps", "heading lag (x LAG_STEP_S = tau)"),
    ParamSpec("LAG_STEP_S", REAL32, 0.001, 1000, "s", "control step of the lags (scenario)",
              True),
    ParamSpec("FS_SP_TIMEOUT", REAL32, 0, 600, "s", "setpoint-loss failsafe, 0 = off"),
    ParamSpec("FS_LOIT_RAD", REAL32, 0, 100000, "m",
              "failsafe loiter radius at least (else 1.5 x the tightest turn)"),
    ParamSpec("FS_LOIT_DIR", INT32, -1, 1, "",
              "failsafe loiter sense: 1 clockwise, -1 counter-clockwise (0 counts as 1)"),
    ParamSpec("SIM_PHYS_DT", REAL32, 0.0001, 10, "s", "physics step (scenario)", True),
)
_BY_NAME = {p.name: i for i, p in enumerate(PARAMS)}


class ParamTable:
    """Current parameter values; :meth:`set` validates and rebuilds the VehicleParams."""

    def __init__(self, vehicle: VehicleParams, sysid: int, physics_dt_s: float,
                 fs_timeout_s: float = DEFAULT_FS_TIMEOUT_S, fs_loiter_direction: int = 1
                 ) -> None:
        self._dt_s = vehicle.dt_s
        has_bounds = not math.isnan(vehicle.heading_min_rad)
        self._values: dict[str, float] = {
            "SYSID_THISMAV": float(sysid),
            "LIM_V_MIN": vehicle.v_min_mps,
            "LIM_V_MAX": vehicle.v_max_mps,
            "LIM_DV_MAX": vehicle.dv_max_mps2,
            "LIM_DHDG_MAX": math.degrees(vehicle.dheading_max_rps),
            "LIM_HDG_EN": 1.0 if has_bounds else 0.0,
            "LIM_HDG_MIN": math.degrees(vehicle.heading_min_rad) if has_bounds else -180.0,
            "LIM_HDG_MAX": math.degrees(vehicle.heading_max_rad) if has_bounds else 180.0,
            "LAG_ALPHA_V": vehicle.alpha_v,
            "LAG_ALPHA_HDG": vehicle.alpha_heading,
            "LAG_STEP_S": vehicle.dt_s,
            "FS_SP_TIMEOUT": fs_timeout_s,
            "FS_LOIT_RAD": 0.0,
            "FS_LOIT_DIR": float(fs_loiter_direction),
            "SIM_PHYS_DT": physics_dt_s,
        }
        self.vehicle = vehicle

    def __len__(self) -> int:
        return len(PARAMS)

    @property
    def fs_timeout_s(self) -> float:
        return self._values["FS_SP_TIMEOUT"]

    @property
    def fs_loiter_radius_m(self) -> float:
        return self._values["FS_LOIT_RAD"]

    @property
    def fs_loiter_direction(self) -> int:
        return -1 if self._values["FS_LOIT_DIR"] < 0 else 1

    def index(self, name: str) -> int | None:
        return _BY_NAME.get(name)

    def get(self, index: int) -> tuple[ParamSpec, float]:
        spec = PARAMS[index]
        return spec, self._values[spec.name]

    def value(self, name: str) -> float:
        return self._values[name]

    def set(self, name: str, value: float) -> str | None:
        """Set one parameter; None on success, else why it was refused (nothing changes)."""
        i = _BY_NAME.get(name)
        if i is None:
            return f"unknown parameter {name}"
        spec = PARAMS[i]
        if spec.readonly:
            return f"{name} is read-only"
        if not math.isfinite(value) or not spec.lo <= value <= spec.hi:
            return f"{name} must be in [{spec.lo:g}, {spec.hi:g}]"
        if spec.ptype == INT32:
            value = float(round(value))
        trial = dict(self._values)
        trial[name] = float(value)
        try:
            vehicle = self._build(trial)
        except ValueError as exc:
            return str(exc)
        self._values = trial
        self.vehicle = vehicle
        return None

    def _build(self, v: dict[str, float]) -> VehicleParams:
        if not v["LIM_V_MIN"] < v["LIM_V_MAX"]:
            raise ValueError("need LIM_V_MIN < LIM_V_MAX")
        lo = hi = math.nan
        if v["LIM_HDG_EN"] >= 0.5:
            if not 0 < v["LIM_HDG_MAX"] - v["LIM_HDG_MIN"] < 360:
                raise ValueError("need 0 < LIM_HDG_MAX - LIM_HDG_MIN < 360")
            lo, hi = math.radians(v["LIM_HDG_MIN"]), math.radians(v["LIM_HDG_MAX"])
        return VehicleParams(
            dt_s=self._dt_s,
            v_min_mps=v["LIM_V_MIN"],
            v_max_mps=v["LIM_V_MAX"],
            dv_max_mps2=v["LIM_DV_MAX"],
            dheading_max_rps=math.radians(v["LIM_DHDG_MAX"]),
            alpha_v=v["LAG_ALPHA_V"],
            alpha_heading=v["LAG_ALPHA_HDG"],
            heading_min_rad=lo,
            heading_max_rad=hi,
        )
