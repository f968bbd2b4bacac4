"""Where each member flies (MODEL.md §3, §4, §7): the current reference, the slots, the
cooperative tasks' places (jammer stations, the ADR strobe), the failsafe loiter's sense of
a place; and who gets which slot and which radar to jam.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from formation_core.geometry import assign_slots, is_connected, pairwise_distances
from formation_core.jamming import (
    jammer_stations,
    radar_of,
    stationed,
    strobe_places,
    strobe_task,
)
from formation_core.plan import FormationView
from formation_core.reference import ReferenceSamples, current_reference, slot_positions
from formation_core.scenario import Scenario, loiter_sense_away

MAX_SLOT_SETS = 5000  # slot sets tried for a connected formation around its jammers' gaps

Positions = Mapping[int, NDArray[np.float64]]  # id -> (north_m, east_m)


def radar_position(scenario: Scenario, key: str) -> tuple[float, float, float]:
    """(north_m, east_m, sense_range_m) of a radar key."""
    r = radar_of(scenario, key)
    return r.north_m, r.east_m, r.sense_range_m


class FormationPlaces:
    """The places of the members under a view: its reference, slots and tasks."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self._references: dict[tuple[tuple[float, int], ...], ReferenceSamples] = {}
        # the tasks' layouts are held back (everyone flies the slots) while a vehicle that
        # will not give way is near (`FormationAgent._noncooperative_near`, each step)
        self.hold_slots = False

    def reference(self, view: FormationView) -> ReferenceSamples:
        """The reference of `view`'s detour chain."""
        # memoised by detour chain here: the shared cache keys on the whole scenario, whose
        # hash (every nested field) cost 5 % of a 20-UAV `sim`
        detours = view.detours
        ref = self._references.get(detours)
        if ref is None:
            ref = self._references[detours] = current_reference(self.scenario, detours)
        return ref

    def forget(self) -> None:
        """Drop the memoised references (the scenario changed under them)."""
        self._references = {}

    def stationed(self, view: FormationView) -> set[int]:
        """The UAVs that fly a jammer station instead of their slot (none unless the
        scenario turns stations on)."""
        return stationed(view.jammers) if self.tasks_shape(view) else set()

    def tasks_shape(self, view: FormationView) -> bool:
        """Whether cooperative tasks may move anyone off their slot now."""
        return self.scenario.fsm.jammer_stations and not self.hold_slots and bool(view.jammers)

    def reshaped(self, view: FormationView) -> bool:
        """Whether a cooperative task moves anyone off their slot (`task_places`)."""
        return self.tasks_shape(view) and (
            bool(stationed(view.jammers)) or strobe_task(view.jammers) is not None)

    def task_places(self, view: FormationView, r: NDArray[np.float64],
                    ne: NDArray[np.float64]) -> dict[int, NDArray[np.float64]]:
        """(north_m, east_m) at the reference samples `r` (T, 4) of every member with a
        place under `view`'s tasks (`formation_core.jamming`): an ADR task puts everyone in
        its strobe behind its jammer (`strobe_places`), then each EWR's jammer takes its
        station ahead of the others (`jammer_stations`); the rest fly their slots (`ne`: the
        slot positions at `r`)."""
        sc = self.scenario
        jamming = self.stationed(view)
        places = {i: ne[:, s, :] for i, s in view.slots
                  if i not in jamming and i in view.members}
        task = strobe_task(view.jammers)
        # an ADR jammer that also flies an EWR station leaves the strobe out (everyone keeps
        # the slots, the DMPC's strobe constraints alone place them)
        if task is not None and task[1] in places:
            places = strobe_places(sc, r, places, *task)
        if jamming:
            places.update(jammer_stations(sc, r, places, view.jammers, sc.fsm.jammer_lead_m))
        return places

    def desired(self, view: FormationView, uid: int, times: NDArray[np.float64]
                ) -> NDArray[np.float64]:
        """Desired states (len(times), 4) of `uid` under `view`: its slot (MODEL.md §3), or,
        under a cooperative task, its place in the reshaped formation (`task_places`)."""
        return self.desired_of(view, [uid], times)[uid]

    def desired_of(self, view: FormationView, uids: Sequence[int],
                   times: NDArray[np.float64]) -> dict[int, NDArray[np.float64]]:
        """`desired` of several UAVs at the same times: the reference and the slot map (or
        the reshaped formation) are computed once. NaN for a UAV without a place."""
        r = self.reference(view).at(np.asarray(times, float)).reshape(-1, 4)
        out: dict[int, NDArray[np.float64]] = {}
        ne = slot_positions(self.scenario, r)  # `desired_states`' own operations
        jamming = self.stationed(view)
        places = {i: ne[:, s, :] for i in uids if (s := view.slot_of(i)) is not None
                  and i not in jamming}
        if self.reshaped(view):  # a task's places over the slots (members only)
            places.update(self.task_places(view, r, ne))
        for i in uids:
            if i in places:
                out[i] = r.copy()
                out[i][:, :2] = places[i]
            else:
                out[i] = np.full((len(r), 4), np.nan)
        return out

    def failsafe_sense(self, view: FormationView, uid: int, t_s: float) -> int | None:
        """The failsafe loiter sense that turns `uid` away from the formation from the place
        `view` gives it at `t_s` (`FormationAgent.failsafe_sense`)."""
        return self.sense_from(self.desired(view, uid, np.array([t_s]))[0], view, t_s)

    def sense_from(self, desired: NDArray[np.float64], view: FormationView,
                   t_s: float) -> int | None:
        """`failsafe_sense` from the desired state at t_s (a step has it already)."""
        if math.isnan(desired[0]):
            return None
        ref = self.reference(view).at(t_s)
        return loiter_sense_away(float(desired[0]), float(desired[1]), float(ref[0]),
                                 float(ref[1]), float(ref[3]))

    def assign(self, t_s: float, view: FormationView, members: frozenset[int],
               pos: Positions) -> tuple[tuple[int, int], ...]:
        """Slots for the members at their positions `pos` (MODEL.md §3): the assignment
        minimising the summed squared UAV-to-slot distance at the current reference point
        (Hungarian), made first for the UAVs that fly slots and then for the jammers among
        the slots left (a jammer flies its station and keeps its slot for when the task
        ends).

        The slots a jammer's station leaves empty must not cut the formation's radio graph
        (a leave keeps the plain assignment: the UAVs there hold the slots they have, which
        is quicker than moving one across to keep a planning margin): among
        the sets of slots that stay connected within d_com less the planning margin, the
        cheapest is taken (`slot_sets`). In the paper's layout the left-front
        slot is UAV5's only link (its others are exactly d_com); the EWR's jammer leaving
        it cut {3, 5} off from {1, 2, 4} at 146 s.
        """
        ref = self.reference(view).at(t_s)
        slots_ne = slot_positions(self.scenario, ref)
        jamming = self.stationed(view)
        out: list[tuple[int, int]] = []
        flying = [i for i in sorted(members) if i in pos and i not in jamming]
        jammers = [i for i in sorted(members) if i in pos and i in jamming]
        free = list(range(len(slots_ne)))
        if flying:
            p = np.array([pos[i] for i in flying]).reshape(-1, 2)
            best: tuple[float, list[int]] | None = None
            sets = self.slot_sets(slots_ne, min(len(flying), len(free))) if jammers \
                else [free]
            for keep in sets:
                cols = assign_slots(p[:len(keep)], slots_ne[keep])
                cost = float(((p[:len(keep)] - slots_ne[keep][cols]) ** 2).sum())
                if best is None or cost < best[0]:
                    best = (cost, [keep[int(c)] for c in cols])
            if best is not None:  # more UAVs than slots: the last ones get none
                out.extend(zip(flying, best[1], strict=False))
                free = [c for c in free if c not in best[1]]
        if jammers and free:
            group = jammers[:len(free)]
            cols = assign_slots(np.array([pos[i] for i in group]).reshape(-1, 2),
                                slots_ne[free])
            out.extend(zip(group, [free[int(c)] for c in cols], strict=True))
        return tuple(sorted(out))

    def slot_sets(self, slots_ne: NDArray[np.float64], n: int) -> list[list[int]]:
        """The sets of n slots the UAVs that fly slots may take: all of them when n covers
        every slot, else those whose radio graph (d_com less the planning margin) stays
        connected; all sets if none does or there are too many to try."""
        every = list(range(len(slots_ne)))
        if n >= len(every):
            return [every]
        if math.comb(len(every), n) > MAX_SLOT_SETS:
            return [every]
        reach = self.scenario.formation.d_com_m - self.scenario.dmpc.margin_m
        keep = [list(c) for c in itertools.combinations(every, n)
                if is_connected(pairwise_distances(slots_ne[list(c), 0],
                                                   slots_ne[list(c), 1]) <= reach)]
        return keep or [every]


