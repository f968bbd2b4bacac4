"""Scenario files: TOML in, frozen dataclasses out, strict validation.

Every error is a :class:`ScenarioError` whose message is one line naming the
file, the dotted key and what is wrong, e.g.
``paper.toml: limits.v_min_mps: must be > 0 (got -1)``.
Unknown keys are errors so that typos never pass silently. The typed reads are
`formation_core.tomlreader`'s; `parse_scenario` reads one table per function.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from formation_core import limits as lim
from formation_core import mission as ms
from formation_core import paper
from formation_core.errors import ScenarioError
from formation_core.fsm import EVENT_BY_COMMAND
from formation_core.geometry import is_connected, min_enclosing_circle, pairwise_distances
from formation_core.patterns import PATTERNS, pattern_offsets, start_positions
from formation_core.scenario_reference import Flight, ReferenceConfig, Segment, parse_reference
from formation_core.tomlreader import Reader, dataclass_from, optional_table, table, tables

__all__ = [
    "ADR",
    "EWR",
    "NFZ",
    "Blackout",
    "DmpcConfig",
    "FormationConfig",
    "FsmConfig",
    "Limits",
    "NetworkConfig",
    "Origin",
    "ReferenceConfig",
    "Scenario",
    "ScenarioError",
    "ScenarioEvent",
    "Segment",
    "Slot",
    "VehicleInit",
    "load_scenario",
    "parse_scenario",
]

# the formation commands (the FSM's vocabulary) and the faults of a run
EVENT_NAMES = (*EVENT_BY_COMMAND, "agent_crash", "mission")
# faults of the run, not formation commands: `agent_crash` kills agent `id` at t_s (its
# vehicle flies on into its failsafe); `sim` and `up` enact it, agents never see it
FAULT_EVENTS = frozenset({"agent_crash"})
CLOCK_EVENTS = frozenset({"agent_crash", "mission"})  # the clock enacts these, not an agent
# Bounds that keep a run finite and its arrays allocatable (a typo of a few digits must be an
# error, not a MemoryError half an hour in)
MAX_DURATION_S = 86400.0  # one simulated day
MIN_DT_S = 0.01  # control period
MAX_PARTICLES = 10_000
MAX_ITERATIONS = 100_000
MAX_SUBSTEPS = 1000  # plant integration steps per control step


@dataclass(frozen=True)
class Origin:
    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True)
class Limits:
    v_min_mps: float
    v_max_mps: float
    dv_max_mps2: float
    dheading_max_dps: float
    alpha_v: float  # speed lag constant, in control steps (time constant alpha_v * dt_s)
    alpha_heading: float  # heading lag constant, in control steps
    heading_min_deg: float | None = None  # absolute course bounds (paper Table 1: 80..110)
    heading_max_deg: float | None = None


@dataclass(frozen=True)
class Slot:
    right_m: float
    forward_m: float


@dataclass(frozen=True)
class FormationConfig:
    d_safe_m: float
    d_com_m: float
    comm: str  # "all_pairs" | "connected"
    slots: tuple[Slot, ...]
    pattern: str | None = None  # the slots were generated (formation_core.patterns)
    spacing_m: float | None = None
    start_scatter_m: float = 0.0  # generated starts: normal scatter per axis about the slot

    @property
    def radius_m(self) -> float:
        """Largest slot distance from the reference point."""
        return max(math.hypot(s.right_m, s.forward_m) for s in self.slots)


@dataclass(frozen=True)
class VehicleInit:
    id: int
    east_m: float
    north_m: float
    speed_mps: float
    heading_deg: float
    # its failsafe loiter's sense: +1 clockwise, -1 counter-clockwise (seen from above)
    loiter_direction: int = 1


@dataclass(frozen=True)
class EWR:
    east_m: float
    north_m: float
    range_m: float  # R_max
    jam_m: float  # R_jam, effective interference distance (7)
    sense_range_m: float


@dataclass(frozen=True)
class ADR:
    east_m: float
    north_m: float
    range_m: float  # R_max
    beam_deg: float  # beta
    jam_m: float  # R_adr (8)
    sense_range_m: float


@dataclass(frozen=True)
class NFZ:
    east_m: float
    north_m: float
    radius_m: float
    polygon_m: tuple[tuple[float, float], ...] | None = None  # (east, north) vertices, if given


@dataclass(frozen=True)
class ScenarioEvent:
    t_s: float
    event: str
    id: int | None = None
    # "mission": the items of `plan` (a WPL file) as uploaded to vehicle `id`
    items: tuple[tuple, ...] = ()


@dataclass(frozen=True)
class DmpcConfig:
    horizon: int = 8  # N prediction steps
    optimizer: str = "rqpso"
    particles: int = paper.PARTICLES
    iterations: int = paper.ITERATIONS
    q_pos: float = 1.0e-4  # 1/m^2: 100 m of slot error costs 1
    q_speed: float = 2.0e-3  # 1/(m/s)^2: 22 m/s costs 1 (low: closing a slot gap at full speed)
    q_heading: float = 4.0  # 1/rad^2: 0.5 rad costs 1
    q_terminal: float = 2.0  # terminal weight, multiple of Q at s = N
    alpha: float = 0.5  # weight of the neighbours' term of (16) (constant in U_i)
    margin_m: float = 60.0  # planning tightening of d_safe, d_com, zones and radar ranges
    # a vehicle whose agent is gone cannot avoid: planned against at d_safe + this (well clear)
    noncooperative_clearance_m: float = 300.0
    # move suppression on each step's change of the command relative to the reference:
    # without it the agents, replanning at once against each other's previous plans, flip
    # UAV1's speed command by ~56 m/s per step (docs/MODEL-CHOICES.md)
    r_speed: float = 0.01  # 1/(m/s)^2: a 10 m/s step costs 1
    r_heading: float = 300.0  # 1/rad^2: a 3.3 deg step costs 1
    d_low: float = paper.D_LOW
    # (30)'s step, per dimension in units of its width x sqrt(D) (optimizers.mutate)
    mutation_l: float = paper.MUTATION_L
    diversity: str = "x"  # "x" (DGQPSO_X) or "p" (DGQPSO_P)
    b_divergence: float = paper.B_DIVERGENCE
    warm_start: bool = True
    physics_dt_s: float = 0.05  # plant integration step


@dataclass(frozen=True)
class FsmConfig:
    position_tolerance_m: float = 150.0  # I2: slot error under this ...
    heading_tolerance_deg: float = 10.0  # ... and heading error under this
    speed_tolerance_mps: float = 15.0
    nfz_lookahead_m: float = 10000.0  # I3/I4 look-ahead along the current reference path
    plan_timeout_s: float = 5.0  # a UAV not heard of (directly or relayed) this long has left (I6)
    track_memory_s: float = 60.0  # ... but its last state, extrapolated, is avoided this long
    # a jammer's interference station leads the most radar-ward other UAV by this, towards
    # its radar (formation_core.jamming): d_safe + margin + 240 m of room to reach it
    jammer_lead_m: float = 800.0
    # S4 reshapes the formation around each jammer: EWR stations, the ADR strobe
    # (formation_core.jamming, docs/MODEL-CHOICES.md "S4 under jamming"); false: every
    # jammer keeps its slot and the DMPC's radar constraints alone shape the formation
    jammer_stations: bool = True


@dataclass(frozen=True)
class Blackout:
    start_s: float
    end_s: float
    id: int | None = None  # a vehicle, or None for all
    peer: int | None = None  # with id: only the link id <-> peer


@dataclass(frozen=True)
class NetworkConfig:
    latency_ms: float = 0.0
    loss: float = 0.0
    blackouts: tuple[Blackout, ...] = ()
    # simulated time from the state an agent acts on to its setpoint taking effect in the
    # vehicle: a compute latency, without wall-clock noise (0 <= it < dt_s)
    compute_delay_ms: float = 0.0


@dataclass(frozen=True)
class MonteCarloConfig:
    """`[montecarlo]`: what `formation-sitl mc` draws for each run (1 sigma, per axis)."""

    position_sigma_m: float = 100.0  # each vehicle's initial north and east
    speed_sigma_mps: float = 5.0  # initial speed (kept inside [v_min, v_max])
    heading_sigma_deg: float = 2.0  # initial heading
    threat_position_sigma_m: float = 0.0  # each radar's north and east
    nfz_position_sigma_m: float = 0.0  # each no-fly zone, moved as a whole
    loss_range: tuple[float, float] = (0.0, 0.2)  # plan loss probability, uniform
    latency_ms_range: tuple[float, float] = (0.0, 200.0)  # one-way latency, uniform
    blackout_probability: float = 0.0  # a run gets one blackout of one UAV ...
    blackout_duration_s: float = 10.0  # ... this long, at a uniform time
    agent_crash_probability: float = 0.0  # a run loses one agent (agent_crash) ...
    agent_crash_window_s: tuple[float, float] | None = None  # ... at a uniform time in this


@dataclass(frozen=True)
class Scenario:
    name: str
    duration_s: float
    dt_s: float
    seed: int
    origin: Origin
    limits: Limits
    formation: FormationConfig
    reference: ReferenceConfig
    vehicles: tuple[VehicleInit, ...]
    ewr: tuple[EWR, ...] = ()
    adr: tuple[ADR, ...] = ()
    nfz: tuple[NFZ, ...] = ()
    events: tuple[ScenarioEvent, ...] = ()
    dmpc: DmpcConfig = field(default_factory=DmpcConfig)
    fsm: FsmConfig = field(default_factory=FsmConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    montecarlo: MonteCarloConfig = field(default_factory=MonteCarloConfig)
    source: str = "<scenario>"

    @property
    def steps(self) -> int:
        return round(self.duration_s / self.dt_s)

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(v.id for v in self.vehicles)

    def vehicle(self, vid: int) -> VehicleInit:
        for v in self.vehicles:
            if v.id == vid:
                return v
        raise KeyError(vid)

    def with_dmpc(self, **changes: Any) -> Scenario:
        return replace(self, dmpc=replace(self.dmpc, **changes))


# --------------------------------------------------------------------------- parsing


def _check_pattern(t: Reader, slots: list[Slot], d_safe: float, d_com: float,
                   comm: str) -> None:
    """A generated formation must itself be safe and connected."""
    if len(slots) < 2:
        return
    d = pairwise_distances([s.forward_m for s in slots], [s.right_m for s in slots])
    pair = d[np.triu_indices(len(slots), 1)]
    if pair.min() < d_safe - 1e-6:
        t.fail("spacing_m", f"slots {pair.min():.0f} m apart, below d_safe_m ({d_safe:g})")
    if comm == "all_pairs" and pair.max() > d_com + 1e-6:
        t.fail("count", f"the formation spans {pair.max():.0f} m, beyond d_com_m ({d_com:g}) "
                        "with comm = \"all_pairs\"")
    if comm == "connected" and not is_connected(d <= d_com + 1e-6):
        t.fail("spacing_m", f"slots out of radio range of each other at d_com_m ({d_com:g})")


def loiter_sense_away(north_m: float, east_m: float, ref_north_m: float, ref_east_m: float,
                      ref_heading_rad: float) -> int:
    """The failsafe loiter sense that turns a UAV at (north_m, east_m) away from the
    formation about the reference point: counter-clockwise (-1) left of the reference
    course, clockwise (+1) on or right of it (MODEL.md frames)."""
    right_m = (-(north_m - ref_north_m) * math.sin(ref_heading_rad)
               + (east_m - ref_east_m) * math.cos(ref_heading_rad))
    return -1 if right_m < -1e-6 else 1


def _default_loiter(north_m: float, east_m: float, reference: ReferenceConfig) -> int:
    """The failsafe loiter's default sense: `loiter_sense_away` from the start position about
    the reference start."""
    return loiter_sense_away(north_m, east_m, reference.north_m, reference.east_m,
                             math.radians(reference.heading_deg))


def _pattern_vehicles(formation: FormationConfig, reference: ReferenceConfig,
                      seed: int) -> list[VehicleInit]:
    """UAVs 1..count at their generated slots about the reference start (MODEL.md frames),
    at the first segment's speed and the reference heading."""
    offsets = np.array([[s.right_m, s.forward_m] for s in formation.slots])
    chi0 = math.radians(reference.heading_deg)
    ne = start_positions(offsets, reference.north_m, reference.east_m, chi0,
                         formation.start_scatter_m, seed)
    return [VehicleInit(id=k + 1, north_m=float(n), east_m=float(e),
                        speed_mps=reference.segments[0].speed_mps,
                        heading_deg=reference.heading_deg,
                        loiter_direction=_default_loiter(float(n), float(e), reference))
            for k, (n, e) in enumerate(ne)]


