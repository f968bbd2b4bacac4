"""The run in Foxglove: its topics and their messages (docs/GCS.md, "Foxglove").

One picture of a run, built from a neutral :class:`Sample` per control step, so that
`run.mcap` (wire/runmcap.py, from the run record) and the ground station's live stream
(gcs/foxglove_live.py, from what it hears) carry the same topics with the same messages.
The messages are foxglove-sdk's well-known schemas (`foxglove.LocationFix`, `SceneUpdate`,
`FrameTransforms`, `GeoJSON`, `Log`); the numbers to plot (commanded against flown speed
and heading, tracking error, costs, FSM state) are JSON with a JSON schema of ours, since no
well-known schema holds scalars. Every message's log time is the simulated time in ns.

Frames: `map` is the scenario's local frame as ENU (x east, y north, z up, metres);
`uav<id>` each UAV's body (x along its heading). Positions on the map panel are geodetic
about the scenario's origin, as the vehicles' GLOBAL_POSITION_INT.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import foxglove
import numpy as np
from foxglove.channels import (
    FrameTransformsChannel,
    GeoJsonChannel,
    LocationFixChannel,
    LogChannel,
    SceneUpdateChannel,
)
from foxglove.messages import (
    Color,
    CylinderPrimitive,
    FrameTransform,
    FrameTransforms,
    GeoJson,
    LinePrimitive,
    LocationFix,
    Log,
    LogLevel,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)

from formation_core.geometry import EARTH_RADIUS_M, pairwise_distances
from formation_core.jamming import radar_keys, radar_of
from formation_core.plan import S4, S5, STATE_NAMES
from formation_core.record import Transition
from formation_core.scenario import Scenario

__all__ = ["FORMATION_TOPICS", "WALL_CLOCK_TOPICS", "Link", "LogLine", "Publisher", "Sample",
           "Scene", "UavSample", "formation_log_line", "links_within", "topics_of", "uav_topics"]

MAP_FRAME = "map"
# per UAV (`{id}`): position, plan and slot, the numbers to plot, the solve time
FIX, PLAN, STATUS, SOLVE = "/uav{id}/fix", "/uav{id}/plan", "/uav{id}/status", "/uav{id}/solve"
TF = "/tf"
LEADER = "/formation/leader"
SCENE = "/formation/scene"  # the virtual leader, links, jammer lines (3D)
THREATS = "/formation/threats"  # radars with their ranges, no-fly zones (3D)
MAP = "/formation/map"  # all of it on the map panel (GeoJSON)
FORMATION = "/formation/status"
LOG = "/log"
FORMATION_TOPICS = (TF, LEADER, SCENE, THREATS, MAP, FORMATION, LOG)
# whose payload is wall-clock (solve time): the same run differs there only
WALL_CLOCK_TOPICS = ("/uav{id}/solve",)

# FSM states S1..S5 coloured as the browser map does (gcs/static)
_FSM_RGB = {0: (0.5, 0.5, 0.5), 1: (0.55, 0.55, 0.55), 2: (0.12, 0.47, 0.71),
            3: (0.17, 0.63, 0.17), 4: (1.0, 0.5, 0.05), 5: (0.84, 0.15, 0.16)}
_LINK_RGB = {"up": (0.1, 0.6, 0.1), "dropped": (0.85, 0.1, 0.1), "range": (0.5, 0.5, 0.5)}
_CIRCLE_POINTS = 72

UAV_STATUS_SCHEMA: dict[str, Any] = {
    "title": "formation_sitl.UavStatus", "type": "object",
    "properties": {k: {"type": ["number", "null"]} for k in (
        "t_s", "north_m", "east_m", "speed_mps", "speed_cmd_mps", "heading_deg",
        "heading_cmd_deg", "tracking_error_m", "formation_cost")} | {
        "fsm": {"type": "string"}, "fsm_state": {"type": "integer"},
        "alive": {"type": "boolean"}, "role": {"type": "string"}},
}
SOLVE_SCHEMA: dict[str, Any] = {
    "title": "formation_sitl.Solve", "type": "object",
    "properties": {"t_s": {"type": "number"}, "solve_ms": {"type": ["number", "null"]}},
}
FORMATION_SCHEMA: dict[str, Any] = {
    "title": "formation_sitl.FormationStatus", "type": "object",
    "properties": {"t_s": {"type": "number"}, "fsm": {"type": "string"},
                   "fsm_state": {"type": "integer"},
                   "formation_cost": {"type": ["number", "null"]},
                   "members": {"type": "integer"},
                   "min_separation_m": {"type": ["number", "null"]}},
}


@dataclass(frozen=True)
class UavSample:
    """One UAV at one control time; NaN (or an empty plan) where not known."""

    id: int
    alive: bool
    north_m: float
    east_m: float
    speed_mps: float
    heading_rad: float
    speed_cmd_mps: float = math.nan
    heading_cmd_rad: float = math.nan
    desired_north_m: float = math.nan
    desired_east_m: float = math.nan
    fsm: int = 0  # 0: not known
    plan: Sequence[tuple[float, float]] = ()  # (north_m, east_m), step 0 first
    formation_cost: float = math.nan
    solve_ms: float = math.nan  # wall
    role: str = ""


@dataclass(frozen=True)
class Link:
    a: int
    b: int
    kind: str  # "up" (one held the other's plan), "dropped", "range" (not known)


@dataclass(frozen=True)
class LogLine:
    t_s: float
    name: str  # "uav<id>" or "formation"
    text: str
    level: str = "info"  # "info" | "warning"


@dataclass(frozen=True)
class Sample:
    """The formation at one control time."""

    t_s: float
    uavs: Sequence[UavSample]
    reference: tuple[float, float] | None = None  # the virtual leader, north_m, east_m
    jammers: Sequence[tuple[str, int]] = ()  # (radar key, UAV id)
    links: Sequence[Link] = ()
    fsm: int = 1  # the formation's state (formation_core.metrics.formation_timeline)
    logs: Sequence[LogLine] = ()  # what happened since the sample before


@dataclass(frozen=True)
class Scene:
    """What the scenario fixes: ids, origin, threats."""

    ids: tuple[int, ...]
    lat0_deg: float
    lon0_deg: float
    alt_m: float
    radars: tuple[tuple[str, float, float, float], ...] = ()  # key, north_m, east_m, range_m
    nfz: tuple[tuple[tuple[float, float], ...], ...] = ()  # (north_m, east_m) outlines

    @classmethod
    def of(cls, sc: Scenario) -> Scene:
        radars = []
        for key in radar_keys(sc):
            r = radar_of(sc, key)
            radars.append((key, float(r.north_m), float(r.east_m), float(r.range_m)))
        zones = tuple(tuple((n, e) for e, n in z.polygon_m) if z.polygon_m
                      else _circle(z.north_m, z.east_m, z.radius_m) for z in sc.nfz)
        return cls(ids=tuple(sc.ids), lat0_deg=sc.origin.lat_deg, lon0_deg=sc.origin.lon_deg,
                   alt_m=sc.origin.alt_m, radars=tuple(radars), nfz=zones)


def _json_schema(schema: dict[str, Any]) -> foxglove.Schema:
    """A JSON channel's schema under its own name (the SDK would name it by a hash)."""
    return foxglove.Schema(name=schema["title"], encoding="jsonschema",
                           data=json.dumps(schema).encode())


