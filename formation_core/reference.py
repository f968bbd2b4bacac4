"""Virtual leader (paper (4)-(6), MODEL.md §3 and §7 "No-fly zones and S5").

The mission reference is (4): a start point and heading, then piecewise-constant
(speed, turn rate) segments. The *current* reference is the mission with a chain of
no-fly-zone detours: each detour starts from the current reference at its entry time
and flies a guidance law around the inflated zone (tangent, arc along the zone, tangent
back) and onto the mission path again, within the heading bounds and a turn rate the
whole formation can follow. Every agent rebuilds the same path from the same
`FormationView.detours`, so the detour needs no extra message.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from formation_core.geometry import body_to_map
from formation_core.mission import turn_rate_limit_rps
from formation_core.scenario import NFZ, Limits, Scenario
from formation_core.vehicle import clamp_heading, clamp_heading_float, wrap, wrap_float

SUBSTEPS = 5  # leader integration steps per control step (detour guidance)
HEADING_RESERVE_RAD = math.radians(5.0)  # detours keep this far inside the heading bounds,
# so the UAVs keep lateral authority to re-form around a detoured leader


@dataclass(frozen=True)
class ReferenceSamples:
    """The reference sampled at `t0_s + k * dt_s`.

    Columns of `states`: north_m, east_m, speed_mps, heading_rad.
    """

    t0_s: float
    dt_s: float
    states: NDArray[np.float64]  # (K, 4)
    turn_rate_rps: NDArray[np.float64]  # (K,)

    def at(self, t_s: float | NDArray[np.float64]) -> NDArray[np.float64]:
        """Reference state(s) at t_s by linear interpolation (clamped to the sampled span).

        One time in Python floats, several as arrays: the same operations either way, bit
        for bit (minimum/maximum for np.clip, whose dispatch alone cost more than the rest).
        """
        last = len(self.states) - 2
        if isinstance(t_s, float | int):
            x = (float(t_s) - self.t0_s) / self.dt_s
            i = min(max(math.floor(x), 0), last)
            f = min(max(x - i, 0.0), 1.0)
            return self.states[i] * (1.0 - f) + self.states[i + 1] * f
        t = np.atleast_1d(np.asarray(t_s, float))
        x = (t - self.t0_s) / self.dt_s
        k = np.minimum(np.maximum(np.floor(x).astype(int), 0), last)
        w = np.minimum(np.maximum(x - k, 0.0), 1.0)[:, None]
        out = self.states[k] * (1.0 - w) + self.states[k + 1] * w
        return out[0] if np.ndim(t_s) == 0 else out

    def rate_at(self, t_s: float) -> float:
        k = int(np.clip(round((t_s - self.t0_s) / self.dt_s), 0, len(self.turn_rate_rps) - 1))
        return float(self.turn_rate_rps[k])


def formation_turn_rate_limit_rps(scenario: Scenario, speed_mps: float) -> float:
    """Largest reference turn rate the formation can follow.

    A slot at distance r from the leader flies at v + omega r on the outside of a turn and
    v - omega r inside; both must stay within [v_min, v_max] (with 20 % reserve for
    tracking), and omega cannot exceed the vehicle's own heading-rate limit.
    """
    lim = scenario.limits
    return turn_rate_limit_rps(lim.v_min_mps, lim.v_max_mps, lim.dheading_max_dps,
                               scenario.formation.radius_m, speed_mps)


def mission_reference(scenario: Scenario, extra_s: float) -> ReferenceSamples:
    """Equation (4) stepped at dt_s from t = 0 to duration + extra_s."""
    ref = scenario.reference
    dt = scenario.dt_s
    n = math.ceil((scenario.duration_s + extra_s) / dt) + 2
    states = np.empty((n, 4))
    rates = np.empty(n)
    north, east, chi = ref.north_m, ref.east_m, math.radians(ref.heading_deg)
    k_restart = -1 if ref.restart is None else round(ref.restart[0] / dt)
    for k in range(n):
        t = k * dt
        if k == k_restart:  # an uploaded mission flies on from the leader's state then
            north, east, chi = ref.restart[1:]  # type: ignore[index]
        seg = next((s for s in ref.segments if t < s.until_s), ref.segments[-1])
        v, omega = seg.speed_mps, math.radians(seg.turn_rate_dps)
        states[k] = (north, east, v, chi)
        rates[k] = omega
        north += v * math.cos(chi) * dt
        east += v * math.sin(chi) * dt
        chi += omega * dt
    return ReferenceSamples(0.0, dt, states, rates)


def inflated_radius_m(scenario: Scenario, zone: NFZ, extra_m: float = 0.0) -> float:
    """NFZ radius inflated by the formation's radius plus d_safe (MODEL.md §7, I3)."""
    return zone.radius_m + scenario.formation.radius_m + scenario.formation.d_safe_m + extra_m