def parse_scenario(data: Mapping[str, Any], source: str = "<scenario>") -> Scenario:
    """Validate a parsed TOML document and build the :class:`Scenario`.

    The tables are read in this order, and the first problem found is the error."""
    root = Reader(source, "", data)
    name, duration_s, dt_s, seed = _scenario_table(root)
    origin = _origin(root)
    limits = _limits(root)
    formation = _formation(root)
    bounds = None if limits.heading_min_deg is None or limits.heading_max_deg is None \
        else (limits.heading_min_deg, limits.heading_max_deg)
    reference = parse_reference(root, Flight(
        limits.v_min_mps, limits.v_max_mps, limits.dheading_max_dps, bounds,
        formation.radius_m, origin.lat_deg, origin.lon_deg, dt_s, duration_s), source)
    vehicles, seen = _vehicles(root, limits, formation, reference, seed)
    ewr, adr, nfz = _threats(root)
    nfz += [_fence_zone(z) for z in reference.fences]  # after the scenario's own zones
    events = _events(root, seen, source)
    dmpc = _dmpc(root, source, dt_s)
    # a plan fits with every vehicle known, radar jammed, zone detoured (docs/WIRE.md v3)
    most = (lim.PLAN_MAX_BYTES - lim.PLAN_V3_FIXED_BYTES - lim.PLAN_V3_UAV_BYTES * len(vehicles)
            - lim.PLAN_DETOUR_BYTES * len(nfz)
            - lim.PLAN_RADAR_BYTES * (len(ewr) + len(adr))) // lim.PLAN_V3_STEP_BYTES
    if dmpc.horizon > most:
        raise ScenarioError(f"{source}: dmpc.horizon: must be <= {max(most, 0)} for a plan of "
                            f"{len(vehicles)} UAVs to fit {lim.PLAN_MAX_BYTES} bytes "
                            f"(got {dmpc.horizon})")
    fsm = _fsm(root, source, dt_s)
    network = _network(root, seen, dt_s)
    mc_r = optional_table(root, "montecarlo")
    montecarlo = MonteCarloConfig() if mc_r is None else _montecarlo(mc_r, duration_s)

    root.done()
    return Scenario(
        name=name, duration_s=duration_s, dt_s=dt_s, seed=seed, origin=origin,
        limits=limits, formation=formation, reference=reference, vehicles=tuple(vehicles),
        ewr=tuple(ewr), adr=tuple(adr), nfz=tuple(nfz), events=tuple(events),
        dmpc=dmpc, fsm=fsm, network=network, montecarlo=montecarlo, source=source,
    )