def uav_topics(uav: int) -> list[str]:
    return [t.format(id=uav) for t in (FIX, PLAN, STATUS, SOLVE)]


def topics_of(ids: Sequence[int]) -> list[str]:
    """Every topic of a run of these UAVs."""
    return [t for i in ids for t in uav_topics(i)] + list(FORMATION_TOPICS)


def formation_log_line(tr: Transition) -> LogLine:
    """A formation timeline entry (formation_core.metrics.formation_timeline) on /log."""
    how = f"I{tr.event}" if tr.event else "merge"
    return LogLine(tr.t_s, "formation", f"formation S{tr.from_state}>S{tr.to_state} {how}",
                   "warning" if tr.to_state in (S4, S5) else "info")


def _circle(n0: float, e0: float, r: float) -> tuple[tuple[float, float], ...]:
    return tuple((n0 + r * math.cos(a), e0 + r * math.sin(a))
                 for a in (2 * math.pi * k / _CIRCLE_POINTS for k in range(_CIRCLE_POINTS + 1)))


def _num(x: float, digits: int = 6) -> float | None:
    """JSON has no NaN: None for what is not known."""
    return round(float(x), digits) if math.isfinite(x) else None


def _ts(t_ns: int) -> Timestamp:
    return Timestamp(t_ns // 1_000_000_000, t_ns % 1_000_000_000)


def _rgba(rgb: tuple[float, float, float], a: float = 1.0) -> Color:
    return Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)