def path_conflict(
    scenario: Scenario, ref: ReferenceSamples, t_s: float, lookahead_m: float, extra_m: float = 0.0
) -> int | None:
    """Index of the first NFZ whose inflated circle meets the reference within the look-ahead.

    The path is checked from the reference point at t_s along its samples until the
    travelled distance exceeds `lookahead_m`. Returns None when the path is clear (I4).
    """
    if not scenario.nfz:
        return None
    k0 = int(np.clip(math.floor((t_s - ref.t0_s) / ref.dt_s), 0, len(ref.states) - 1))
    pts = ref.states[k0:, :2]
    seg = np.hypot(*np.diff(pts, axis=0).T) if len(pts) > 1 else np.zeros(0)
    dist = np.concatenate([[0.0], np.cumsum(seg)])
    pts = pts[dist <= lookahead_m]
    best: tuple[float, int] | None = None
    for z, zone in enumerate(scenario.nfz):
        d = np.hypot(pts[:, 0] - zone.north_m, pts[:, 1] - zone.east_m)
        hit = np.flatnonzero(d < inflated_radius_m(scenario, zone, extra_m))
        if hit.size and (best is None or hit[0] < best[0]):
            best = (float(hit[0]), z)
    return None if best is None else best[1]


def _detour(
    scenario: Scenario, base: ReferenceSamples, t_entry_s: float, zone_index: int, extra_s: float
) -> ReferenceSamples:
    """Fly the virtual leader around one inflated zone from `t_entry_s`, back onto the mission.

    Guidance, evaluated every dt/SUBSTEPS: aim at a carrot on the mission path a fixed
    distance ahead of the leader's projection; when the line to the carrot cuts the zone,
    aim along the tangent to the zone on the side chosen at entry (the side reachable
    within the heading bounds with the smaller turn); on the zone boundary, follow it.
    The commanded heading is clamped to the formation's turn rate and to the heading bounds
    less a 5 deg reserve (so the UAVs keep lateral authority around the leader), except
    while the tangent is needed to clear the zone, which may use the whole range.
    """
    zone = scenario.nfz[zone_index]
    lim = scenario.limits
    radius = inflated_radius_m(scenario, zone, 2.0 * scenario.dmpc.margin_m)
    cn, ce = zone.north_m, zone.east_m
    lo, hi, lo_full, hi_full = _heading_bounds(lim)
    mission = mission_reference(scenario, extra_s)
    mpts = mission.states[:, :2]
    carrot_m = 3.0 * scenario.formation.radius_m + 2000.0

    dt = base.dt_s
    h = dt / SUBSTEPS
    k_entry = round((t_entry_s - base.t0_s) / dt)
    k_entry = int(np.clip(k_entry, 0, len(base.states) - 1))
    states = base.states.copy()
    rates = base.turn_rate_rps.copy()
    north, east, v, chi = states[k_entry]

    def tangent_heading(n: float, e: float, side: float) -> float:
        dn, de = cn - n, ce - e
        d = math.hypot(dn, de)
        bearing = math.atan2(de, dn)
        if d <= radius:  # on/inside the boundary: follow it, leaning outward
            return bearing - side * (math.pi / 2 + 0.2 * (radius - d) / max(radius, 1.0))
        return bearing - side * math.asin(radius / d)

    # side: +1 passes with the zone on the left (clockwise turn away, e.g. south of an
    # eastbound track), -1 with the zone on the right
    sides = []
    for side in (+1.0, -1.0):
        th = tangent_heading(north, east, side)
        feasible = math.isnan(lo) or abs(float(wrap(th - float(clamp_heading(th, lo, hi))))) < 1e-9
        sides.append((not feasible, abs(float(wrap(th - chi))), side))
    side = min(sides)[2]

    # the projection is sought on the path in force: an uploaded mission's from its start
    k_from = 0 if scenario.reference.restart is None else min(
        round(scenario.reference.restart[0] / dt), len(mpts) - 1)
    i_proj = k_from + int(np.argmin(np.hypot(mpts[k_from:, 0] - north,
                                             mpts[k_from:, 1] - east)))
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(mpts, axis=0).T))])
    j_rejoin = _rejoin_index(mpts, arc, (cn, ce, radius), i_proj, carrot_m)
    # plain floats in this inner loop: it runs ~1,400 times per detour, in every agent at the
    # same control step, and numpy's per-call overhead there made a stall of every agent
    mn, me = mpts[:, 0].tolist(), mpts[:, 1].tolist()
    arc_l = arc.tolist()
    n_m = len(mn)
    ks = np.arange(k_entry, len(states) - 1)
    v_next = mission.at((base.t0_s + ks * dt) + dt)[:, 2].tolist() if ks.size else []
    for k in range(k_entry, len(states) - 1):
        omega_max = formation_turn_rate_limit_rps(scenario, v)
        chi_start = chi
        for _ in range(SUBSTEPS):
            # projection onto the mission path: the nearest sample, walked to from the last
            # one (the leader moves less than a sample per substep; the path is smooth)
            best_d = math.hypot(mn[i_proj] - north, me[i_proj] - east)
            while i_proj + 1 < n_m:
                d_i = math.hypot(mn[i_proj + 1] - north, me[i_proj + 1] - east)
                if d_i >= best_d:
                    break
                best_d, i_proj = d_i, i_proj + 1
            while i_proj > 0:
                d_i = math.hypot(mn[i_proj - 1] - north, me[i_proj - 1] - east)
                if d_i >= best_d:
                    break
                best_d, i_proj = d_i, i_proj - 1
            j = min(bisect.bisect_left(arc_l, arc_l[i_proj] + carrot_m) + 1, n_m - 1)
            if i_proj < j_rejoin:
                j = max(j, j_rejoin)
            tn, te = mn[j], me[j]
            desired = math.atan2(te - east, tn - north)
            b_lo, b_hi = lo, hi
            if _segment_hits_circle(north, east, tn, te, cn, ce, radius):
                desired = tangent_heading(north, east, side)
                b_lo, b_hi = lo_full, hi_full  # clearing the zone may use the whole range
            desired = chi + wrap_float(desired - chi)
            desired = clamp_heading_float(desired, b_lo, b_hi)
            dchi = min(max(wrap_float(desired - chi), -omega_max * h), omega_max * h)
            chi_next = chi + dchi
            north += 0.5 * v * (math.cos(chi) + math.cos(chi_next)) * h
            east += 0.5 * v * (math.sin(chi) + math.sin(chi_next)) * h
            chi = chi_next
        v = v_next[k - k_entry]
        states[k + 1] = (north, east, v, chi)
        rates[k] = (chi - chi_start) / dt
    return ReferenceSamples(base.t0_s, dt, states, rates)