def _scenario_table(root: Reader) -> tuple[str, float, float, int]:
    """`[scenario]`: (name, duration_s, dt_s, seed)."""
    t = table(root, "scenario")
    name = t.string("name")
    duration_s = t.number("duration_s", gt=0, le=MAX_DURATION_S)
    dt_s = t.number("dt_s", ge=MIN_DT_S, le=10)
    steps = duration_s / dt_s
    if steps < 1 - 1e-9 or abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
        t.fail("duration_s", f"must be a whole number (>= 1) of dt_s = {dt_s:g} s control "
                             f"steps (got {duration_s:g})")
    seed = t.integer("seed", 1, ge=0)
    t.done()
    return name, duration_s, dt_s, seed


def _origin(root: Reader) -> Origin:
    t = table(root, "origin")
    origin = Origin(lat_deg=t.number("lat_deg", ge=-90, le=90),
                    lon_deg=t.number("lon_deg", ge=-180, le=180),
                    alt_m=t.number("alt_m", ge=-500, le=20000))
    t.done()
    return origin


def _limits(root: Reader) -> Limits:
    t = table(root, "limits")
    v_min = t.number("v_min_mps", gt=0)
    v_max = t.number("v_max_mps", gt=0)
    if v_max < v_min:
        t.fail("v_max_mps", f"must be >= v_min_mps ({v_max:g} < {v_min:g})")
    h_min = t.number("heading_min_deg", None, ge=-360, le=360)
    h_max = t.number("heading_max_deg", None, ge=-360, le=360)
    if (h_min is None) != (h_max is None):
        t.fail("heading_max_deg" if h_max is None else "heading_min_deg",
               "heading_min_deg and heading_max_deg go together")
    if h_min is not None and h_max is not None and not 0 < (h_max - h_min) < 360:
        t.fail("heading_max_deg", "must exceed heading_min_deg by less than 360")
    limits = Limits(
        v_min_mps=v_min, v_max_mps=v_max, dv_max_mps2=t.number("dv_max_mps2", gt=0),
        dheading_max_dps=t.number("dheading_max_dps", gt=0),
        alpha_v=t.number("alpha_v", ge=1.0), alpha_heading=t.number("alpha_heading", ge=1.0),
        heading_min_deg=h_min, heading_max_deg=h_max)
    t.done()
    return limits


