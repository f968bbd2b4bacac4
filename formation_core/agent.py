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
gone: `formation_core.membership.present_ids`), so partitions heal by themselves. When
no message is lost, all agents that hear each other hold the same state and jammer roles
one step after a transition, two at most when transitions race.

The agent composes its concerns: what it knows of the others (`membership`), where each
member flies and who takes which slot and radar (`assignment`), what the other vehicles
will do (`prediction`) and the DMPC subproblem (`problem`); the FSM events and the step
are here.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from formation_core import dmpc
from formation_core.assignment import FormationPlaces, choose_jammers, sensed_now
from formation_core.fsm import Step, apply_events
from formation_core.geometry import is_connected, pairwise_distances
from formation_core.jamming import noncooperative_hold_radius, radar_keys
from formation_core.membership import BroadcastsHeard, KnownState, Membership, Traffic
from formation_core.mission import MissionError
from formation_core.orders import (
    FENCE,
    MISSION,
    Fence,
    Route,
    WireItem,
    fence_zones,
    newest,
    plan_route,
    route_progress,
    route_waypoints,
    scenario_under,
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
from formation_core.prediction import NeighbourPrediction
from formation_core.problem import ProblemBuilder
from formation_core.reference import ReferenceSamples, path_conflict
from formation_core.scenario import Scenario
from formation_core.vehicle import VehicleParams, predict, wrap

# radar_keys: the shells take the radar keys from here, with the agent
__all__ = ["AgentOutput", "FormationAgent", "PendingStep", "radar_keys"]

TURN_DONE_RPS = math.radians(0.1)  # I4 waits until the detour's turn is flown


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
        self.membership = Membership(uav_id)
        self.places = FormationPlaces(scenario)
        self.prediction = NeighbourPrediction(scenario, self.vehicle, self.membership,
                                              self.places)
        self.problems = ProblemBuilder(scenario, uav_id, self.vehicle, self.weights,
                                       self.membership, self.places, self.prediction)
        self.seq = 0
        self.prev_u: NDArray[np.float64] | None = None
        self.radars = radar_keys(scenario)
        self.state_since_s = 0.0
        self.base_scenario = scenario  # self.scenario is it under the view's orders
        self._orders: tuple[Route | None, Fence | None] = (None, None)
        # uploads handed to this agent, adopted at its next step outside S5 (a detour is
        # flown to its end first); the refusals of the last step, for its shell to report
        self.pending_orders: list[tuple[int, tuple[WireItem, ...]]] = []
        self.refused_orders: list[tuple[int, MissionError]] = []

    # the membership's tables, under the names they had on the agent
    @property
    def known(self) -> dict[int, KnownState]:
        """The gossip table: id -> the latest state heard of it, directly or relayed."""
        return self.membership.known

    @property
    def traffic(self) -> dict[int, Traffic]:
        """The newest position broadcast heard of each other vehicle."""
        return self.membership.traffic

    @property
    def advanced(self) -> dict[int, float]:
        """When relayed news of a UAV last moved on (`membership.present_ids`)."""
        return self.membership.advanced

    @property
    def removed(self) -> set[int]:
        """The UAVs told to leave (and not to join again)."""
        return self.membership.removed

    @property
    def alive_ids(self) -> frozenset[int] | None:
        """The transport's alive set of the step, if it has one."""
        return self.membership.alive_ids

    @alive_ids.setter
    def alive_ids(self, ids: frozenset[int] | None) -> None:
        self.membership.alive_ids = ids

    def reference(self, view: FormationView | None = None) -> ReferenceSamples:
        """The current reference of `view` (default: this agent's)."""
        return self.places.reference(view or self.view)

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
        return self.places.failsafe_sense(view, uid, t_s)

    # ------------------------------------------------------------------ the FSM events

    def _merge(self, t_s: float, own: NDArray[np.float64], plans: Mapping[int, Plan]) -> None:
        """News merged (`Membership.merge`), then the views: the larger (epoch, -author)
        is adopted, the sensed threats united, the ready flags of this epoch's state
        gathered."""
        self.membership.merge(t_s, own, plans, self.scenario.fsm.plan_timeout_s)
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
        route, fence = self.view.route, self.view.fence
        for v in views:
            route, fence = newest(route, v.route), newest(fence, v.fence)
        if (route, fence) != (self.view.route, self.view.fence):
            self.view = _with_orders(self.view, route, fence)
        self._fly_under()

    def _fly_under(self) -> None:
        """Fly the scenario under the view's orders (`orders.scenario_under`): the parts
        that plan against the reference and the zones take it."""
        orders = (self.view.route, self.view.fence)
        if orders == self._orders:
            return
        self._orders = orders
        sc = scenario_under(self.base_scenario, *orders)
        self.scenario = self.places.scenario = self.prediction.scenario = sc
        self.problems.scenario = sc
        self.places.forget()
        self.prediction.zones_from(sc)

    def _adopt_orders(self, t_s: float, orders: Iterable[tuple[int, tuple[WireItem, ...]]],
                      ) -> None:
        """Uploads handed to this agent (issue 29): a mission becomes the route from the
        leader's state now, a fence the zones; either is a new epoch of this agent's, as a
        formation command's transition is, and spreads with its plans. A detour in progress
        is flown to its end first; what cannot be flown is refused (`refused_orders`)."""
        self.pending_orders += list(orders)
        self.refused_orders = []
        if not self.pending_orders or self.view.state == S5:
            return
        for kind, rows in self.pending_orders:
            ref = self.reference().at(t_s)  # the leader now, on the path in force
            view = self.view
            try:
                if kind == MISSION:
                    wps = route_waypoints(self.base_scenario, rows, float(ref[2]))
                    view = _with_orders(view, plan_route(
                        self.base_scenario, wps, t_s, self.id,
                        (float(ref[0]), float(ref[1]), float(ref[3]))), view.fence)
                elif kind == FENCE:
                    zones = fence_zones(self.base_scenario, rows)
                    view = _with_orders(view, view.route, Fence(float(t_s), self.id, zones))
                else:
                    continue
            except MissionError as exc:
                self.refused_orders.append((kind, exc))
                continue
            self.view = replace(view, epoch=view.epoch + 1, author=self.id, ready=frozenset())
            self._fly_under()
        self.pending_orders = []

    def mission_progress(self, t_s: float) -> tuple[Route, int] | None:
        """The view's route and how many of its waypoints the leader has reached."""
        route = self.view.route
        if route is None:
            return None
        return route, route_progress(self.base_scenario, route, t_s)

    def _noncooperative_near(self, t_s: float) -> bool:
        """A vehicle whose agent is gone is within `noncooperative_hold_radius` of the
        reference point (by its predicted failsafe): the tasks' layouts wait, everyone
        flies the slots. A station or strobe place may lie where it loiters, and a UAV
        sent round it can be pushed against a zone it cannot turn from under the heading
        bounds (docs/MODEL-CHOICES.md, "S4 under jamming")."""
        sc = self.scenario
        if not sc.fsm.jammer_stations or not self.view.jammers:
            return False
        m = self.membership
        wild = sorted(i for i in set(m.known) | set(m.traffic) if i != self.id and not m.alive(i))
        if not wild:
            return False
        ref = self.reference().at(t_s)
        reach = noncooperative_hold_radius(sc)
        now = np.array([t_s])
        return any(math.hypot(*(self.prediction.track(i, t_s, now, {})[0, :2] - ref[:2]))
                   <= reach for i in wild)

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
        pos = self.membership.positions(t_s, self.view.members)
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
        if v.state == S5 and t_s > self.state_since_s and self._detour_done(t_s, members):
            ev.add(I4)
        # I2 is the readiness of this epoch's formation: a step that also changes the
        # formation (membership, tasks) starts a new one, which must be reached first
        if v.state in (S2, S4) and members <= v.ready and self.id in v.ready \
                and not ev & {I5, I6, I7, I8}:
            ev.add(I2)
        return ev, zone

    def _detour_done(self, t_s: float, members: frozenset[int]) -> bool:
        """I4: the path ahead is clear, the detour's turn flown, every member known to fly
        the reference course and the formation closed up."""
        ref = self.reference()
        clear = path_conflict(self.scenario, ref, t_s, self.scenario.fsm.nfz_lookahead_m) is None
        turned = abs(ref.rate_at(t_s)) < TURN_DONE_RPS
        chi_r = float(ref.at(t_s)[3])
        tol = math.radians(self.scenario.fsm.heading_tolerance_deg)
        known = self.membership.known
        aligned = all(
            abs(float(wrap(known[i].heading_rad - chi_r))) <= tol
            for i in members if i in known
        )
        return clear and turned and aligned and self._closed_up(t_s, members)

    def _unplaced(self, view: FormationView, members: frozenset[int]) -> bool:
        """A member without a slot while a slot is free: a view adopted from an agent that
        saw it leave (and re-planned without it), kept by one that never did. Its join is
        this agent's to raise, or the UAV would fly on with no place and no solve."""
        if not view.slots or self.id in self.membership.removed:
            return False  # S1: nobody has a slot; a UAV told to leave flies alone
        held = sum(1 for i, _ in view.slots if i in members)
        return held < len(self.scenario.formation.slots) and any(
            view.slot_of(i) is None for i in members)

    def _closed_up(self, t_s: float, members: frozenset[int]) -> bool:
        """I4's last condition: every member that jams nothing is back within the position
        tolerance of its slot, so S5 ends with the formation in shape (Table 5: S5 -> S2 ->
        S3 in one step at 73 s). A jammer is left out: its station may lie beyond a zone's
        edge, where it cannot be reached."""
        jamming = self.places.stationed(self.view)
        tol = self.scenario.fsm.position_tolerance_m
        pos = self.membership.positions(t_s, members)
        now = np.array([t_s])
        for i in members:
            if i in jamming or i not in pos:
                continue
            des = self.places.desired(self.view, i, now)[0]
            if not np.all(np.isfinite(des[:2])):
                continue
            if math.hypot(pos[i][0] - des[0], pos[i][1] - des[1]) > tol:
                return False
        return True

    def _still_jamming(self, t_s: float, view: FormationView) -> set[int]:
        """The jammers that keep their task though out of the members: alive (the transport
        says so) and heard of lately. A lossy link can drop one out of the members for a
        while; a new jammer would start from its slot, and the radar would see the others
        until the shape is rebuilt around it (paper scenario, 30 % loss: 22 detected
        steps)."""
        m = self.membership
        memory = self.scenario.fsm.track_memory_s
        return {j for _, j in view.jammers if m.alive_ids is not None and j in m.alive_ids
                and t_s - m.news_t(j) <= memory + 1e-9}

    def _transition(self, t_s: float, members: frozenset[int], sensed: set[str],
                    cmd_events: set[int]) -> tuple[Step, ...]:
        """The FSM stepped on this step's events; the view re-planned by its transitions."""
        events, zone = self._raise_events(t_s, members, sensed, cmd_events)
        state, steps = apply_events(self.view.state, events)
        view = replace(self.view, members=members)
        for st in steps:
            if st.event == I9:
                view = replace(view, slots=(), jammers=())
            elif st.event == I3 and zone is not None:
                view = replace(view, detours=(*view.detours, (float(t_s), zone)))
            elif st.event in (I1, I5, I6, I7, I8):
                pos = self.membership.positions(t_s, members)
                if st.event != I1:
                    view = replace(view, jammers=choose_jammers(
                        self.scenario, self.radars, view, members, sensed,
                        st.event == I7, pos, self._still_jamming(t_s, view)))
                view = replace(view, slots=self.places.assign(t_s, view, members, pos))
        if steps:
            view = replace(view, state=state, epoch=view.epoch + 1, author=self.id,
                           ready=frozenset())
            if state != self.view.state:
                self.state_since_s = t_s
        self.view = view
        return tuple(steps)

    # ------------------------------------------------------------------ the step

    def step(
        self,
        t_s: float,
        own_state: NDArray[np.float64],
        plans: Mapping[int, Plan],
        *,
        alive: Iterable[int] | None = None,
        commands: Iterable[str | tuple[str, int]] = (),
        traffic: BroadcastsHeard | None = None,
        orders: Iterable[tuple[int, tuple[WireItem, ...]]] = (),
    ) -> AgentOutput:
        """One control step at simulated time `t_s` (see the module docstring).

        `traffic` are position broadcasts heard: id -> (t_s, state, loiter or None), where
        loiter is (centre north_m, east_m, radius_m) of a vehicle in its failsafe loiter.
        The same as `finish_step(p, solve_pending(p))` with `p = begin_step(...)`.
        """
        pending = self.begin_step(t_s, own_state, plans, alive=alive, commands=commands,
                                  traffic=traffic, orders=orders)
        return self.finish_step(pending, self.solve_pending(pending))

    def begin_step(
        self,
        t_s: float,
        own_state: NDArray[np.float64],
        plans: Mapping[int, Plan],
        *,
        alive: Iterable[int] | None = None,
        commands: Iterable[str | tuple[str, int]] = (),
        traffic: BroadcastsHeard | None = None,
        orders: Iterable[tuple[int, tuple[WireItem, ...]]] = (),
    ) -> PendingStep:
        """A step up to its solve: news merged, FSM stepped, the DMPC subproblem built."""
        own = np.asarray(own_state, float)
        sc = self.scenario
        m = self.membership
        m.hear_traffic(traffic)
        m.alive_ids = None if alive is None else frozenset(alive)
        # age-aware use of what was heard: a plan older than plan_timeout_s is ignored
        plans = {k: p for k, p in plans.items()
                 if k != self.id and t_s - p.t0_s <= sc.fsm.plan_timeout_s + 1e-9}
        if self.seq == 0:
            m.assume_layout(t_s, sc.vehicles)
        self._merge(t_s, own, plans)
        if orders or self.pending_orders:
            self._adopt_orders(t_s, orders)
        self.places.hold_slots = self._noncooperative_near(t_s)
        cmd_events = m.command_events(commands)
        members = m.members(t_s, plans, sc.fsm.plan_timeout_s, alive)
        sensed = sensed_now(sc, self.radars, m.positions(t_s, members))
        self.view = replace(self.view, sensed=self.view.sensed | frozenset(sensed))
        steps = self._transition(t_s, members, sensed, cmd_events)
        return self._pending(t_s, own, plans, steps)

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
        desired = self.places.desired(view, self.id, times)
        desired_now = self.places.desired(view, self.id, np.array([t_s]))[0]
        problem = self._problem(t_s, own, desired, plans, desired_now)
        warm = None
        if sc.dmpc.warm_start and self.prev_u is not None and len(self.prev_u) == 2 * n:
            warm = dmpc.shift_warm_start(self.prev_u, n)
        return PendingStep(t_s=t_s, own=own, steps=steps, desired_now=desired_now,
                           problem=problem, warm_start=warm)

    def _problem(
        self, t_s: float, own: NDArray[np.float64], desired: NDArray[np.float64],
        plans: Mapping[int, Plan], desired_now: NDArray[np.float64] | None = None,
    ) -> dmpc.DmpcProblem:
        """The step's DMPC subproblem under this agent's view (`ProblemBuilder.build`)."""
        return self.problems.build(t_s, own, self.view, desired, plans, self.prev_u,
                                   desired_now)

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
        self.view = view = replace(view, known=self.membership.known_table())
        plan = Plan(sender=self.id, seq=self.seq, t0_s=float(t_s), dt_s=sc.dt_s,
                    state0=own.copy(), states=states, view=view)
        self.seq += 1
        return AgentOutput(t_s=t_s, command=np.array([u[0], u[n]]), plan=plan, view=view,
                           steps=steps, desired=desired_now,
                           loiter_sense=self.places.sense_from(desired_now, view, t_s),
                           **out_kw)


def _with_orders(view: FormationView, route: Route | None, fence: Fence | None,
                 ) -> FormationView:
    """`view` under these orders: a detour entered before the newest of them is dropped
    (it went round the old path or an old zone list)."""
    starts = [o.t_start_s for o in (route, fence) if o is not None]
    t_min = max(starts, default=-math.inf)
    return replace(view, route=route, fence=fence,
                   detours=tuple(d for d in view.detours if d[0] >= t_min))
