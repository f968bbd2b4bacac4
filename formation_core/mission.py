"""Missions as the formation's reference: waypoints flown by the virtual leader.

A mission (the MAVLink mission protocol's items, as a ground station plans them: a QGC
``.plan`` file, a QGC WPL 110 file, or an upload) becomes the virtual leader's path: from its
start it turns towards each waypoint in order at the rate the formation can follow
(:func:`turn_rate_limit_rps`), flies the leg at the mission's speed, and once within the
waypoint's acceptance radius (its param2; `DEFAULT_ACCEPT_M` when 0) goes on to the next;
after the last it holds its course. The path is the reference's piecewise (speed, turn
rate) segments of equation (4), stepped exactly as `reference.mission_reference` steps them,
so the leader passes each waypoint where the compilation says.

Supported items (anything else is refused with the mission protocol's result):
``MAV_CMD_NAV_WAYPOINT`` (16) in the global frames (0, 3, 5, 6; altitude ignored: flight is
level) and ``MAV_CMD_DO_CHANGE_SPEED`` (178: param2 m/s, -1 no change). A leg the limits
cannot fly (a heading outside [heading_min, heading_max], a waypoint the turn cannot reach
within its radius) is refused too. Pure: text and items in, segments out.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from formation_core.errors import FormationError
from formation_core.geometry import geodetic_to_ned

__all__ = [
    "DEFAULT_ACCEPT_M",
    "MAX_ITEMS",
    "CompiledMission",
    "Fence",
    "FenceZone",
    "MissionError",
    "MissionItem",
    "Route",
    "Waypoint",
    "compile_mission",
    "newest",
    "parse_mission_text",
    "parse_plan_fences",
    "turn_rate_limit_rps",
    "waypoints",
    "wpl_rows",
]

MAX_ITEMS = 256  # as the vehicles' mission store (vehicle_sim.mission)
DEFAULT_ACCEPT_M = 200.0
# the leader flies straight while its course is this close to the waypoint's bearing (a
# course chased to the last bit would be a new segment every step)
COURSE_DEADBAND_RAD = 1e-3
NAV_WAYPOINT, DO_CHANGE_SPEED = 16, 178
GLOBAL_FRAMES = (0, 3, 5, 6)  # GLOBAL, GLOBAL_RELATIVE_ALT and their _INT forms
# MAV_MISSION_RESULT values a refusal carries (common.xml)
MAV_MISSION_ERROR, MAV_MISSION_UNSUPPORTED_FRAME, MAV_MISSION_UNSUPPORTED = 1, 2, 3
MAV_MISSION_NO_SPACE, MAV_MISSION_INVALID, MAV_MISSION_INVALID_PARAM1 = 4, 5, 6


class MissionError(FormationError):
    """A mission that cannot be the formation's path; `result` is its MAV_MISSION_RESULT."""

    def __init__(self, message: str, result: int = MAV_MISSION_INVALID) -> None:
        super().__init__(message)
        self.result = result


@dataclass(frozen=True)
class MissionItem:
    """One mission item, as the protocol carries it (lat/lon in degrees)."""

    seq: int
    frame: int
    command: int
    params: tuple[float, float, float, float]
    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True)
class Waypoint:
    """A waypoint in the scenario's local frame, the speed to fly its leg at."""

    north_m: float
    east_m: float
    accept_m: float
    speed_mps: float
    seq: int  # the item's


@dataclass(frozen=True)
class FenceZone:
    """An exclusion fence in the local frame: a polygon's (east_m, north_m) vertices, or a
    circle (polygon None)."""

    east_m: float
    north_m: float
    radius_m: float
    polygon_en: tuple[tuple[float, float], ...] | None = None


@dataclass(frozen=True)
class CompiledMission:
    """The leader's path: equation (4)'s segments (until_s, speed_mps, turn_rate_dps), and
    when it reached each waypoint (simulated s) and how close it came (m)."""

    segments: tuple[tuple[float, float, float], ...]
    reached_s: tuple[float, ...]
    closest_m: tuple[float, ...]


