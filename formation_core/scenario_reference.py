"""The scenario's `[reference]`: the virtual leader's start and its segments (equation (4)),
given, or compiled from a ground station's mission file (`plan = FILE`,
formation_core/mission.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from formation_core import mission as ms
from formation_core.tomlreader import Reader, table, tables

__all__ = ["Flight", "ReferenceConfig", "Segment", "parse_reference"]


@dataclass(frozen=True)
class Flight:
    """What the reference is checked and flown against, from the scenario's other tables."""

    v_min_mps: float
    v_max_mps: float
    dheading_max_dps: float
    heading_bounds_deg: tuple[float, float] | None
    radius_m: float  # the formation's
    lat0_deg: float  # the origin's
    lon0_deg: float
    dt_s: float
    duration_s: float


@dataclass(frozen=True)
class Segment:
    until_s: float
    speed_mps: float
    turn_rate_dps: float


@dataclass(frozen=True)
class ReferenceConfig:
    east_m: float
    north_m: float
    heading_deg: float
    segments: tuple[Segment, ...]
    # `plan = FILE`: the mission file the segments were compiled from (formation_core.mission),
    # as written (relative to the scenario file), its waypoints and when the leader reaches
    # each (simulated s)
    plan: str | None = None
    waypoints: tuple[ms.Waypoint, ...] = ()
    reached_s: tuple[float, ...] = ()
    fences: tuple[ms.FenceZone, ...] = ()  # a .plan's exclusion geoFence: no-fly zones
    # a mission uploaded during the run (formation_core/orders.py): from its start time the
    # leader flies on from (t_s, north_m, east_m, heading_rad)
    restart: tuple[float, float, float, float] | None = None


def parse_reference(root: Reader, flight: Flight, source: str) -> ReferenceConfig:
    """`[reference]`: its start, then its segments, or a mission file flown (`plan`)."""
    t = table(root, "reference")
    start = dict(east_m=t.number("east_m"), north_m=t.number("north_m"),
                 heading_deg=t.number("heading_deg", ge=-360, le=360))
    if t.has("plan"):
        reference = _planned_reference(t, flight, source, start)
        t.done()
        return reference
    if t.has("speed_mps"):
        t.fail("speed_mps", "only with plan (segments carry their own speeds)")
    segments = []
    last = 0.0
    for s in tables(t, "segments"):
        seg = Segment(until_s=s.number("until_s", gt=last),
                      speed_mps=s.number("speed_mps", gt=0),
                      turn_rate_dps=s.number("turn_rate_dps", ge=-90, le=90))
        if not flight.v_min_mps <= seg.speed_mps <= flight.v_max_mps:
            s.fail("speed_mps", f"must lie in [v_min_mps, v_max_mps] (got {seg.speed_mps:g})")
        last = seg.until_s
        segments.append(seg)
        s.done()
    if not segments:
        t.fail("segments", "needs at least one segment")
    reference = ReferenceConfig(**start, segments=tuple(segments))
    t.done()
    return reference


def _planned_reference(t: Reader, f: Flight, source: str, start: dict[str, float],
                       ) -> ReferenceConfig:
    """`plan = FILE` (a QGC .plan or WPL 110 file, relative to the scenario's): its
    waypoints flown from the start at `speed_mps` (formation_core.mission)."""
    if t.has("segments"):
        t.fail("segments", "give either segments or plan, not both")
    plan = t.string("plan")
    speed = t.number("speed_mps", gt=0)
    if not f.v_min_mps <= speed <= f.v_max_mps:
        t.fail("speed_mps", f"must lie in [v_min_mps, v_max_mps] (got {speed:g})")
    path = Path(plan) if Path(plan).is_absolute() or source.startswith("<") \
        else Path(source).parent / plan
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        t.fail("plan", f"cannot read {path}: {getattr(exc, 'strerror', None) or exc}")
    try:
        items = ms.parse_mission_text(text, str(path))
        wps = ms.waypoints(items, f.lat0_deg, f.lon0_deg, speed, f.v_min_mps, f.v_max_mps)
        rates = [ms.turn_rate_limit_rps(f.v_min_mps, f.v_max_mps, f.dheading_max_dps,
                                        f.radius_m, w.speed_mps) for w in wps]
        flown = ms.compile_mission((start["north_m"], start["east_m"],
                                    math.radians(start["heading_deg"])), wps, f.dt_s,
                                   f.duration_s, rates, f.heading_bounds_deg)
        fences = ms.parse_plan_fences(text, f.lat0_deg, f.lon0_deg, str(path))
    except ms.MissionError as exc:
        t.fail("plan", str(exc))
    if len(flown.reached_s) < len(wps):
        t.fail("plan", f"the leader reaches {len(flown.reached_s)} of its {len(wps)} "
                       f"waypoints in {f.duration_s:g} s")
    return ReferenceConfig(**start, segments=tuple(Segment(*s) for s in flown.segments),
                           plan=plan, waypoints=tuple(wps), reached_s=flown.reached_s,
                           fences=tuple(fences))