def _formation(root: Reader) -> FormationConfig:
    """`[formation]`: its slots given, or generated from a pattern (then checked)."""
    t = table(root, "formation")
    d_safe = t.number("d_safe_m", gt=0)
    d_com = t.number("d_com_m", gt=0)
    if d_com <= d_safe:
        t.fail("d_com_m", f"must be > d_safe_m ({d_com:g} <= {d_safe:g})")
    comm = t.string("comm", choices=("all_pairs", "connected"))
    pattern = spacing = None
    scatter = 0.0
    if t.has("pattern"):
        if t.has("slots"):
            t.fail("slots", "give either slots or pattern, not both")
        pattern = t.string("pattern", choices=PATTERNS)
        count = t.integer("count", ge=1)
        if count > lim.MAX_UAV_ID:
            t.fail("count", f"must be <= {lim.MAX_UAV_ID} (MAVLink system ids; got {count})")
        spacing = t.number("spacing_m", gt=0)
        scatter = t.number("start_scatter_m", 0.0, ge=0)
        slots = [Slot(right_m=float(r), forward_m=float(f))
                 for r, f in pattern_offsets(pattern, count, spacing)]
        _check_pattern(t, slots, d_safe, d_com, comm)
    else:
        for key in ("count", "spacing_m", "start_scatter_m"):
            if t.has(key):
                t.fail(key, "only with pattern")
        slots = []
        for s in tables(t, "slots"):
            slots.append(Slot(right_m=s.number("right_m"), forward_m=s.number("forward_m")))
            s.done()
        if not slots:
            t.fail("slots", "needs at least one slot (or a pattern)")
    formation = FormationConfig(
        d_safe_m=d_safe, d_com_m=d_com, comm=comm, slots=tuple(slots), pattern=pattern,
        spacing_m=spacing, start_scatter_m=scatter,
    )
    t.done()
    return formation