@dataclass(frozen=True)
class Route:
    """A mission flown by the virtual leader from step t_start_s on, from `start` (north_m,
    east_m, heading_rad: the leader's state there); `author`: the UAV it was uploaded to."""

    t_start_s: float
    author: int
    start: tuple[float, float, float]
    waypoints: tuple[Waypoint, ...]

    def key(self) -> tuple[float, int]:
        return (self.t_start_s, -self.author)


@dataclass(frozen=True)
class Fence:
    """No-fly zones (north_m, east_m, radius_m) in force from t_start_s."""

    t_start_s: float
    author: int
    zones: tuple[tuple[float, float, float], ...]

    def key(self) -> tuple[float, int]:
        return (self.t_start_s, -self.author)


_Order = TypeVar("_Order", Route, Fence)


def newest(a: _Order | None, b: _Order | None) -> _Order | None:
    """The newer of two orders of one kind (None is oldest)."""
    if a is None:
        return b
    if b is None:
        return a
    return a if a.key() >= b.key() else b



# --------------------------------------------------------------------------- files


def parse_mission_text(text: str, source: str = "<mission>") -> list[MissionItem]:
    """A QGC ``.plan`` (JSON) or QGC WPL 110 file's mission items, in order. In a WPL file
    item 0 is the home position (as MAVProxy and ArduPilot write it) and is left out."""
    head = text.lstrip()[:32]
    if head.startswith("{"):
        return _plan_items(text, source)
    if head.startswith("QGC WPL 110"):
        return _wpl_items(text, source)
    raise MissionError(f"{source}: neither a QGC .plan (JSON) nor a QGC WPL 110 file")


def _plan_items(text: str, source: str) -> list[MissionItem]:
    try:
        doc = json.loads(text)
        items = doc["mission"]["items"]
    except (ValueError, KeyError, TypeError):
        raise MissionError(f"{source}: not a QGC plan (no mission.items)") from None
    out = []
    for n, it in enumerate(items if isinstance(items, list) else []):
        if not isinstance(it, dict) or it.get("type") != "SimpleItem":
            raise MissionError(f"{source}: mission item {n}: only simple items are flown "
                                 f"(got {it.get('type') if isinstance(it, dict) else it!r})",
                                 MAV_MISSION_UNSUPPORTED)
        p = it.get("params")
        if not isinstance(p, list) or len(p) != 7:
            raise MissionError(f"{source}: mission item {n}: params: want 7 numbers")
        vals = [math.nan if v is None else v for v in p]
        if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in vals):
            raise MissionError(f"{source}: mission item {n}: params: want 7 numbers")
        out.append(MissionItem(n, int(it.get("frame", 3)), int(it.get("command", -1)),
                               tuple(map(float, vals[:4])),  # type: ignore[arg-type]
                               float(vals[4]), float(vals[5]), float(vals[6])))
    return out


def parse_plan_fences(text: str, lat0_deg: float, lon0_deg: float,
                      source: str = "<plan>") -> list[FenceZone]:
    """A QGC ``.plan`` file's geoFence (version 2) as exclusion zones about the origin (a
    WPL file has none). An inclusion fence is refused: the formation's model has no-fly zones,
    not boundaries."""
    if not text.lstrip().startswith("{"):
        return []
    try:
        fence = json.loads(text).get("geoFence") or {}
        polygons, circles = fence.get("polygons", []), fence.get("circles", [])
        out = []
        for n, p in enumerate(polygons):
            _exclusion(p, f"{source}: geoFence polygon {n}")
            if len(p["polygon"]) < 3:
                raise ValueError
            lat, lon = zip(*((float(a), float(b)) for a, b in p["polygon"]), strict=True)
            north, east = geodetic_to_ned(lat0_deg, lon0_deg, lat, lon)
            out.append(FenceZone(math.nan, math.nan, math.nan, tuple(
                (float(e), float(nn)) for e, nn in zip(east, north, strict=True))))
        for n, c in enumerate(circles):
            _exclusion(c, f"{source}: geoFence circle {n}")
            (lat, lon), radius = c["circle"]["center"], float(c["circle"]["radius"])
            north, east = geodetic_to_ned(lat0_deg, lon0_deg, float(lat), float(lon))
            if not radius > 0:
                raise ValueError
            out.append(FenceZone(float(east), float(north), radius))
    except (ValueError, KeyError, TypeError, AttributeError):
        raise MissionError(f"{source}: geoFence: not QGC's form (polygons of [lat, lon], "
                           "circles with center and radius)") from None
    return out