def _heading_bounds(lim: Limits) -> tuple[float, float, float, float]:
    """(lo, hi, lo_full, hi_full) in rad: the heading bounds less the detour's reserve, then
    the whole bounds (NaN: unbounded)."""
    lo = math.radians(lim.heading_min_deg) if lim.heading_min_deg is not None else math.nan
    hi = math.radians(lim.heading_max_deg) if lim.heading_max_deg is not None else math.nan
    lo_full, hi_full = lo, hi
    if not math.isnan(lo):
        reserve = min(HEADING_RESERVE_RAD, 0.25 * (hi - lo))
        lo, hi = lo + reserve, hi - reserve
    return lo, hi, lo_full, hi_full


def _rejoin_index(mpts: NDArray[np.float64], arc: NDArray[np.float64],
                  circle: tuple[float, float, float], i_proj: int, carrot_m: float) -> int:
    """The detour's rejoin target on the mission path `mpts` (arc length `arc`): the point a
    carrot's length beyond the last one inside the inflated zone `circle` (north, east,
    radius) from `i_proj` on; -1 when none is inside."""
    cn, ce, radius = circle
    inside = np.flatnonzero(np.hypot(mpts[:, 0] - cn, mpts[:, 1] - ce) < radius)
    inside = inside[inside >= i_proj]
    if not inside.size:
        return -1
    return min(int(np.searchsorted(arc, arc[inside[-1]] + carrot_m)) + 1, len(mpts) - 1)