def _vehicles(root: Reader, limits: Limits, formation: FormationConfig,
              reference: ReferenceConfig, seed: int) -> tuple[list[VehicleInit], set[int]]:
    """`[[vehicles]]`, or the pattern's when there are none; and the ids of those given
    (the ids events and blackouts may name)."""
    vehicles = []
    seen: set[int] = set()
    for v in tables(root, "vehicles"):
        vid = v.integer("id", ge=1)
        if vid > lim.MAX_UAV_ID:
            v.fail("id", f"must be a MAVLink system id 1..{lim.MAX_UAV_ID} (got {vid})")
        if vid in seen:
            v.fail("id", f"duplicate vehicle id {vid}")
        seen.add(vid)
        speed = v.number("speed_mps", gt=0)
        if not limits.v_min_mps <= speed <= limits.v_max_mps:
            v.fail("speed_mps", f"must lie in [v_min_mps, v_max_mps] (got {speed:g})")
        east_m, north_m = v.number("east_m"), v.number("north_m")
        side = "cw" if _default_loiter(north_m, east_m, reference) > 0 else "ccw"
        loiter = v.string("loiter", side, choices=("cw", "ccw"))
        vehicles.append(VehicleInit(
            id=vid, east_m=east_m, north_m=north_m, speed_mps=speed,
            heading_deg=v.number("heading_deg", ge=-360, le=360),
            loiter_direction=1 if loiter == "cw" else -1))
        v.done()
    if vehicles and formation.start_scatter_m > 0:
        root.fail("formation.start_scatter_m", "only when the pattern places the vehicles "
                  "(no [[vehicles]])")
    if not vehicles and formation.pattern is not None:
        vehicles = _pattern_vehicles(formation, reference, seed)
    if not vehicles:
        root.fail("vehicles", "needs at least one [[vehicles]] entry (or a formation pattern)")
    slots = formation.slots
    if len(vehicles) > len(slots):
        root.fail("vehicles", f"{len(vehicles)} vehicles but only {len(slots)} formation slots")
    return vehicles, seen


