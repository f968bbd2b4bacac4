"""A ground station's orders during a run (issue 29): a mission uploaded to a member vehicle
becomes the formation's reference from a step on (a :class:`Route`), an exclusion fence its
extra no-fly zones (a :class:`Fence`).

Both travel in the formation's view (`FormationView.route`, `.fence`) and are merged like
the sensed threats: the newest, by (t_start_s, -author), wins, so every agent that hears
the formation ends with the same one. What a view flies is the scenario "under" its orders
(:func:`scenario_under`): the reference of equation (4) as before up to the route's start
step, then from the leader's state there along the compiled mission
(formation_core.mission); the fence's zones appended to the scenario's own (their
enclosing circles, as the paper's model). Pure: items in, scenarios out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace
from functools import lru_cache

from formation_core import mission as ms
from formation_core.geometry import geodetic_to_ned, min_enclosing_circle
from formation_core.mission import Fence, Route, newest
from formation_core.scenario import NFZ, Scenario
from formation_core.scenario_reference import Segment

__all__ = [
    "FENCE",
    "MAX_FENCE_ZONES",
    "MAX_ROUTE_WAYPOINTS",
    "MISSION",
    "RALLY",
    "Fence",
    "Route",
    "WireItem",
    "fence_nfz",
    "fence_zones",
    "fenced",
    "mission_items",
    "newest",
    "plan_route",
    "route_progress",
    "route_waypoints",
    "scenario_under",
]

MISSION, FENCE, RALLY = 0, 1, 2  # MAV_MISSION_TYPE
# what one plan payload carries besides the formation (wire/orders_codec.py): 34 bytes a
# waypoint, 24 a zone
MAX_ROUTE_WAYPOINTS = 32
MAX_FENCE_ZONES = 16
FENCE_RETURN_POINT = 5000
POLY_INCLUSION, POLY_EXCLUSION, CIRCLE_INCLUSION, CIRCLE_EXCLUSION = 5001, 5002, 5003, 5004

# one item as the mission protocol carried it: frame, command, param1..4, x, y (degE7), z
WireItem = tuple[int, int, float, float, float, float, int, int, float]


def mission_items(rows: Sequence[WireItem]) -> list[ms.MissionItem]:
    """The uploaded mission's items to fly: item 0 is the home position, as in ArduPilot
    (whose mode numbers the vehicles use, and as MAVProxy's `wp load` sends a WPL file)."""
    return [ms.MissionItem(seq, int(r[0]), int(r[1]), (float(r[2]), float(r[3]),
                                                        float(r[4]), float(r[5])),
                           r[6] / 1e7, r[7] / 1e7, float(r[8]))
            for seq, r in enumerate(rows) if seq > 0]


def route_waypoints(scenario: Scenario, rows: Sequence[WireItem],
                    speed_mps: float) -> list[ms.Waypoint]:
    """The waypoints of an uploaded mission at `speed_mps` until a DO_CHANGE_SPEED;
    MissionError with the protocol's result for what is not flown."""
    lim = scenario.limits
    if len(rows) > ms.MAX_ITEMS:
        raise ms.MissionError(f"{len(rows)} items: at most {ms.MAX_ITEMS}",
                              ms.MAV_MISSION_NO_SPACE)
    speed = min(max(speed_mps, lim.v_min_mps), lim.v_max_mps)
    wps = ms.waypoints(mission_items(rows), scenario.origin.lat_deg, scenario.origin.lon_deg,
                       speed, lim.v_min_mps, lim.v_max_mps)
    if len(wps) > MAX_ROUTE_WAYPOINTS:
        raise ms.MissionError(f"{len(wps)} waypoints: the formation carries at most "
                              f"{MAX_ROUTE_WAYPOINTS}", ms.MAV_MISSION_NO_SPACE)
    return wps


def fence_zones(scenario: Scenario, rows: Sequence[WireItem]) -> tuple[
        tuple[float, float, float], ...]:
    """An uploaded fence's zones as the formation flies them: (north_m, east_m, radius_m)."""
    return tuple((z.north_m, z.east_m, z.radius_m) for z in fence_nfz(scenario, rows))


def fenced(scenario: Scenario, log: Sequence[dict]) -> Scenario:
    """The scenario with the zones of the newest fence in a run's record of uploads
    (`report.json["missions"]`: type, items) after its own: what the run's safety counts and
    map are judged against."""
    zones: tuple[NFZ, ...] = ()
    for o in log:
        if o.get("type") == FENCE:
            try:
                zones = fence_nfz(scenario, [tuple(r) for r in o.get("items", [])])
            except (ms.MissionError, ValueError, TypeError, IndexError):
                continue
    return replace(scenario, nfz=scenario.nfz + zones) if zones else scenario


def fence_nfz(scenario: Scenario, rows: Sequence[WireItem]) -> tuple[NFZ, ...]:
    """An uploaded fence's exclusion polygons and circles as no-fly zones (a polygon within
    its enclosing circle, as `[[threats.nfz]]`'s); inclusion fences are refused (the model
    has no-fly zones, not boundaries), a return point is ignored."""
    lat0, lon0 = scenario.origin.lat_deg, scenario.origin.lon_deg
    zones: list[NFZ] = []
    i = 0
    while i < len(rows):
        frame, cmd, p1 = int(rows[i][0]), int(rows[i][1]), float(rows[i][2])
        if cmd in (POLY_INCLUSION, CIRCLE_INCLUSION):
            raise ms.MissionError(f"item {i}: inclusion fences are not flown (exclusion "
                                  "fences are no-fly zones)", ms.MAV_MISSION_UNSUPPORTED)
        if cmd not in (POLY_EXCLUSION, CIRCLE_EXCLUSION, FENCE_RETURN_POINT):
            raise ms.MissionError(f"item {i}: command {cmd} is not a fence item",
                                  ms.MAV_MISSION_UNSUPPORTED)
        if frame not in ms.GLOBAL_FRAMES:
            raise ms.MissionError(f"item {i}: frame {frame} is not a global frame",
                                  ms.MAV_MISSION_UNSUPPORTED_FRAME)
        if cmd == FENCE_RETURN_POINT:
            i += 1
            continue
        if not math.isfinite(p1):
            raise ms.MissionError(f"item {i}: param1 {p1}", ms.MAV_MISSION_INVALID_PARAM1)
        n = round(p1) if cmd == POLY_EXCLUSION else 1
        group = rows[i:i + n]
        if (cmd == POLY_EXCLUSION and (n < 3 or p1 != n or len(group) < n or any(
                int(r[1]) != cmd or float(r[2]) != p1 for r in group))) or (
                cmd == CIRCLE_EXCLUSION and not (math.isfinite(p1) and p1 > 0)):
            raise ms.MissionError(f"item {i}: a polygon needs param1 = its vertex count "
                                  "(>= 3) on each vertex, a circle param1 = its radius > 0",
                                  ms.MAV_MISSION_INVALID_PARAM1)
        if not all(abs(r[6]) <= 90e7 and abs(r[7]) <= 180e7 for r in group):
            raise ms.MissionError(f"item {i}: latitude/longitude out of range")
        north, east = geodetic_to_ned(lat0, lon0, [r[6] / 1e7 for r in group],
                                      [r[7] / 1e7 for r in group])
        if cmd == CIRCLE_EXCLUSION:
            zones.append(NFZ(east_m=float(east[0]), north_m=float(north[0]), radius_m=p1))
        else:
            poly = tuple(zip(east.tolist(), north.tolist(), strict=True))
            ce, cn, rad = min_enclosing_circle(list(poly))
            zones.append(NFZ(east_m=ce, north_m=cn, radius_m=rad, polygon_m=poly))
        i += n
    if len(zones) > MAX_FENCE_ZONES:
        raise ms.MissionError(f"{len(zones)} zones: the formation carries at most "
                              f"{MAX_FENCE_ZONES}", ms.MAV_MISSION_NO_SPACE)
    return tuple(zones)


def plan_route(scenario: Scenario, waypoints: Sequence[ms.Waypoint], t_start_s: float,
               author: int, start: tuple[float, float, float]) -> Route:
    """The route from `start` at t_start_s, checked against the turn and heading limits
    over the rest of the run (MissionError when a leg cannot be flown)."""
    route = Route(float(t_start_s), author, tuple(map(float, start)),  # type: ignore[arg-type]
                  tuple(waypoints))
    _compiled(scenario, route)
    return route


@lru_cache(maxsize=64)
def _compiled(scenario: Scenario, route: Route) -> ms.CompiledMission:
    lim = scenario.limits
    rates = [ms.turn_rate_limit_rps(lim.v_min_mps, lim.v_max_mps, lim.dheading_max_dps,
                                    scenario.formation.radius_m, w.speed_mps)
             for w in route.waypoints]
    bounds = None if lim.heading_min_deg is None or lim.heading_max_deg is None else (
        lim.heading_min_deg, lim.heading_max_deg)
    rest_s = max(scenario.duration_s - route.t_start_s, scenario.dt_s)
    return ms.compile_mission(route.start, route.waypoints, scenario.dt_s, rest_s, rates,
                              bounds)


def route_progress(scenario: Scenario, route: Route, t_s: float) -> int:
    """How many of the route's waypoints the leader has reached by t_s."""
    rel = t_s - route.t_start_s + 1e-9
    return sum(1 for r in _compiled(scenario, route).reached_s if r <= rel)


@lru_cache(maxsize=64)
def scenario_under(scenario: Scenario, route: Route | None, fence: Fence | None) -> Scenario:
    """The scenario a view with these orders flies (module docstring)."""
    out = scenario
    if route is not None:
        dt = scenario.dt_s
        k0 = round(route.t_start_s / dt)
        t0 = k0 * dt
        segs: list[Segment] = []
        for s in scenario.reference.segments:  # equation (4)'s as before, up to t0
            segs.append(replace(s, until_s=min(s.until_s, t0)) if s.until_s >= t0 else s)
            if s.until_s >= t0:
                break
        else:  # the last segment held on to t0
            last = scenario.reference.segments[-1]
            segs.append(Segment(t0, last.speed_mps, last.turn_rate_dps))
        # the compiled mission on the step grid: (k0 + j) * dt compares with k * dt exactly
        segs += [Segment((k0 + round(until / dt)) * dt, speed, rate)
                 for until, speed, rate in _compiled(scenario, route).segments]
        ref = replace(scenario.reference, segments=tuple(segs),
                      restart=(t0, *route.start), waypoints=route.waypoints)
        out = replace(out, reference=ref)
    if fence is not None:
        out = replace(out, nfz=scenario.nfz + tuple(NFZ(east_m=e, north_m=n, radius_m=r)
                                                     for n, e, r in fence.zones))
    return out