def _exclusion(fence: dict, where: str) -> None:
    if fence.get("inclusion", False):
        raise MissionError(f"{where}: an inclusion fence is not flown (exclusion fences are "
                           "no-fly zones)", MAV_MISSION_UNSUPPORTED)


def wpl_rows(text: str, source: str = "<mission>") -> tuple[tuple, ...]:
    """A QGC WPL 110 file's items as MAVProxy's `wp load` uploads them, home item 0
    included: (frame, command, param1..4 as float32, x, y = int(degrees * 1e7), z float32),
    so a scenario's mission event replays an upload bit for bit."""
    _wpl_items(text, source)  # its checks
    out = []
    for line in text.splitlines()[1:]:
        f = line.split()
        if f:
            p = [float(np.float32(x)) for x in f[4:8]]
            out.append((int(f[2]), int(f[3]), *p, int(float(f[8]) * 1.0e7),
                        int(float(f[9]) * 1.0e7), float(np.float32(f[10]))))
    return tuple(out)


def _wpl_items(text: str, source: str) -> list[MissionItem]:
    out: list[MissionItem] = []
    home = False
    for n, line in enumerate(text.splitlines()[1:], 2):
        if not line.strip():
            continue
        f = line.split()
        try:
            if len(f) != 12:
                raise ValueError
            seq, frame, command = int(f[0]), int(f[2]), int(f[3])
            p = tuple(float(x) for x in f[4:8])
            lat, lon, alt = float(f[8]), float(f[9]), float(f[10])
        except ValueError:
            raise MissionError(f"{source}: line {n}: want 12 fields (QGC WPL 110)") from None
        if seq != len(out) + (1 if home else 0):
            raise MissionError(f"{source}: line {n}: item {seq} out of order")
        if seq == 0:
            home = True
            continue  # the home position
        out.append(MissionItem(seq, frame, command, p, lat, lon, alt))  # type: ignore[arg-type]
    return out


# --------------------------------------------------------------------------- legs


def waypoints(items: Sequence[MissionItem], lat0_deg: float, lon0_deg: float,
              speed_mps: float, v_min_mps: float, v_max_mps: float) -> list[Waypoint]:
    """The mission's waypoints in the local frame about the origin, each with the speed in
    force on its leg; MissionError (with the protocol's result) for what is not flown."""
    if len(items) > MAX_ITEMS:
        raise MissionError(f"{len(items)} items: at most {MAX_ITEMS}", MAV_MISSION_NO_SPACE)
    out = []
    for it in items:
        if it.command == DO_CHANGE_SPEED:
            if it.params[1] != -1:
                if not v_min_mps <= it.params[1] <= v_max_mps:
                    raise MissionError(f"item {it.seq}: DO_CHANGE_SPEED {it.params[1]:g} m/s "
                                         f"is outside [{v_min_mps:g}, {v_max_mps:g}]")
                speed_mps = it.params[1]
            continue
        if it.command != NAV_WAYPOINT:
            raise MissionError(f"item {it.seq}: command {it.command} is not flown (only "
                                 "NAV_WAYPOINT 16 and DO_CHANGE_SPEED 178)",
                                 MAV_MISSION_UNSUPPORTED)
        if it.frame not in GLOBAL_FRAMES:
            raise MissionError(f"item {it.seq}: frame {it.frame} is not a global frame "
                                 f"{GLOBAL_FRAMES}", MAV_MISSION_UNSUPPORTED_FRAME)
        if not (math.isfinite(it.lat_deg) and math.isfinite(it.lon_deg)
                and -90 <= it.lat_deg <= 90 and -180 <= it.lon_deg <= 180):
            raise MissionError(f"item {it.seq}: latitude/longitude out of range")
        n, e = geodetic_to_ned(lat0_deg, lon0_deg, it.lat_deg, it.lon_deg)
        accept = it.params[1] if it.params[1] > 0 else DEFAULT_ACCEPT_M
        out.append(Waypoint(float(n), float(e), float(accept), float(speed_mps), it.seq))
    if not out:
        raise MissionError("no waypoint to fly")
    return out