def _threats(root: Reader) -> tuple[list[EWR], list[ADR], list[NFZ]]:
    """`[threats]`: its radars and no-fly zones (none when absent)."""
    ewr: list[EWR] = []
    adr: list[ADR] = []
    nfz: list[NFZ] = []
    threats = optional_table(root, "threats")
    if threats is None:
        return ewr, adr, nfz
    for r in tables(threats, "ewr"):
        rng = r.number("range_m", gt=0)
        ewr.append(EWR(
            east_m=r.number("east_m"), north_m=r.number("north_m"), range_m=rng,
            jam_m=r.number("jam_m", ge=0),
            sense_range_m=r.number("sense_range_m", ge=rng),
        ))
        r.done()
    for r in tables(threats, "adr"):
        rng = r.number("range_m", gt=0)
        adr.append(ADR(
            east_m=r.number("east_m"), north_m=r.number("north_m"), range_m=rng,
            beam_deg=r.number("beam_deg", gt=0, lt=360),
            jam_m=r.number("jam_m", ge=0),
            sense_range_m=r.number("sense_range_m", ge=rng),
        ))
        r.done()
    for r in tables(threats, "nfz"):
        nfz.append(_nfz(r))
        r.done()
    threats.done()
    return ewr, adr, nfz


def _nfz(r: Reader) -> NFZ:
    """One `[[threats.nfz]]`: a circle, or a polygon within its enclosing circle."""
    if not r.has("polygon_m"):
        return NFZ(east_m=r.number("east_m"), north_m=r.number("north_m"),
                   radius_m=r.number("radius_m", gt=0))
    for k in ("east_m", "north_m", "radius_m"):
        if r.has(k):
            r.fail(k, "give either polygon_m or east_m/north_m/radius_m, not both")
    pts = r.array("polygon_m")
    poly: list[tuple[float, float]] = []
    for j, p in enumerate(pts):
        if (
            not isinstance(p, list)
            or len(p) != 2
            or not all(isinstance(c, int | float) and not isinstance(c, bool)
                       and math.isfinite(c) for c in p)
        ):
            r.fail(f"polygon_m[{j}]", "must be [east_m, north_m] of finite numbers")
        poly.append((float(p[0]), float(p[1])))
    if len(poly) < 3:
        r.fail("polygon_m", f"needs at least 3 vertices (got {len(poly)})")
    ce, cn, rad = min_enclosing_circle(poly)
    if not rad > 0:
        r.fail("polygon_m", "vertices must span an area (enclosing radius is 0)")
    return NFZ(east_m=ce, north_m=cn, radius_m=rad, polygon_m=tuple(poly))


