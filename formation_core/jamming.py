"""The formation's shape under cooperative jamming (paper Section 5.2 and 6, MODEL.md §7 S4).

A radar under a cooperative task has a jammer J (`FormationView.jammers`). The paper: the
formation "transforms based on this UAV and the reference trajectory point". This module is
that transformation, as a pure function of the reference, the slot table and the jammer
roles, so every agent derives the same desired states from the same view:

- without an ADR task, every UAV that jams no early-warning radar keeps its slot;
- an EWR's jammer leaves its slot for its *interference station*: on the line from the reference
  point towards its radar, `lead_m` beyond the most radar-ward of the others, so that
  every other UAV is behind it as the radar sees it. Under (7) a UAV i != J is seen while
  rho_i < rho_J - R_jam, so with the jammer leading by lead_m >= 0 everyone else is in the
  jammed shadow with a margin of lead_m + R_jam (to first order in formation size over
  range; the second-order term makes the others farther still).
- the station moves with the reference and turns with the bearing to the radar, so the
  shadow holds while the formation flies past it; it stays within the formation's radius
  plus d_safe of the reference point (`station_reach`), the footprint the no-fly-zone
  detours keep clear. Where that holds it back, the others' own radar constraints in the DMPC hold
  the shadow.
- an ADR task reshapes everyone (`strobe_places`): the strobe (8) is narrow (beta/2 = 5 deg
  is +-0.6 km at 7 km), so a station ahead of a wide formation's front alone leaves its
  flanks outside it (scenarios/swarm.toml: 12 detected vehicle-steps). Its jammer leads
  towards the radar and the others fly two abreast in rows behind it along the line of
  sight, R_adr and the planning margin beyond it.

A UAV jamming several EWRs leads in each of their directions; a later EWR's jammer falls
back behind an earlier one's; an EWR's jammer takes its station ahead of the strobe.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from formation_core.scenario import ADR, EWR, Scenario


def radar_keys(scenario: Scenario) -> list[str]:
    """Radar order used everywhere (ROLE bitmask, report columns): EWRs, then ADRs."""
    return [f"ewr{k}" for k in range(len(scenario.ewr))] + [
        f"adr{k}" for k in range(len(scenario.adr))
    ]


def radar_of(scenario: Scenario, key: str) -> EWR | ADR:
    """The radar of a key ("ewr0", "adr1")."""
    idx = int(key[3:])
    return scenario.ewr[idx] if key[:3] == "ewr" else scenario.adr[idx]


def radar_north_east(scenario: Scenario, key: str) -> tuple[float, float]:
    """(north_m, east_m) of a radar key."""
    r = radar_of(scenario, key)
    return r.north_m, r.east_m


def station_order(jammers: Sequence[tuple[str, int]]) -> list[tuple[str, int]]:
    """The tasks that get a station, in the order they are placed: EWRs, by radar key."""
    return sorted((kj for kj in jammers if kj[0][:3] == "ewr"), key=lambda kj: kj[0])


def stationed(jammers: Sequence[tuple[str, int]]) -> set[int]:
    """The UAVs that fly a station instead of their slot."""
    return {j for _, j in station_order(jammers)}


def station_reach(scenario: Scenario) -> float:
    """How far from the reference point a task may place a jammer: the formation's radius
    plus d_safe, the footprint the detours keep clear of every no-fly zone. (The radius
    alone, d_safe inside it, measured worse with an agent lost: paper scenario with
    stations, the lead's agent lost at 80 s, 18 steps in zone 2 against 16.)"""
    return scenario.formation.radius_m + scenario.formation.d_safe_m


def noncooperative_hold_radius(scenario: Scenario) -> float:
    """How near the reference point a vehicle whose agent is gone holds the tasks' layouts
    back (`FormationAgent._noncooperative_near`): the reach of a station, plus d_safe and
    the clearance kept from such a vehicle."""
    return (station_reach(scenario) + scenario.formation.d_safe_m
            + scenario.dmpc.noncooperative_clearance_m)


def within_reach(ref_ne: NDArray[np.float64], points_ne: NDArray[np.float64],
                 reach_m: float) -> NDArray[np.float64]:
    """`points_ne` (T, 2) pulled towards the reference point `ref_ne` (T, 2) to at most
    `reach_m` from it (`station_reach`).

    The reference keeps the formation's radius plus d_safe clear of every no-fly zone
    (I3's inflation, and each detour's), so a station within that reach never asks a
    jammer into a zone, and it moves with the reference instead of sliding along a zone's
    edge: a point held on a circle hugging a zone would have to turn with it, which the
    heading bounds need not allow (in the paper's scenario a station 620 m off zone 2,
    south-west of it, needed more than the 110 deg bound, and its jammer drifted 24 m in).
    """
    d = points_ne - ref_ne
    r = np.linalg.norm(d, axis=1)
    scale = np.minimum(1.0, reach_m / np.maximum(r, 1e-9))
    return ref_ne + d * scale[:, None]


def jammer_stations(
    scenario: Scenario,
    ref_states: NDArray[np.float64],
    slot_ne: Mapping[int, NDArray[np.float64]],
    jammers: Sequence[tuple[str, int]],
    lead_m: float,
) -> dict[int, NDArray[np.float64]]:
    """Interference station (north_m, east_m) of every jammer at each reference sample.

    `ref_states` (T, 4) reference north, east, speed, heading; `slot_ne` the (T, 2) slot
    positions of the UAVs that jam nothing; `jammers` ((radar key, uav), ...). Returns
    uav -> (T, 2) for each jammer.
    """
    ref = np.asarray(ref_states, float).reshape(-1, 4)[:, :2]
    placed: dict[int, NDArray[np.float64]] = {
        i: np.asarray(p, float).reshape(-1, 2) for i, p in slot_ne.items()}
    stations: dict[int, NDArray[np.float64]] = {}
    for key, j in station_order(jammers):
        rn, re = radar_north_east(scenario, key)
        toward = np.stack([rn - ref[:, 0], re - ref[:, 1]], axis=1)
        u = toward / np.maximum(np.linalg.norm(toward, axis=1, keepdims=True), 1e-9)
        others = [p for i, p in placed.items() if i != j]
        if others:
            # the most radar-ward of the others, as a distance along u from the reference
            front = np.max([np.einsum("tk,tk->t", p - ref, u) for p in others], axis=0)
        else:
            front = np.zeros(len(ref))
        need = front + lead_m
        if j in stations:  # it jams an earlier radar too: push it forward along this one
            have = np.einsum("tk,tk->t", stations[j] - ref, u)
            stations[j] = stations[j] + np.maximum(0.0, need - have)[:, None] * u
        else:
            stations[j] = ref + need[:, None] * u
        placed[j] = stations[j]
    reach = station_reach(scenario)
    stations = {j: within_reach(ref, p, reach) for j, p in stations.items()}
    # the reach can hold an EWR's station back: then no later EWR's jammer may lead it
    # (towards that radar) - it is not exempt from it - so it falls back, with room to pass
    room = scenario.formation.d_safe_m + scenario.dmpc.margin_m
    order = station_order(jammers)
    for key, j in order:
        rn, re = radar_north_east(scenario, key)
        toward = np.stack([rn - ref[:, 0], re - ref[:, 1]], axis=1)
        u = toward / np.maximum(np.linalg.norm(toward, axis=1, keepdims=True), 1e-9)
        limit = np.einsum("tk,tk->t", stations[j] - ref, u) - room
        # only the EWRs' placed after this one fall back (else two would push each other
        # back in turn)
        after = order[order.index((key, j)) + 1:]
        for q in dict.fromkeys(q for _, q in after):
            if q == j:
                continue
            excess = np.maximum(0.0, np.einsum("tk,tk->t", stations[q] - ref, u) - limit)
            if excess.any():
                stations[q] = within_reach(ref, stations[q] - excess[:, None] * u, reach)
    return stations


def strobe_task(jammers: Sequence[tuple[str, int]]) -> tuple[str, int] | None:
    """The ADR task that reshapes the formation into its strobe: the first by radar key."""
    adr = sorted(kj for kj in jammers if kj[0][:3] == "adr")
    return adr[0] if adr else None


def strobe_places(
    scenario: Scenario,
    ref_states: NDArray[np.float64],
    slot_ne: Mapping[int, NDArray[np.float64]],
    key: str,
    jammer: int,
) -> dict[int, NDArray[np.float64]]:
    """The formation inside an air-defence radar's jamming strobe (8): (north_m, east_m) of
    every UAV of `slot_ne` (its slot positions, (T, 2) at each reference sample) and of the
    jammer.

    The jammer leads towards the radar; the others fly two abreast in rows behind it along
    the radar's line of sight through it - the first row R_adr plus the planning margin
    farther from the radar than the jammer, each next row one spacing (d_safe plus twice
    the margin) farther, the two of a row one spacing apart across the line. A UAV there
    is rho_J + R_adr + margin or more from the radar and within atan(spacing / 2 / rho) of
    the jammer's bearing, which is inside beta/2 from a few kilometres out (5 deg: 3.5 km
    at the paper's 620 m spacing). The layout's centroid is the reference point and the
    jammer stays within the reach the detours keep clear (`within_reach`).

    Who flies where keeps the formation's order across the line of sight: the leftmost
    half of the others (by their slots, at the first sample) take the left column, the
    rest the right, each nearest the radar first; with an odd count the left column's last
    UAV flies on the line.
    """
    r = radar_of(scenario, key)
    fm = scenario.formation
    margin = scenario.dmpc.margin_m
    spacing = fm.d_safe_m + 2.0 * margin
    ref = np.asarray(ref_states, float).reshape(-1, 4)[:, :2]
    radar = np.array([r.north_m, r.east_m])
    others = sorted(i for i in slot_ne if i != jammer)
    n_rows = (len(others) + 1) // 2
    behind = r.jam_m + margin + spacing * np.arange(n_rows)  # each row's distance behind J
    along = [0.0, *(behind[k // 2] for k in range(len(others)))]
    lead = float(np.mean(along))
    u = radar - ref
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-9)
    reach = station_reach(scenario)
    jam = within_reach(ref, ref + lead * u, reach)
    w = radar - jam  # the line of sight through the jammer, towards the radar
    w /= np.maximum(np.linalg.norm(w, axis=1, keepdims=True), 1e-9)
    left = np.stack([w[:, 1], -w[:, 0]], axis=1)  # left of w, seen from behind: (e, -n)
    out = {jammer: jam}
    if not others:
        return out
    # sides and order from the slots, judged at the first sample
    side = {i: float((np.asarray(slot_ne[i], float).reshape(-1, 2)[0] - ref[0]) @ left[0])
            for i in others}
    depth = {i: float(-(np.asarray(slot_ne[i], float).reshape(-1, 2)[0] - ref[0]) @ u[0])
             for i in others}
    by_side = sorted(others, key=lambda i: (-side[i], i))  # leftmost first
    half = (len(others) + 1) // 2
    columns = [sorted(by_side[:half], key=lambda i: (depth[i], i)),
               sorted(by_side[half:], key=lambda i: (depth[i], i))]
    for c, column in enumerate(columns):
        across = 0.5 * spacing * (1.0 if c == 0 else -1.0)
        for row, i in enumerate(column):
            lone = len(others) % 2 == 1 and c == 0 and row == len(column) - 1
            out[i] = jam - behind[row] * w + (0.0 if lone else across) * left
    return out