def turn_rate_limit_rps(v_min_mps: float, v_max_mps: float, dheading_max_dps: float,
                        radius_m: float, speed_mps: float) -> float:
    """Largest reference turn rate the formation can follow: a slot at distance r flies at
    v +- omega r in a turn, within [v_min, v_max] with 20 % reserve for tracking, and omega
    within the vehicles' own heading-rate limit."""
    r = max(radius_m, 1.0)
    room = min(v_max_mps - speed_mps, speed_mps - v_min_mps)
    return max(0.0, min(math.radians(dheading_max_dps), 0.8 * room / r))


def compile_mission(start: tuple[float, float, float], wps: Sequence[Waypoint], dt_s: float,
                    duration_s: float, omega_max: float | Sequence[float],
                    heading_bounds_deg: tuple[float, float] | None = None) -> CompiledMission:
    """Fly `wps` from `start` = (north_m, east_m, heading_rad) in steps of dt_s to
    duration_s, turning at most omega_max (rad/s; per waypoint if a sequence) towards the
    current waypoint; MissionError when a waypoint is missed by more than its acceptance
    radius or a leg needs a heading outside the bounds."""
    north, east, chi = start
    rates = [omega_max] * len(wps) if isinstance(omega_max, int | float) else list(omega_max)
    steps = math.ceil(duration_s / dt_s - 1e-9) + 2
    segs: list[tuple[float, float, float]] = []
    reached: list[float] = []
    closest = [math.inf] * len(wps)
    i = 0
    ahead = False  # the current waypoint was ahead of the leader at the last step
    for k in range(steps):
        speed = wps[min(i, len(wps) - 1)].speed_mps
        omega = 0.0
        if i < len(wps):
            w = wps[i]
            d = math.hypot(w.north_m - north, w.east_m - east)
            closest[i] = min(closest[i], d)
            if d <= w.accept_m:
                reached.append(k * dt_s)
                i += 1
                ahead = False
        if i < len(wps):
            w = wps[i]
            bearing = math.atan2(w.east_m - east, w.north_m - north)
            turn = math.remainder(bearing - chi, 2 * math.pi)
            if ahead and abs(turn) > math.pi / 2:  # passed abeam outside its radius
                raise MissionError(f"item {w.seq}: the leg cannot be flown within the turn "
                                     f"limit (closest {closest[i]:.0f} m, acceptance "
                                     f"{w.accept_m:.0f} m)")
            ahead = abs(turn) < math.pi / 2
            _check_heading(bearing, heading_bounds_deg, w.seq)
            if abs(turn) >= COURSE_DEADBAND_RAD:  # below it, a leg of 10 km misses by 10 m
                omega = float(np.clip(turn / dt_s, -rates[i], rates[i]))
        _add(segs, (k + 1) * dt_s, speed, math.degrees(omega))
        north += speed * math.cos(chi) * dt_s
        east += speed * math.sin(chi) * dt_s
        chi += omega * dt_s
    return CompiledMission(tuple(segs), tuple(reached), tuple(closest))


def _check_heading(bearing: float, bounds: tuple[float, float] | None, seq: int) -> None:
    if bounds is None:
        return
    lo, hi = bounds
    deg = math.degrees(bearing)
    if not any(lo <= deg + 360 * j <= hi for j in (-1, 0, 1)):
        raise MissionError(f"item {seq}: its leg's course {deg % 360:.0f} deg is outside "
                             f"the heading bounds [{lo:g}, {hi:g}] deg")


def _add(segs: list[tuple[float, float, float]], until: float, speed: float,
         rate_dps: float) -> None:
    """Append a step's segment, merged into the last one when they fly the same."""
    if segs and segs[-1][1] == speed and segs[-1][2] == rate_dps:
        segs[-1] = (until, speed, rate_dps)
    else:
        segs.append((until, speed, rate_dps))