def _fence_zone(z: ms.FenceZone) -> NFZ:
    """A mission's exclusion fence as a no-fly zone (a polygon within its enclosing circle,
    as `[[threats.nfz]]`'s)."""
    if z.polygon_en is None:
        return NFZ(east_m=z.east_m, north_m=z.north_m, radius_m=z.radius_m)
    ce, cn, rad = min_enclosing_circle(list(z.polygon_en))
    return NFZ(east_m=ce, north_m=cn, radius_m=rad, polygon_m=z.polygon_en)


def _mission_rows(e: Reader, source: str) -> tuple[tuple, ...]:
    """A mission event's `plan`: a WPL file (relative to the scenario's), as uploaded."""
    plan = e.string("plan")
    path = Path(plan) if Path(plan).is_absolute() else Path(source).parent / plan
    try:
        return ms.wpl_rows(path.read_text(encoding="utf-8"), str(path))
    except (OSError, UnicodeDecodeError, ms.MissionError) as exc:
        e.fail("plan", str(exc))  # raises
        return ()


def _events(root: Reader, seen: set[int], source: str) -> list[ScenarioEvent]:
    """`[[events]]`, each of a vehicle in `seen` when it names one."""
    events = []
    for e in tables(root, "events"):
        ev = ScenarioEvent(t_s=e.number("t_s", ge=0),
                           event=e.string("event", choices=EVENT_NAMES),
                           id=e.integer("id", None, ge=1))
        if ev.event in ("leave", "join", "agent_crash", "mission") and ev.id is None:
            e.fail("id", f"event {ev.event!r} needs the vehicle id")
        if ev.event == "mission":
            ev = replace(ev, items=_mission_rows(e, source))
        if ev.id is not None and ev.id not in seen:
            e.fail("id", f"no vehicle with id {ev.id}")
        events.append(ev)
        e.done()
    return events


def _dmpc(root: Reader, source: str, dt_s: float) -> DmpcConfig:
    """`[dmpc]` (defaults when absent), within the bounds that keep a run finite."""
    dmpc_r = optional_table(root, "dmpc")
    dmpc = DmpcConfig() if dmpc_r is None else dataclass_from(dmpc_r, DmpcConfig, DmpcConfig())
    if dmpc.optimizer not in ("rqpso", "qpso", "pso"):
        raise ScenarioError(f"{source}: dmpc.optimizer: must be one of rqpso, qpso, pso "
                            f"(got {dmpc.optimizer!r})")
    if dmpc.diversity not in ("x", "p"):
        raise ScenarioError(f"{source}: dmpc.diversity: must be one of x, p "
                            f"(got {dmpc.diversity!r})")
    if not 0.0 <= dmpc.noncooperative_clearance_m <= 1.0e5:
        raise ScenarioError(f"{source}: dmpc.noncooperative_clearance_m: must be in "
                            f"[0, 100000] (got {dmpc.noncooperative_clearance_m:g})")
    if dmpc.horizon > 60:
        raise ScenarioError(f"{source}: dmpc.horizon: must be <= 60 (got {dmpc.horizon})")
    if not 2 <= dmpc.particles <= MAX_PARTICLES:
        raise ScenarioError(f"{source}: dmpc.particles: must be in 2..{MAX_PARTICLES} "
                            f"(got {dmpc.particles})")
    if dmpc.iterations > MAX_ITERATIONS:
        raise ScenarioError(f"{source}: dmpc.iterations: must be <= {MAX_ITERATIONS} "
                            f"(got {dmpc.iterations})")
    if not dt_s / MAX_SUBSTEPS <= dmpc.physics_dt_s <= dt_s:
        raise ScenarioError(f"{source}: dmpc.physics_dt_s: must be in [dt_s/{MAX_SUBSTEPS}, "
                            f"dt_s] = [{dt_s / MAX_SUBSTEPS:g}, {dt_s:g}] "
                            f"(got {dmpc.physics_dt_s:g})")
    return dmpc