def sensed_now(scenario: Scenario, radars: Sequence[str], pos: Positions) -> set[str]:
    """The radars within sense range of a UAV at `pos`."""
    out = set()
    for key in radars:
        rn, re, sense = radar_position(scenario, key)
        if any(math.hypot(p[0] - rn, p[1] - re) <= sense for p in pos.values()):
            out.add(key)
    return out


def choose_jammers(scenario: Scenario, radars: Sequence[str], view: FormationView,
                   members: frozenset[int], sensed: set[str], assign_new: bool,
                   pos: Positions, still_jamming: set[int]) -> tuple[tuple[str, int], ...]:
    """Keep assigned jammers that are still members (or in `still_jamming`) and whose radar
    is still sensed; a radar whose jammer left gets a new one, and with `assign_new` (I7)
    so does each newly sensed radar: the member nearest to it at `pos` (ties: lower id),
    preferring UAVs not already jamming (MODEL.md §4, 5.2)."""
    keep = {k: j for k, j in view.jammers if k in sensed and (
        j in members or j in still_jamming)}
    had = {k for k, _ in view.jammers}
    for key in radars:
        if key in keep or key not in sensed or not pos:
            continue
        if not assign_new and key not in had:
            continue
        rn, re, _ = radar_position(scenario, key)
        busy = set(keep.values())
        cands = sorted(
            pos, key=lambda i: (i in busy, math.hypot(pos[i][0] - rn, pos[i][1] - re), i)
        )
        keep[key] = cands[0]
    return tuple(sorted(keep.items()))
