"""One onboard agent's logic: FSM formation manager + DMPC controller, as a pure function of
its inputs (MODEL.md §5, §7). The SITL agent process and `sim` both drive this class; only
how the inputs arrive differs (MAVLink + zenoh, or memory).

Each control step, `FormationAgent.step` takes the simulated time, the UAV's own state, the
plans it received (already filtered by the radio model), the liveliness set if the
transport has one, and the commands given to it; it returns the speed/heading command,
the plan to publish, and the transitions it made.

Agreement (MODEL.md §7): every agent publishes its `FormationView` inside its plan.
On receipt, the view with the larger (epoch, -author) is adopted (state, jammer roles,
slots, detours); the threat set and the gossip table of UAV states are merged by union and
latest-time. Membership is derived locally from the gossip table (a UAV not heard of,
directly or relayed, for `plan_timeout_s` and not vouched for by a fresh neighbour's plan is
gone: `present_ids`), so partitions heal by themselves. When
no message is lost, all agents that hear each other hold the same state and jammer roles
one step after a transition, two at most when transitions race.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from formation_core import dmpc
from formation_core.constraints import COMM_MODES, link_components
from formation_core.fsm import EVENT_BY_COMMAND, Step, apply_events
from formation_core.geometry import assign_slots, is_connected, pairwise_distances
from formation_core.jamming import (
    jammer_stations,
    radar_keys,
    radar_of,
    stationed,
    strobe_places,
    strobe_task,
)
from formation_core.plan import (
    I1,
    I2,
    I3,
    I4,
    I5,
    I6,
    I7,
    I8,
    I9,
    S1,
    S2,
    S3,
    S4,
    S5,
    FormationView,
    Plan,
)
from formation_core.reference import (
    ReferenceSamples,
    current_reference,
    path_conflict,
    slot_positions,
)
from formation_core.scenario import Scenario, loiter_sense_away
from formation_core.vehicle import (
    VehicleParams,
    loiter_direction_clear_of,
    loiter_radius_m,
    loiter_track,
    predict,
    wrap,
)

# within this of a vehicle whose agent is gone, commands are not smoothed (move suppression)
NONCOOPERATIVE_NEAR_M = 5000.0
MAX_SLOT_SETS = 5000  # slot sets tried for a connected formation around its jammers' gaps
S5_POSITION_WEIGHT = 0.2  # S5 relaxes slot tracking (MODEL.md §7); collision/comm/NFZ stay hard
TURN_DONE_RPS = math.radians(0.1)  # I4 waits until the detour's turn is flown
# a vehicle whose agent went silent holds its last command this long, then loiters: the
# vehicles' setpoint-loss timeout (FS_SP_TIMEOUT, 1 s by default, PX4's COM_OF_LOSS_T)
FAILSAFE_ASSUMED_S = 1.0
# position broadcasts heard: id -> (t_s, state, loiter centre north, east, radius or None)
Traffic = Mapping[int, tuple[float, Sequence[float], Sequence[float] | None]]


def present_ids(t_s: float, known: Mapping[int, tuple[float, ...]],
                plans: Mapping[int, Plan], timeout_s: float,
                advanced: Mapping[int, float] | None = None) -> set[int]:
    """The UAVs an agent counts as present at simulated time `t_s`.

    Present: news of it (its own plan, or relayed in another's `known` table) at most
    `timeout_s` old here; or vouched for by a plan at most `timeout_s` old whose sender had
    news of it at most `timeout_s` old at its own t0_s. The vouch is judged by the relayed
    entry's own time stamp, never by another vouch, so a UAV that falls silent is gone
    everywhere at most 2 x timeout_s later (the sender's next plan withdraws it after one
    timeout). It keeps a far UAV, heard only through neighbours, from flapping under loss:
    a leave then needs a neighbour's plans lost for a whole timeout, not one of two hops.

    Or its relayed news advanced here at most `timeout_s` ago (`advanced`: local time of the
    last relay that brought a newer time stamp already older than `timeout_s`). News ages
    about one step a hop, so across a long formation (a 100-UAV wedge: 15 hops) the time
    stamps alone are older than any timeout while the UAV is well; that they still advance
    is what says it is (gossip-style failure detection). A UAV that falls silent h hops away
    is gone about h steps + `timeout_s` after it did. Only news too old for the rules above
    counts this way, so a formation whose news is never that old is judged exactly as by
    them.
    """
    eps = 1e-9
    out = {i for i, k in known.items() if t_s - k[0] <= timeout_s + eps}
    for p in plans.values():
        if t_s - p.t0_s <= timeout_s + eps:
            out.update(e[0] for e in p.view.known if p.t0_s - e[1] <= timeout_s + eps)
    if advanced:
        out.update(i for i, t_adv in advanced.items() if t_s - t_adv <= timeout_s + eps)
    return out


def _straight(x0: Sequence[float], t0: float, times: NDArray[np.float64]
              ) -> NDArray[np.float64]:
    """State `x0` at `t0` extrapolated at constant speed and heading to `times`, (n, 4)."""
    return _straight_many(np.array([x0], dtype=float), np.array([t0], dtype=float), times)[0]


def _straight_many(x0: NDArray[np.float64], t0: NDArray[np.float64],
                   times: NDArray[np.float64]) -> NDArray[np.float64]:
    """`_straight` of each row of `x0` (m, 4) from its `t0` (m,), (m, n, 4)."""
    dt = times[None, :] - t0[:, None]
    v, chi = x0[:, 2:3], x0[:, 3:4]
    return np.stack([x0[:, 0:1] + v * np.cos(chi) * dt, x0[:, 1:2] + v * np.sin(chi) * dt,
                     np.broadcast_to(v, dt.shape), np.broadcast_to(chi, dt.shape)], axis=2)


def radar_position(scenario: Scenario, key: str) -> tuple[float, float, float]:
    """(north_m, east_m, sense_range_m) of a radar key."""
    r = radar_of(scenario, key)
    return r.north_m, r.east_m, r.sense_range_m


@dataclass(frozen=True)
class AgentOutput:
    t_s: float
    command: NDArray[np.float64]  # (2,) speed_cmd_mps, heading_cmd_rad
    plan: Plan
    view: FormationView
    steps: tuple[Step, ...]
    desired: NDArray[np.float64]  # (4,) desired state now (NaN outside formation)
    cost: float = math.nan
    violation: float = math.nan
    formation_cost: float = math.nan
    trace_cost: NDArray[np.float64] | None = None
    problem: dmpc.DmpcProblem | None = None
    solved: bool = False
    # the failsafe loiter's sense for this UAV's place now (FS_LOIT_DIR; None: no place)
    loiter_sense: int | None = None


@dataclass(frozen=True)
class PendingStep:
    """A control step prepared up to its DMPC solve (`FormationAgent.begin_step`).

    The solve reads only `problem`, `warm_start` and the agent's own generator, so the
    pending steps of different agents can be solved at once (`sim` on several cores)."""

    t_s: float
    own: NDArray[np.float64]  # (4,) the state the step started from
    steps: tuple[Step, ...]
    desired_now: NDArray[np.float64]  # (4,) NaN outside formation
    problem: dmpc.DmpcProblem | None = None  # None: nothing to solve (S1, or no slot)
    warm_start: NDArray[np.float64] | None = None


class FormationAgent:
    """The formation manager and DMPC controller of one UAV."""

    def __init__(
        self,
        scenario: Scenario,
        uav_id: int,
        *,
        optimizer: str | None = None,
        seed: int | None = None,
        compiled: bool = True,
        keep_problem: bool = False,
    ) -> None:
        if uav_id not in scenario.ids:
            raise ValueError(f"no vehicle {uav_id} in scenario {scenario.name!r}")
        self.scenario = scenario
        self.id = uav_id
        self.optimizer = optimizer or scenario.dmpc.optimizer
        self.solver = dmpc.SolverOptions.from_config(scenario.dmpc, self.optimizer)
        self.compiled = compiled
        self.keep_problem = keep_problem
        self.vehicle = VehicleParams.from_limits(scenario.limits, scenario.dt_s)
        cfg = scenario.dmpc
        self.weights = dmpc.DmpcWeights(cfg.q_pos, cfg.q_speed, cfg.q_heading, cfg.q_terminal)
        self.rng = np.random.default_rng([scenario.seed if seed is None else seed, uav_id])
        self.view = FormationView(state=S1, members=frozenset({uav_id}))
        self.known: dict[int, tuple[float, float, float, float, float]] = {}
        self.advanced: dict[int, float] = {}  # when relayed news of a UAV last moved on
        self.removed: set[int] = set()
        # position broadcasts heard (ADS-B-like, cooperative or not): id -> (t_s, state,
        # loiter centre north, east, radius or None)
        self.traffic: dict[int, tuple[float, tuple[float, ...], tuple[float, ...] | None]] = {}
        # the failsafe sense predicted for a silent vehicle, per (uid, its entry state)
        self._sense_memo: dict[tuple[int, tuple[float, ...]], int] = {}
        # each sender's newest plan (t0_s, view): the place its agent last set its sense by
        self._placed: dict[int, tuple[float, FormationView]] = {}
        self.alive_ids: frozenset[int] | None = None  # the transport's alive set, if any
        self.seq = 0
        self.prev_u: NDArray[np.float64] | None = None
        self.radars = radar_keys(scenario)
        self.state_since_s = 0.0
        self._references: dict[tuple[tuple[float, int], ...], ReferenceSamples] = {}

    # ------------------------------------------------------------------ helpers

    def reference(self, view: FormationView | None = None) -> ReferenceSamples:
        # memoised by detour chain here: the shared cache keys on the whole scenario, whose
        # hash (every nested field) cost 5 % of a 20-UAV `sim`
        detours = (view or self.view).detours
        ref = self._references.get(detours)
        if ref is None:
            ref = self._references[detours] = current_reference(self.scenario, detours)
        return ref

    def _positions(self, t_s: float, ids: Iterable[int]) -> dict[int, NDArray[np.float64]]:
        """Latest known (north, east) of the given UAVs, extrapolated to t_s."""
        out = {}
        for i in ids:
            if i in self.known:
                tk, n, e, v, chi = self.known[i]
                dt = t_s - tk
                out[i] = np.array([n + v * math.cos(chi) * dt, e + v * math.sin(chi) * dt])
        return out

    def _stationed(self, view: FormationView) -> set[int]:
        """The UAVs that fly a jammer station instead of their slot (none unless the
        scenario turns stations on)."""
        return stationed(view.jammers) if self.scenario.fsm.jammer_stations else set()

    def _reshaped(self, view: FormationView) -> bool:
        """Whether a cooperative task moves anyone off their slot (`_task_places`)."""
        return self.scenario.fsm.jammer_stations and (
            bool(stationed(view.jammers)) or strobe_task(view.jammers) is not None)

    def _task_places(self, view: FormationView, r: NDArray[np.float64],
                     ne: NDArray[np.float64]) -> dict[int, NDArray[np.float64]]:
        """(north_m, east_m) at the reference samples `r` (T, 4) of every member with a
        place under `view`'s tasks (`formation_core.jamming`): an ADR task puts everyone in
        its strobe behind its jammer (`strobe_places`), then each EWR's jammer takes its
        station ahead of the others (`jammer_stations`); the rest fly their slots (`ne`: the
        slot positions at `r`)."""
        sc = self.scenario
        jamming = self._stationed(view)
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

    def _desired(self, view: FormationView, uid: int, times: NDArray[np.float64]
                 ) -> NDArray[np.float64]:
        """Desired states (len(times), 4) of `uid` under `view`: its slot (MODEL.md §3), or,
        under a cooperative task, its place in the reshaped formation (`_task_places`)."""
        return self._desired_of(view, [uid], times)[uid]

    def _desired_of(self, view: FormationView, uids: Sequence[int],
                    times: NDArray[np.float64]) -> dict[int, NDArray[np.float64]]:
        """`_desired` of several UAVs at the same times: the reference and the slot map (or
        the reshaped formation) are computed once. NaN for a UAV without a place."""
        r = self.reference(view).at(np.asarray(times, float)).reshape(-1, 4)
        out: dict[int, NDArray[np.float64]] = {}
        ne = slot_positions(self.scenario, r)  # `desired_states`' own operations
        jamming = self._stationed(view)
        places = {i: ne[:, s, :] for i in uids if (s := view.slot_of(i)) is not None
                  and i not in jamming}
        if self._reshaped(view):  # a task's places over the slots (members only)
            places.update(self._task_places(view, r, ne))
        for i in uids:
            if i in places:
                out[i] = r.copy()
                out[i][:, :2] = places[i]
            else:
                out[i] = np.full((len(r), 4), np.nan)
        return out

    def _assign(
        self, t_s: float, view: FormationView, members: frozenset[int]
    ) -> tuple[tuple[int, int], ...]:
        """Slots for the members (MODEL.md §3): the assignment minimising the summed squared
        UAV-to-slot distance at the current reference point (Hungarian), made first for the
        UAVs that fly slots and then for the jammers among the slots left (a jammer flies
        its station and keeps its slot for when the task ends).

        The slots a jammer's station leaves empty must not cut the formation's radio graph
        (a leave keeps the plain assignment: the UAVs there hold the slots they have, which
        is quicker than moving one across to keep a planning margin): among
        the sets of slots that stay connected within d_com less the planning margin, the
        cheapest is taken (`_slot_sets`). In the paper's layout the left-front
        slot is UAV5's only link (its others are exactly d_com); the EWR's jammer leaving
        it cut {3, 5} off from {1, 2, 4} at 146 s.
        """
        ref = self.reference(view).at(t_s)
        slots_ne = slot_positions(self.scenario, ref)
        pos = self._positions(t_s, members)
        jamming = self._stationed(view)
        out: list[tuple[int, int]] = []
        flying = [i for i in sorted(members) if i in pos and i not in jamming]
        jammers = [i for i in sorted(members) if i in pos and i in jamming]
        free = list(range(len(slots_ne)))
        if flying:
            p = np.array([pos[i] for i in flying]).reshape(-1, 2)
            best: tuple[float, list[int]] | None = None
            sets = self._slot_sets(slots_ne, min(len(flying), len(free))) if jammers \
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

    def _slot_sets(self, slots_ne: NDArray[np.float64], n: int) -> list[list[int]]:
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

    def _sensed_now(self, t_s: float, members: frozenset[int]) -> set[str]:
        pos = self._positions(t_s, members)
        out = set()
        for key in self.radars:
            rn, re, sense = radar_position(self.scenario, key)
            if any(math.hypot(p[0] - rn, p[1] - re) <= sense for p in pos.values()):
                out.add(key)
        return out

    def _choose_jammers(
        self, t_s: float, view: FormationView, members: frozenset[int], sensed: set[str],
        assign_new: bool,
    ) -> tuple[tuple[str, int], ...]:
        """Keep assigned jammers that are still members and whose radar is still sensed; a
        radar whose jammer left gets a new one, and with `assign_new` (I7) so does each newly
        sensed radar: the member nearest to it (ties: lower id), preferring UAVs not already
        jamming (MODEL.md §4, 5.2)."""
        pos = self._positions(t_s, members)
        # a jammer whose agent is alive (the transport says so) and was heard of lately keeps
        # its task though a lossy link made it drop out of the members for a while: a new
        # jammer would start from its slot, and the radar would see the others until the
        # shape is rebuilt around it (paper scenario, 30 % loss: 22 detected steps)
        memory = self.scenario.fsm.track_memory_s
        keep = {k: j for k, j in view.jammers if k in sensed and (
            j in members or (self.alive_ids is not None and j in self.alive_ids
                             and t_s - self._news_t(j) <= memory + 1e-9))}
        had = {k for k, _ in view.jammers}
        for key in self.radars:
            if key in keep or key not in sensed or not pos:
                continue
            if not assign_new and key not in had:
                continue
            rn, re, _ = radar_position(self.scenario, key)
            busy = set(keep.values())
            cands = sorted(
                pos, key=lambda i: (i in busy, math.hypot(pos[i][0] - rn, pos[i][1] - re), i)
            )
            keep[key] = cands[0]
        return tuple(sorted(keep.items()))

    # ------------------------------------------------------------------ the step

    def _merge(self, t_s: float, own: NDArray[np.float64], plans: Mapping[int, Plan]) -> None:
        self.known[self.id] = (t_s, *map(float, own))
        timeout_s = self.scenario.fsm.plan_timeout_s
        for p in plans.values():
            # only a view that gives it a place: without one its agent sets nothing, and its
            # vehicle keeps the sense it was given last
            if p.view.slot_of(p.sender) is not None and (
                    p.sender not in self._placed or p.t0_s > self._placed[p.sender][0]):
                self._placed[p.sender] = (p.t0_s, p.view)
            entries = [(p.sender, p.t0_s, *map(float, p.state0)), *list(p.view.known)]
            for uid, tk, n, e, v, chi in entries:
                if uid == self.id:
                    continue
                if uid not in self.known or tk > self.known[uid][0]:
                    self.known[uid] = (tk, n, e, v, chi)
                    if uid != p.sender and t_s - tk > timeout_s + 1e-9:
                        # relayed news moved on, too old to count by its time stamp: many
                        # hops away (`present_ids`); nearer news counts by its stamp alone
                        self.advanced[uid] = t_s
        views = [self.view] + [p.view for p in plans.values()]
        best = max(views, key=FormationView.order_key)
        sensed = frozenset().union(*(v.sensed for v in views))
        if best.order_key() > self.view.order_key():
            if best.state != self.view.state:
                self.state_since_s = t_s
            self.view = replace(best, members=self.view.members)
        ready = frozenset().union(*(
            v.ready for v in views if v.epoch == self.view.epoch and v.state == self.view.state
        ))
        self.view = replace(self.view, sensed=sensed, ready=ready)

    def _own_ready(self, t_s: float, own: NDArray[np.float64], desired: NDArray) -> bool:
        """I2 for this UAV: own slot and heading errors within tolerance, pair constraints met
        among the members it knows of."""
        tol = self.scenario.fsm
        if not np.all(np.isfinite(desired)):
            return False
        if math.hypot(own[0] - desired[0], own[1] - desired[1]) > tol.position_tolerance_m:
            return False
        if abs(float(wrap(own[3] - desired[3]))) > math.radians(tol.heading_tolerance_deg):
            return False
        if abs(own[2] - desired[2]) > tol.speed_tolerance_mps:
            return False
        pos = self._positions(t_s, self.view.members)
        ids = sorted(pos)
        if len(ids) < 2:
            return True
        pts = np.array([pos[i] for i in ids])
        d = pairwise_distances(pts[:, 0], pts[:, 1])
        np.fill_diagonal(d, np.inf)
        f = self.scenario.formation
        if d.min() < f.d_safe_m:
            return False
        np.fill_diagonal(d, 0.0)
        if f.comm == "all_pairs":
            return bool(d[ids.index(self.id)].max() <= f.d_com_m)
        return is_connected(d <= f.d_com_m)

    def _raise_events(
        self, t_s: float, members: frozenset[int], sensed: set[str], commands: set[int]
    ) -> tuple[set[int], int | None]:
        v = self.view
        ev = set(commands)
        if members - v.members or self._unplaced(v, members):
            ev.add(I5)
        if v.members - members:
            ev.add(I6)
        if any(k in sensed and v.jammer_of(k) is None for k in self.radars):
            ev.add(I7)
        if any(k not in sensed for k, _ in v.jammers):
            ev.add(I8)
        zone = None
        ref = self.reference()
        lookahead = self.scenario.fsm.nfz_lookahead_m
        if v.state in (S2, S3, S4):
            zone = path_conflict(self.scenario, ref, t_s, lookahead)
            if zone is not None:
                ev.add(I3)
        if v.state == S5 and t_s > self.state_since_s:
            clear = path_conflict(self.scenario, ref, t_s, lookahead) is None
            turned = abs(ref.rate_at(t_s)) < TURN_DONE_RPS
            chi_r = float(ref.at(t_s)[3])
            tol = math.radians(self.scenario.fsm.heading_tolerance_deg)
            aligned = all(
                abs(float(wrap(self.known[i][4] - chi_r))) <= tol
                for i in members if i in self.known
            )
            if clear and turned and aligned and self._closed_up(t_s, members):
                ev.add(I4)
        # I2 is the readiness of this epoch's formation: a step that also changes the
        # formation (membership, tasks) starts a new one, which must be reached first
        if v.state in (S2, S4) and members <= v.ready and self.id in v.ready \
                and not ev & {I5, I6, I7, I8}:
            ev.add(I2)
        return ev, zone

    def _unplaced(self, view: FormationView, members: frozenset[int]) -> bool:
        """A member without a slot while a slot is free: a view adopted from an agent that
        saw it leave (and re-planned without it), kept by one that never did. Its join is
        this agent's to raise, or the UAV would fly on with no place and no solve."""
        if not view.slots or self.id in self.removed:
            return False  # S1: nobody has a slot; a UAV told to leave flies alone
        held = sum(1 for i, _ in view.slots if i in members)
        return held < len(self.scenario.formation.slots) and any(
            view.slot_of(i) is None for i in members)

    def _closed_up(self, t_s: float, members: frozenset[int]) -> bool:
        """I4's last condition: every member that jams nothing is back within the position
        tolerance of its slot, so S5 ends with the formation in shape (Table 5: S5 -> S2 ->
        S3 in one step at 73 s). A jammer is left out: its station may lie beyond a zone's
        edge, where it cannot be reached."""
        jamming = self._stationed(self.view)
        tol = self.scenario.fsm.position_tolerance_m
        pos = self._positions(t_s, members)
        now = np.array([t_s])
        for i in members:
            if i in jamming or i not in pos:
                continue
            des = self._desired(self.view, i, now)[0]
            if not np.all(np.isfinite(des[:2])):
                continue
            if math.hypot(pos[i][0] - des[0], pos[i][1] - des[1]) > tol:
                return False
        return True

    def step(
        self,
        t_s: float,
        own_state: NDArray[np.float64],
        plans: Mapping[int, Plan],
        *,
        alive: Iterable[int] | None = None,
        commands: Iterable[str | tuple[str, int]] = (),
        traffic: Traffic | None = None,
    ) -> AgentOutput:
        """One control step at simulated time `t_s` (see the module docstring).

        `traffic` are position broadcasts heard: id -> (t_s, state, loiter or None), where
        loiter is (centre north_m, east_m, radius_m) of a vehicle in its failsafe loiter.
        The same as `finish_step(p, solve_pending(p))` with `p = begin_step(...)`.
        """
        pending = self.begin_step(t_s, own_state, plans, alive=alive, commands=commands,
                                  traffic=traffic)
        return self.finish_step(pending, self.solve_pending(pending))

    def begin_step(
        self,
        t_s: float,
        own_state: NDArray[np.float64],
        plans: Mapping[int, Plan],
        *,
        alive: Iterable[int] | None = None,
        commands: Iterable[str | tuple[str, int]] = (),
        traffic: Traffic | None = None,
    ) -> PendingStep:
        """A step up to its solve: news merged, FSM stepped, the DMPC subproblem built."""
        own = np.asarray(own_state, float)
        sc = self.scenario
        for uid, (tb, xb, loiter) in (traffic or {}).items():
            if uid != self.id and (uid not in self.traffic or tb > self.traffic[uid][0]):
                self.traffic[uid] = (float(tb), tuple(map(float, xb)),
                                     None if loiter is None else tuple(map(float, loiter)))
        self.alive_ids = None if alive is None else frozenset(alive)
        # age-aware use of what was heard: a plan older than plan_timeout_s is ignored
        plans = {k: p for k, p in plans.items()
                 if k != self.id and t_s - p.t0_s <= sc.fsm.plan_timeout_s + 1e-9}
        if self.seq == 0:
            # the mission's initial layout is known in advance: a prior for the first steps,
            # until the other agents are heard (they leave after plan_timeout_s if never)
            for v in sc.vehicles:
                if v.id != self.id:
                    self.known.setdefault(v.id, (float(t_s), v.north_m, v.east_m, v.speed_mps,
                                                 math.radians(v.heading_deg)))
        self._merge(t_s, own, plans)

        cmd_events: set[int] = set()
        for c in commands:
            name, uid = (c, None) if isinstance(c, str) else c
            if name not in EVENT_BY_COMMAND:
                raise ValueError(f"unknown formation command {name!r}")
            if name == "leave" and uid is not None:
                self.removed.add(uid)
            elif name == "join" and uid is not None:
                self.removed.discard(uid)
            else:
                cmd_events.add(EVENT_BY_COMMAND[name])

        heard = present_ids(t_s, self.known, plans, sc.fsm.plan_timeout_s, self.advanced)
        if alive is not None:
            heard &= set(alive) | {self.id}
        members = frozenset((heard | {self.id}) - (self.removed - {self.id}))
        if self.id in self.removed:
            members = frozenset({self.id})
        sensed = self._sensed_now(t_s, members)
        self.view = replace(self.view, sensed=self.view.sensed | frozenset(sensed))

        events, zone = self._raise_events(t_s, members, sensed, cmd_events)
        state, steps = apply_events(self.view.state, events)
        view = replace(self.view, members=members)
        for st in steps:
            if st.event == I9:
                view = replace(view, slots=(), jammers=())
            elif st.event == I3 and zone is not None:
                view = replace(view, detours=(*view.detours, (float(t_s), zone)))
            elif st.event in (I1, I5, I6, I7, I8):
                if st.event != I1:
                    view = replace(view, jammers=self._choose_jammers(
                        t_s, view, members, sensed, assign_new=st.event == I7))
                view = replace(view, slots=self._assign(t_s, view, members))
        if steps:
            view = replace(view, state=state, epoch=view.epoch + 1, author=self.id,
                           ready=frozenset())
            if state != self.view.state:
                self.state_since_s = t_s
        self.view = view
        return self._pending(t_s, own, plans, tuple(steps))

    def _pending(
        self, t_s: float, own: NDArray[np.float64], plans: Mapping[int, Plan],
        steps: tuple[Step, ...],
    ) -> PendingStep:
        sc = self.scenario
        n = sc.dmpc.horizon
        view = self.view
        if view.state == S1 or view.slot_of(self.id) is None:
            return PendingStep(t_s=t_s, own=own, steps=steps, desired_now=np.full(4, np.nan))
        times = t_s + sc.dt_s * np.arange(1, n + 1)
        desired = self._desired(view, self.id, times)
        desired_now = self._desired(view, self.id, np.array([t_s]))[0]
        problem = self._problem(t_s, own, desired, plans, desired_now)
        warm = None
        if sc.dmpc.warm_start and self.prev_u is not None and len(self.prev_u) == 2 * n:
            warm = dmpc.shift_warm_start(self.prev_u, n)
        return PendingStep(t_s=t_s, own=own, steps=steps, desired_now=desired_now,
                           problem=problem, warm_start=warm)

    def solve_pending(self, pending: PendingStep) -> dmpc.DmpcSolution | None:
        """The step's DMPC solve (None when it has none). Touches only this agent's
        generator: safe to run beside other agents' solves (the compiled solve drops the GIL)."""
        if pending.problem is None:
            return None
        return dmpc.solve_problem(pending.problem, self.solver, self.rng,
                                  warm_start=pending.warm_start, compiled=self.compiled)

    def finish_step(self, pending: PendingStep,
                    sol: dmpc.DmpcSolution | None) -> AgentOutput:
        """The step after its solve: the command, the plan to publish, the ready flag."""
        if (sol is None) != (pending.problem is None):
            raise ValueError("finish_step: a solution is needed exactly when there is a problem")
        sc = self.scenario
        n = sc.dmpc.horizon
        t_s, own, steps, desired_now = pending.t_s, pending.own, pending.steps, pending.desired_now
        view = self.view
        out_kw: dict = {}
        if sol is None:
            u = np.concatenate([np.full(n, own[2]), np.full(n, own[3])])
            states = predict(own, u[None, :n], u[None, n:], self.vehicle)[0]
            self.prev_u = None
        else:
            problem = pending.problem
            self.prev_u = sol.u
            u = sol.u
            states = sol.states
            out_kw = dict(cost=sol.cost, violation=sol.violation,
                          formation_cost=sol.formation_cost, trace_cost=sol.trace_cost,
                          problem=problem if self.keep_problem else None, solved=True)
            if view.state in (S2, S4) and self._own_ready(t_s, own, desired_now):
                self.view = view = replace(view, ready=view.ready | {self.id})
        known = tuple(sorted((i, *k) for i, k in self.known.items()))
        self.view = view = replace(view, known=known)
        plan = Plan(sender=self.id, seq=self.seq, t0_s=float(t_s), dt_s=sc.dt_s,
                    state0=own.copy(), states=states, view=view)
        self.seq += 1
        return AgentOutput(t_s=t_s, command=np.array([u[0], u[n]]), plan=plan, view=view,
                           steps=steps, desired=desired_now,
                           loiter_sense=self._sense_from(desired_now, view, t_s), **out_kw)

    def failsafe_sense(self, view: FormationView, uid: int, t_s: float) -> int | None:
        """The failsafe loiter sense that turns `uid` away from the formation from the place
        `view` gives it at `t_s` (its slot, its jammer station or its place in the strobe):
        counter-clockwise (-1) left of the reference course, clockwise (+1) on or right of
        it - the scenario's rule for the start (`scenario.loiter_sense_away`). None when it
        has no place.

        The agent sets it on its vehicle (FS_LOIT_DIR) whenever it changes, and the others
        predict a vehicle whose agent is gone by the sense of its newest plan's view that
        gave it a place, so a UAV that moved to another side (slots reassigned, a jammer
        station, the ADR strobe) still turns away from the others. No hysteresis: a place
        on the course line itself can flip it from step to step (each flip is one
        PARAM_SET, and the prediction follows)."""
        return self._sense_from(self._desired(view, uid, np.array([t_s]))[0], view, t_s)

    def _sense_from(self, desired: NDArray[np.float64], view: FormationView,
                    t_s: float) -> int | None:
        """`failsafe_sense` from the desired state at t_s (a step has it already)."""
        if math.isnan(desired[0]):
            return None
        ref = self.reference(view).at(t_s)
        return loiter_sense_away(float(desired[0]), float(desired[1]), float(ref[0]),
                                 float(ref[1]), float(ref[3]))

    def _alive(self, uid: int) -> bool:
        """Its agent is alive as far as the transport tells (no alive set: assumed)."""
        return self.alive_ids is None or uid in self.alive_ids

    def _may_interact(self, t_s: float, own: NDArray[np.float64],
                      others: list[int]) -> list[int]:
        """Of `others`, those that may come within interaction range in the horizon, judged
        from their newest news before any track is built (the O(N) part of a step at scale).

        A vehicle moves at most max(v_max, its speed) from its news on, this UAV at most its
        reach; kept when that can bring it within max(d_com, d_safe + clearance) + margin, or
        NONCOOPERATIVE_NEAR_M for one whose agent is gone (`_problem`'s move suppression);
        a radar's jammer always; every member heard within the plan timeout (the link
        components are built from them: dropping one could split a component or lose a far
        one); everyone when this UAV jams a radar (its share of their shadow).
        `DmpcProblem.interacting` then keeps what the cost needs; this only spares the
        tracks of vehicles that cannot matter. A formation within that range keeps everyone.
        """
        view = self.view
        jammers = {view.jammer_of(k) for k in view.sensed}
        if self.id in jammers or not others:
            return others
        sc = self.scenario
        cfg = sc.dmpc
        horizon_s = cfg.horizon * sc.dt_s
        v_max = self.vehicle.v_max_mps
        reach = horizon_s * max(float(own[2]), v_max)
        near = max(sc.formation.d_com_m,
                   sc.formation.d_safe_m + cfg.noncooperative_clearance_m) + cfg.margin_m
        timeout = sc.fsm.plan_timeout_s + 1e-9
        out = []
        for i in others:
            kn, news = self.known.get(i), self._newest(i)
            if i in view.members and kn is not None and t_s - kn[0] <= timeout:
                out.append(i)  # a link-graph member (`_problem`'s heard members)
                continue
            if news is None:  # no news to judge by
                out.append(i)
                continue
            t_i, x_i = news
            travel = max(float(x_i[2]), v_max) * (max(0.0, t_s - t_i) + horizon_s)
            gap = math.hypot(x_i[0] - own[0], x_i[1] - own[1]) - travel - reach
            limit = near if self._alive(i) else max(near, NONCOOPERATIVE_NEAR_M + reach)
            if i in jammers or gap <= limit + 100.0:
                out.append(i)
        return out

    def _newest(self, uid: int) -> tuple[float, Sequence[float]] | None:
        """(t_s, state) of the newest news of `uid`: its broadcast, or its known state."""
        kn, tr = self.known.get(uid), self.traffic.get(uid)
        if tr is not None and (kn is None or tr[0] >= kn[0]):
            return tr[0], tr[1]
        return None if kn is None else (kn[0], kn[1:])

    def _news_t(self, uid: int) -> float:
        """When this agent last had news of `uid`: its plans or relays, or its broadcast."""
        return max(self.known[uid][0] if uid in self.known else -math.inf,
                   self.traffic[uid][0] if uid in self.traffic else -math.inf)

    def _neighbour_track(self, uid: int, t_s: float, times: NDArray[np.float64],
                         plans: Mapping[int, Plan]) -> NDArray[np.float64]:
        """(n, 4) predicted states of another vehicle at `times`, from the best news of it:

        While its agent is alive:
        1. its own fresh plan;
        2. else its broadcast, if that is the newest news, or its newest known state,
           extrapolated at constant speed and heading.
        Once its agent is gone (its plans say what a dead agent meant to do, not what its
        vehicle does):
        3. the loiter its broadcast says it flies;
        4. else the failsafe it must be flying - its last speed and heading for the
           setpoint-loss timeout, then the loiter about that point
           (`formation_core.vehicle.loiter_track`), predicted from the newest news on.
        """
        kn = self.known.get(uid)
        tr = self.traffic.get(uid)
        newest_is_broadcast = tr is not None and (kn is None or tr[0] >= kn[0])
        if self._alive(uid):
            if self._fresh_plan(uid, plans):
                return plans[uid].shifted(t_s, len(times))
            t0, x0 = self._newest(uid)  # type: ignore[misc]
            return _straight(x0, t0, times)
        if newest_is_broadcast and tr[2] is not None:  # type: ignore[index]
            t0, x0, loiter = tr  # type: ignore[misc]
            # the broadcast's radius is signed: negative is counter-clockwise
            return self._loiter_at(np.array(x0), t0, loiter[:2], abs(loiter[2]), x0[2], times,
                                   -1 if loiter[2] < 0 else 1)
        t0, x0 = self._newest(uid)  # type: ignore[misc]
        t_fs = t0 + FAILSAFE_ASSUMED_S
        entry = _straight(x0, t0, np.array([t_fs]))[0]
        radius = loiter_radius_m(self.vehicle, float(x0[2]))
        center = (float(entry[0]), float(entry[1]))
        return self._loiter_at(entry, t_fs, center, radius, float(x0[2]), times,
                               self._loiter_direction(uid, entry, radius, float(x0[2])))

    def _fresh_plan(self, uid: int, plans: Mapping[int, Plan]) -> bool:
        """`uid`'s plan heard this step is its newest news (case 1 of `_neighbour_track`)."""
        kn = self.known.get(uid)
        return uid in plans and kn is not None and plans[uid].t0_s >= kn[0] - 1e-9

    def _neighbour_tracks(self, uids: Sequence[int], t_s: float, times: NDArray[np.float64],
                          plans: Mapping[int, Plan]) -> NDArray[np.float64]:
        """`_neighbour_track` of each of `uids`, (len(uids), n, 4). The straight
        extrapolations (case 2: most of a large formation's far members) are computed
        together."""
        out = np.empty((len(uids), len(times), 4))
        rows: list[int] = []
        x0s: list[Sequence[float]] = []
        t0s: list[float] = []
        for k, uid in enumerate(uids):
            if self._alive(uid) and not self._fresh_plan(uid, plans):
                t0, x0 = self._newest(uid)  # type: ignore[misc]
                rows.append(k)
                x0s.append(x0)
                t0s.append(t0)
            else:
                out[k] = self._neighbour_track(uid, t_s, times, plans)
        if rows:
            out[rows] = _straight_many(np.array(x0s, dtype=float), np.array(t0s, dtype=float),
                                       times)
        return out

    def _loiter_direction(self, uid: int, entry: NDArray[np.float64], radius: float,
                          speed: float) -> int:
        """The sense `uid`'s vehicle chooses for its failsafe loiter, as the vehicle does
        (`vehicle.loiter_direction_clear_of`): its declared sense unless the other keeps it
        out of the no-fly zones longer."""
        key = (uid, tuple(float(x) for x in entry))
        if key not in self._sense_memo:
            placed = self._placed.get(uid)
            sense = None if placed is None else self.failsafe_sense(placed[1], uid, placed[0])
            if sense is not None:
                preferred = sense  # what its agent set last, as far as this one heard
            else:
                try:
                    preferred = self.scenario.vehicle(uid).loiter_direction
                except KeyError:
                    preferred = 1
            zones = np.array([[z.north_m, z.east_m, z.radius_m] for z in self.scenario.nfz])
            self._sense_memo[key] = loiter_direction_clear_of(
                entry, (float(entry[0]), float(entry[1])), radius, speed, self.vehicle,
                zones, preferred)
        return self._sense_memo[key]

    def _loiter_at(self, x0: NDArray[np.float64], t0: float, center: Sequence[float],
                   radius: float, speed: float, times: NDArray[np.float64], direction: int
                   ) -> NDArray[np.float64]:
        """The loiter from state `x0` at `t0`, sampled at `times` (on t0's control grid)."""
        dt = self.scenario.dt_s
        ahead = max(0, round((float(times[-1]) - t0) / dt))
        track = loiter_track(x0, (float(center[0]), float(center[1])), radius, speed,
                             self.vehicle, ahead, direction)
        full = np.vstack([np.asarray(x0, float)[None, :], track])
        idx = np.clip(np.round((times - t0) / dt).astype(int), 0, len(full) - 1)
        return full[idx]

    def _problem(
        self, t_s: float, own: NDArray[np.float64], desired: NDArray[np.float64],
        plans: Mapping[int, Plan], desired_now: NDArray[np.float64] | None = None,
    ) -> dmpc.DmpcProblem:
        sc = self.scenario
        cfg = sc.dmpc
        n = cfg.horizon
        view = self.view
        times = t_s + sc.dt_s * np.arange(1, n + 1)
        # collision avoidance covers every vehicle this agent has news of, member or not
        # (`_neighbour_track`): a live one whose news stopped is extrapolated for
        # track_memory_s; one whose agent is gone is flying its failsafe loiter, for good
        memory = max(sc.fsm.track_memory_s, sc.fsm.plan_timeout_s)
        others = self._may_interact(t_s, own, sorted(
            i for i in set(self.known) | set(self.traffic) if i != self.id and (
                not self._alive(i) or t_s - self._news_t(i) <= memory + 1e-9)))
        heard_ids = {i for i in others if i in self.known
                     and t_s - self.known[i][0] <= sc.fsm.plan_timeout_s + 1e-9}
        nb = self._neighbour_tracks(others, t_s, times, plans)
        comp = np.full((len(others), n), -1, dtype=np.int64)
        mem = [k for k, i in enumerate(others) if i in view.members and i in heard_ids]
        if mem:
            comp[mem] = link_components(nb[mem, :, :2], sc.formation.d_com_m)
        # the alpha term of (16): neighbours' predictions against their own slots
        nd_cost = 0.0
        tracked = [i for i in others if view.slot_of(i) is not None and i in plans]
        nd_desired = self._desired_of(view, tracked, times)
        for k, i in enumerate(others):
            if i in nd_desired:
                nd_cost += dmpc.neighbour_tracking_cost(
                    nb[k][None], nd_desired[i][None], self.weights)
        weights = self.weights
        if view.state == S5:
            weights = replace(weights, q_pos=weights.q_pos * S5_POSITION_WEIGHT)
        nfz = np.array([[z.north_m, z.east_m, z.radius_m] for z in sc.nfz]).reshape(-1, 3)
        index = {i: k for k, i in enumerate(others)}

        def jam_col(key: str) -> float:
            j = view.jammer_of(key)
            if j is None:
                return float(dmpc.JAM_NONE)
            if j == self.id:
                return float(dmpc.JAM_SELF)
            return float(index.get(j, dmpc.JAM_NONE))

        ewr = np.array([[r.north_m, r.east_m, r.range_m, r.jam_m, jam_col(f"ewr{k}")]
                        for k, r in enumerate(sc.ewr) if f"ewr{k}" in view.sensed]).reshape(-1, 5)
        adr = np.array([[r.north_m, r.east_m, r.range_m, r.jam_m, math.radians(r.beam_deg) / 2,
                         jam_col(f"adr{k}")]
                        for k, r in enumerate(sc.adr) if f"adr{k}" in view.sensed]).reshape(-1, 6)
        prev_rel = None
        if self.prev_u is not None and len(self.prev_u) == 2 * n and desired_now is not None:
            prev_rel = np.array([self.prev_u[0] - desired_now[2],
                                 float(wrap(self.prev_u[n] - desired_now[3]))])
        # move suppression smooths formation keeping; it must not slow the way out of a
        # vehicle that will not give way (paper, UAV3's agent lost at 140 s under 30 % loss:
        # 259 m with it, 554 m without)
        r_speed, r_heading = cfg.r_speed, cfg.r_heading
        wild = [k for k, i in enumerate(others) if not self._alive(i)]
        if wild and float(np.min(np.hypot(nb[wild, :, 0] - own[0], nb[wild, :, 1] - own[1]))) \
                <= NONCOOPERATIVE_NEAR_M:
            r_speed = r_heading = 0.0
        return dmpc.DmpcProblem(
            x0=own, desired=desired, r_speed=r_speed, r_heading=r_heading,
            command_prev_rel=prev_rel, vehicle=self.vehicle, weights=weights,
            neighbours=nb[:, :, :2], neighbour_component=comp,
            d_safe_m=sc.formation.d_safe_m, d_com_m=sc.formation.d_com_m,
            margin_m=cfg.margin_m, comm_mode=COMM_MODES[sc.formation.comm],
            nfz=nfz, ewr=ewr, adr=adr, neighbour_desired_cost=nd_cost, alpha=cfg.alpha,
            # a vehicle whose agent is gone will not give way: keep well clear of it
            neighbour_clearance_m=np.array(
                [0.0 if self._alive(i) else cfg.noncooperative_clearance_m for i in others]),
        ).interacting()