def _fsm(root: Reader, source: str, dt_s: float) -> FsmConfig:
    fsm_r = optional_table(root, "fsm")
    fsm = FsmConfig() if fsm_r is None else dataclass_from(fsm_r, FsmConfig, FsmConfig())
    if fsm.plan_timeout_s < dt_s:
        # a UAV publishes once per control step: a shorter timeout loses everyone every step
        raise ScenarioError(f"{source}: fsm.plan_timeout_s: must be >= dt_s = {dt_s:g} "
                            f"(got {fsm.plan_timeout_s:g})")
    return fsm


def _network(root: Reader, seen: set[int], dt_s: float) -> NetworkConfig:
    """`[network]` (a perfect one when absent), its blackouts of vehicles in `seen`."""
    net_r = optional_table(root, "network")
    if net_r is None:
        return NetworkConfig()
    blackouts = []
    for b in tables(net_r, "blackouts"):
        bo = Blackout(start_s=b.number("start_s", ge=0), end_s=b.number("end_s", ge=0),
                      id=b.integer("id", None, ge=1), peer=b.integer("peer", None, ge=1))
        if bo.end_s <= bo.start_s:
            b.fail("end_s", f"must be > start_s ({bo.end_s:g} <= {bo.start_s:g})")
        if bo.peer is not None and bo.id is None:
            b.fail("peer", "needs id (a link is id <-> peer)")
        for k, val in (("id", bo.id), ("peer", bo.peer)):
            if val is not None and val not in seen:
                b.fail(k, f"no vehicle with id {val}")
        blackouts.append(bo)
        b.done()
    network = NetworkConfig(
        latency_ms=net_r.number("latency_ms", 0.0, ge=0, le=60000),
        loss=net_r.number("loss", 0.0, ge=0, le=1),
        blackouts=tuple(blackouts),
        compute_delay_ms=net_r.number("compute_delay_ms", 0.0, ge=0, le=60000),
    )
    if network.compute_delay_ms >= dt_s * 1000.0:
        net_r.fail("compute_delay_ms", f"must be < dt_s = {dt_s * 1000.0:g} ms "
                   f"(got {network.compute_delay_ms:g})")
    net_r.done()
    return network


def _montecarlo(t: Reader, duration_s: float) -> MonteCarloConfig:
    """`[montecarlo]`: what each run draws, within bounds."""
    d = MonteCarloConfig()
    span = t.span
    cfg = MonteCarloConfig(
        position_sigma_m=t.number("position_sigma_m", d.position_sigma_m, ge=0, le=1e5),
        speed_sigma_mps=t.number("speed_sigma_mps", d.speed_sigma_mps, ge=0, le=1e3),
        heading_sigma_deg=t.number("heading_sigma_deg", d.heading_sigma_deg, ge=0, le=180),
        threat_position_sigma_m=t.number("threat_position_sigma_m", d.threat_position_sigma_m,
                                         ge=0, le=1e6),
        nfz_position_sigma_m=t.number("nfz_position_sigma_m", d.nfz_position_sigma_m,
                                      ge=0, le=1e6),
        loss_range=span("loss_range", d.loss_range, 0.0, 1.0),
        latency_ms_range=span("latency_ms_range", d.latency_ms_range, 0.0, 60000.0),
        blackout_probability=t.number("blackout_probability", d.blackout_probability,
                                      ge=0, le=1),
        blackout_duration_s=t.number("blackout_duration_s", d.blackout_duration_s, gt=0,
                                     le=MAX_DURATION_S),
        agent_crash_probability=t.number("agent_crash_probability", d.agent_crash_probability,
                                         ge=0, le=1),
        agent_crash_window_s=span("agent_crash_window_s", None, 0.0, duration_s),
    )
    t.done()
    return cfg


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; every problem is a one-line ScenarioError."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"{p}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{p}: not UTF-8 text (byte {exc.start})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{p}: not valid TOML: {exc}") from None
    return parse_scenario(data, source=str(p))