def _p3(north_m: float, east_m: float) -> Point3:
    return Point3(x=east_m, y=north_m, z=0.0)


def _sphere(north_m: float, east_m: float, size_m: float, color: Color) -> SpherePrimitive:
    return SpherePrimitive(pose=Pose(position=Vector3(x=east_m, y=north_m, z=0.0),
                                     orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                           size=Vector3(x=size_m, y=size_m, z=size_m), color=color)


def _yaw(heading_rad: float) -> Quaternion:
    """ENU rotation about z of a heading clockwise from north."""
    yaw = math.pi / 2 - heading_rad
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def _line(points: Sequence[Point3], rgb: tuple[float, float, float], px: float = 2.0,
          ) -> LinePrimitive:
    return LinePrimitive(points=list(points), thickness=px, scale_invariant=True,
                         color=_rgba(rgb))


def _feature(geometry: str, coords: Any, **props: Any) -> dict[str, Any]:
    return {"type": "Feature", "geometry": {"type": geometry, "coordinates": coords},
            "properties": props}


def _placed(u: UavSample) -> bool:
    return u.alive and math.isfinite(u.north_m) and math.isfinite(u.east_m)


class Publisher:
    """The run's channels in one foxglove Context; `log(sample)` sends a sample's messages.

    Its own Context (not the SDK's global one), so that an MCAP writer and a live server in
    one process never see each other's messages."""

    def __init__(self, scene: Scene, context: foxglove.Context) -> None:
        self.scene = scene
        self.context = context
        ctx = context
        self._fix = {i: LocationFixChannel(FIX.format(id=i), context=ctx) for i in scene.ids}
        self._plan = {i: SceneUpdateChannel(PLAN.format(id=i), context=ctx) for i in scene.ids}
        status, solve = _json_schema(UAV_STATUS_SCHEMA), _json_schema(SOLVE_SCHEMA)
        self._status = {i: foxglove.Channel(STATUS.format(id=i), schema=status,
                                            message_encoding="json", context=ctx)
                        for i in scene.ids}
        self._solve = {i: foxglove.Channel(SOLVE.format(id=i), schema=solve,
                                           message_encoding="json", context=ctx)
                       for i in scene.ids}
        self._tf = FrameTransformsChannel(TF, context=ctx)
        self._leader = LocationFixChannel(LEADER, context=ctx)
        self._scene = SceneUpdateChannel(SCENE, context=ctx)
        self._threats = SceneUpdateChannel(THREATS, context=ctx)
        self._map = GeoJsonChannel(MAP, context=ctx)
        self._formation = foxglove.Channel(FORMATION, schema=_json_schema(FORMATION_SCHEMA),
                                           message_encoding="json", context=ctx)
        self._log = LogChannel(LOG, context=ctx)
        self._lon_radius_m = EARTH_RADIUS_M * math.cos(math.radians(scene.lat0_deg))
        # what the scenario fixes, made once: the threats' outlines in 3D and on the map
        self._threat_lines = [
            ([_p3(a, b) for a, b in _circle(n, e, r)], key, n, e, r)
            for key, n, e, r in scene.radars]
        self._nfz_lines = [[_p3(a, b) for a, b in (*zone, zone[0])] for zone in scene.nfz]
        self._static_features = json.dumps(self._threat_features(), separators=(",", ":"))

    def _geo(self, north_m: float, east_m: float) -> tuple[float, float]:
        """formation_core.geometry.ned_to_geodetic for one point, without numpy's per-call
        cost (the same formula: the vehicles' GLOBAL_POSITION_INT)."""
        return (self.scene.lat0_deg + math.degrees(north_m / EARTH_RADIUS_M),
                self.scene.lon0_deg + math.degrees(east_m / self._lon_radius_m))

    def log(self, s: Sample) -> None:
        """Every topic's message of sample `s`, at its simulated time."""
        t_ns = round(s.t_s * 1e9)
        stamp = _ts(t_ns)
        for u in s.uavs:
            if u.id in self._fix:
                self._log_uav(u, s.t_s, t_ns, stamp)
        placed = [u for u in s.uavs if _placed(u)]
        self._tf.log(FrameTransforms(transforms=[FrameTransform(
            timestamp=stamp, parent_frame_id=MAP_FRAME, child_frame_id=f"uav{u.id}",
            translation=Vector3(x=u.east_m, y=u.north_m, z=0.0),
            rotation=_yaw(u.heading_rad if math.isfinite(u.heading_rad) else 0.0))
            for u in placed]), log_time=t_ns)
        if s.reference is not None:
            lat, lon = self._geo(*s.reference)
            self._leader.log(LocationFix(timestamp=stamp, frame_id="leader", latitude=lat,
                                         longitude=lon, altitude=self.scene.alt_m,
                                         color=_rgba((0.0, 0.0, 0.0))), log_time=t_ns)
        self._scene.log(self._formation_scene(s, placed, stamp), log_time=t_ns)
        self._threats.log(SceneUpdate(entities=self._threat_entities(stamp)), log_time=t_ns)
        self._map.log(GeoJson(geojson=self._geojson(s, placed)), log_time=t_ns)
        self._formation.log(self._formation_status(s, placed), log_time=t_ns)
        for line in s.logs:
            self._log.log(Log(timestamp=_ts(round(line.t_s * 1e9)), name=line.name,
                              message=line.text, level=LogLevel.Warning
                              if line.level == "warning" else LogLevel.Info),
                          log_time=round(line.t_s * 1e9))

    def _log_uav(self, u: UavSample, t_s: float, t_ns: int, stamp: Timestamp) -> None:
        rgb = _FSM_RGB.get(u.fsm, _FSM_RGB[0])
        if _placed(u):
            lat, lon = self._geo(u.north_m, u.east_m)
            heading = math.degrees(u.heading_rad) % 360 if math.isfinite(u.heading_rad) else None
            self._fix[u.id].log(LocationFix(
                timestamp=stamp, frame_id=f"uav{u.id}", latitude=lat, longitude=lon,
                altitude=self.scene.alt_m, heading=heading, color=_rgba(rgb)), log_time=t_ns)
        entities = []
        if len(u.plan) > 1:
            entities.append(SceneEntity(timestamp=stamp, frame_id=MAP_FRAME, id="plan",
                                        lines=[_line([_p3(n, e) for n, e in u.plan], rgb)]))
        if _placed(u) and math.isfinite(u.desired_north_m) and math.isfinite(u.desired_east_m):
            dn, de = u.desired_north_m, u.desired_east_m
            entities.append(SceneEntity(
                timestamp=stamp, frame_id=MAP_FRAME, id="slot",
                spheres=[_sphere(dn, de, 60.0, _rgba(rgb, 0.5))],
                lines=[_line([_p3(u.north_m, u.east_m), _p3(dn, de)], rgb, 1.0)]))
        self._plan[u.id].log(SceneUpdate(entities=entities), log_time=t_ns)
        err = math.hypot(u.north_m - u.desired_north_m, u.east_m - u.desired_east_m)
        self._status[u.id].log({
            "t_s": t_s, "north_m": _num(u.north_m, 3), "east_m": _num(u.east_m, 3),
            "speed_mps": _num(u.speed_mps), "speed_cmd_mps": _num(u.speed_cmd_mps),
            "heading_deg": _num(math.degrees(u.heading_rad) % 360),
            "heading_cmd_deg": _num(math.degrees(u.heading_cmd_rad) % 360),
            "tracking_error_m": _num(err, 3), "formation_cost": _num(u.formation_cost),
            "fsm": STATE_NAMES.get(u.fsm, "-"), "fsm_state": int(u.fsm),
            "alive": bool(u.alive), "role": u.role}, log_time=t_ns)
        self._solve[u.id].log({"t_s": t_s, "solve_ms": _num(u.solve_ms, 3)}, log_time=t_ns)

    def _formation_scene(self, s: Sample, placed: Sequence[UavSample], stamp: Timestamp,
                         ) -> SceneUpdate:
        at = {u.id: _p3(u.north_m, u.east_m) for u in placed}
        entities = []
        if s.reference is not None:
            entities.append(SceneEntity(timestamp=stamp, frame_id=MAP_FRAME, id="leader",
                                        spheres=[_sphere(*s.reference, 80.0,
                                                         _rgba((0.0, 0.0, 0.0)))]))
        for kind in ("up", "dropped", "range"):
            pts = [p for link in s.links if link.kind == kind and link.a in at and link.b in at
                   for p in (at[link.a], at[link.b])]
            if pts:
                entities.append(SceneEntity(timestamp=stamp, frame_id=MAP_FRAME,
                                            id=f"links_{kind}", lines=[LinePrimitive(
                                                type=foxglove.messages.LinePrimitiveLineType
                                                .LineList, points=pts, thickness=1.0,
                                                scale_invariant=True,
                                                color=_rgba(_LINK_RGB[kind]))]))
        radar_at = {key: _p3(n, e) for key, n, e, _ in self.scene.radars}
        jam = [p for key, uid in s.jammers if uid in at and key in radar_at
               for p in (at[uid], radar_at[key])]
        if jam:
            entities.append(SceneEntity(timestamp=stamp, frame_id=MAP_FRAME, id="jammers",
                                        lines=[LinePrimitive(
                                            type=foxglove.messages.LinePrimitiveLineType
                                            .LineList, points=jam, thickness=2.0,
                                            scale_invariant=True,
                                            color=_rgba((0.5, 0.0, 0.5)))]))
        return SceneUpdate(entities=entities)

    def _threat_entities(self, stamp: Timestamp) -> list[SceneEntity]:
        out = []
        for points, key, n, e, r in self._threat_lines:
            rgb = (0.85, 0.1, 0.1) if key[:3].lower() == "ewr" else (0.5, 0.0, 0.5)
            out.append(SceneEntity(
                timestamp=stamp, frame_id=MAP_FRAME, id=f"radar_{key}",
                lines=[_line(points, rgb)],
                cylinders=[CylinderPrimitive(
                    pose=Pose(position=Vector3(x=e, y=n, z=0.0),
                              orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                    size=Vector3(x=2 * r, y=2 * r, z=1.0), bottom_scale=1.0, top_scale=1.0,
                    color=_rgba(rgb, 0.08))]))
        for k, points in enumerate(self._nfz_lines):
            out.append(SceneEntity(timestamp=stamp, frame_id=MAP_FRAME, id=f"nfz_{k}",
                                   lines=[_line(points, (0.3, 0.3, 0.3))]))
        return out

    def _lonlat(self, n: float, e: float) -> list[float]:
        lat, lon = self._geo(n, e)
        return [round(lon, 7), round(lat, 7)]

    def _threat_features(self) -> list[dict[str, Any]]:
        lonlat = self._lonlat
        feats = [_feature("Polygon", [[lonlat(a, b) for a, b in _circle(n, e, r)]],
                          name=key, kind="radar", range_m=r)
                 for key, n, e, r in self.scene.radars]
        feats += [_feature("Polygon", [[lonlat(a, b) for a, b in (*zone, zone[0])]],
                           name=f"NFZ{k + 1}", kind="nfz")
                  for k, zone in enumerate(self.scene.nfz)]
        return feats

    def _geojson(self, s: Sample, placed: Sequence[UavSample]) -> str:
        lonlat, feature = self._lonlat, _feature
        feats = []
        at = {u.id: lonlat(u.north_m, u.east_m) for u in placed}  # once per UAV
        slots = []
        for u in placed:
            if len(u.plan) > 1:
                feats.append(feature("LineString", [lonlat(n, e) for n, e in u.plan],
                                     name=f"UAV{u.id} plan", kind="plan"))
            if math.isfinite(u.desired_north_m) and math.isfinite(u.desired_east_m):
                slots.append([at[u.id], lonlat(u.desired_north_m, u.desired_east_m)])
        if slots:
            feats.append(feature("MultiLineString", slots, name="desired slots", kind="slot"))
        # the links of a kind as one feature: a hundred UAVs have over a thousand pairs
        for kind in ("up", "dropped", "range"):
            lines = [[at[k.a], at[k.b]] for k in s.links
                     if k.kind == kind and k.a in at and k.b in at]
            if lines:
                feats.append(feature("MultiLineString", lines, name=f"links {kind}", kind=kind))
        radar_at = {key: lonlat(n, e) for key, n, e, _ in self.scene.radars}
        for key, uid in s.jammers:
            if uid in at and key in radar_at:
                feats.append(feature("LineString", [at[uid], radar_at[key]],
                                     name=f"UAV{uid} jams {key}", kind="jammer"))
        if s.reference is not None:
            feats.append(feature("Point", lonlat(*s.reference), name="virtual leader",
                                 kind="leader"))
        # the threats' features were serialised once: spliced in before this sample's
        moving = json.dumps(feats, separators=(",", ":"))[1:-1]
        both = ",".join(p for p in (self._static_features[1:-1], moving) if p)
        return '{"type":"FeatureCollection","features":[' + both + "]}"

    def _formation_status(self, s: Sample, placed: Sequence[UavSample]) -> dict[str, Any]:
        costs = [u.formation_cost for u in s.uavs if math.isfinite(u.formation_cost)]
        d = _distances(placed)
        sep = float(d[np.triu_indices(len(placed), 1)].min()) if len(placed) > 1 else math.nan
        return {"t_s": s.t_s, "fsm": STATE_NAMES.get(s.fsm, "-"), "fsm_state": int(s.fsm),
                "formation_cost": _num(sum(costs)) if costs else None,
                "members": sum(1 for u in s.uavs if u.alive), "min_separation_m": _num(sep, 3)}


def _distances(placed: Sequence[UavSample]) -> np.ndarray:
    return pairwise_distances([u.north_m for u in placed], [u.east_m for u in placed])


def links_within(uavs: Sequence[UavSample], d_com_m: float,
                 held: Callable[[int, int], bool | None]) -> list[Link]:
    """The pairs within `d_com_m`: `up` when one of the two held the other's plan (`held`
    says; None: not known, `range`), else `dropped`."""
    placed = [u for u in uavs if _placed(u)]
    rows, cols = np.nonzero(np.triu(_distances(placed) <= d_com_m, 1))
    out = []
    for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
        a, b = placed[r].id, placed[c].id
        h = held(a, b)
        out.append(Link(a, b, "range" if h is None else "up" if h else "dropped"))
    return out