def _segment_hits_circle(
    n0: float, e0: float, n1: float, e1: float, cn: float, ce: float, r: float
) -> bool:
    dn, de = n1 - n0, e1 - e0
    L2 = dn * dn + de * de
    if L2 == 0.0:
        return math.hypot(n0 - cn, e0 - ce) < r
    s = min(1.0, max(0.0, ((cn - n0) * dn + (ce - e0) * de) / L2))
    return math.hypot(n0 + s * dn - cn, e0 + s * de - ce) < r


@lru_cache(maxsize=64)
def _current_reference_cached(
    scenario: Scenario, detours: tuple[tuple[float, int], ...], extra_s: float
) -> ReferenceSamples:
    ref = mission_reference(scenario, extra_s)
    for t_entry, zone in detours:
        ref = _detour(scenario, ref, t_entry, zone, extra_s)
    return ref


def current_reference(
    scenario: Scenario, detours: tuple[tuple[float, int], ...] = ()
) -> ReferenceSamples:
    """The mission reference with the given detour chain applied, sampled at dt_s.

    Pure and cached: the same (scenario, detours) always gives the same path.
    """
    extra_s = (scenario.dmpc.horizon + 4) * scenario.dt_s + scenario.fsm.nfz_lookahead_m / max(
        min(s.speed_mps for s in scenario.reference.segments), 1.0
    )
    return _current_reference_cached(scenario, tuple(detours), float(extra_s))


def slot_positions(
    scenario: Scenario, ref_state: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Map positions (north, east) of all slots for reference state(s) (..., 4) -> (..., S, 2).

    MODEL.md §3 body-to-map rotation of the slot offsets (right_m, forward_m).
    """
    slots = scenario.formation.slots
    right = np.array([s.right_m for s in slots])
    forward = np.array([s.forward_m for s in slots])
    r = np.asarray(ref_state, float)
    n, e = body_to_map(
        r[..., None, 0], r[..., None, 1], r[..., None, 3], right, forward
    )
    return np.stack([n, e], axis=-1)


def desired_states(
    scenario: Scenario, ref: ReferenceSamples, slot: int, times_s: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Desired state [north, east, v_r, chi_r] of `slot` at the given times (MODEL.md §3).

    On a curved reference the slot's own speed differs from v_r by omega * right; the
    paper's desired state keeps v_r, and so does this (the speed weight is small).
    """
    r = ref.at(np.asarray(times_s, float))
    pos = slot_positions(scenario, r)[:, slot, :]
    out = r.copy()
    out[:, :2] = pos
    return out
