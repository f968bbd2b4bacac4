"""One agent's DMPC subproblem of a step (MODEL.md §5, paper (16)): its desired states, the
other vehicles' predicted tracks and link components, the threats it must keep clear of or
jam, and the move suppression.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from formation_core import dmpc
from formation_core.assignment import FormationPlaces
from formation_core.constraints import COMM_MODES, link_components
from formation_core.membership import Membership
from formation_core.plan import S5, FormationView, Plan
from formation_core.prediction import NeighbourPrediction
from formation_core.scenario import Scenario
from formation_core.vehicle import VehicleParams, wrap

# within this of a vehicle whose agent is gone, commands are not smoothed (move suppression)
NONCOOPERATIVE_NEAR_M = 5000.0
S5_POSITION_WEIGHT = 0.2  # S5 relaxes slot tracking (MODEL.md §7); collision/comm/NFZ stay hard


class ProblemBuilder:
    """Builds the DMPC subproblem of one agent from its news and its view."""

    def __init__(self, scenario: Scenario, uav_id: int, vehicle: VehicleParams,
                 weights: dmpc.DmpcWeights, membership: Membership,
                 places: FormationPlaces, prediction: NeighbourPrediction) -> None:
        self.scenario = scenario
        self.id = uav_id
        self.vehicle = vehicle
        self.weights = weights
        self.membership = membership
        self.places = places
        self.prediction = prediction

    def may_interact(self, t_s: float, own: NDArray[np.float64], view: FormationView,
                     others: list[int]) -> list[int]:
        """Of `others`, those that may come within interaction range in the horizon, judged
        from their newest news before any track is built (the O(N) part of a step at scale).

        A vehicle moves at most max(v_max, its speed) from its news on, this UAV at most its
        reach; kept when that can bring it within max(d_com, d_safe + clearance) + margin, or
        NONCOOPERATIVE_NEAR_M for one whose agent is gone (`build`'s move suppression);
        a radar's jammer always; every member heard within the plan timeout (the link
        components are built from them: dropping one could split a component or lose a far
        one); everyone when this UAV jams a radar (its share of their shadow).
        `DmpcProblem.interacting` then keeps what the cost needs; this only spares the
        tracks of vehicles that cannot matter. A formation within that range keeps everyone.
        """
        jammers = {view.jammer_of(k) for k in view.sensed}
        if self.id in jammers or not others:
            return others
        sc = self.scenario
        cfg = sc.dmpc
        m = self.membership
        horizon_s = cfg.horizon * sc.dt_s
        v_max = self.vehicle.v_max_mps
        reach = horizon_s * max(float(own[2]), v_max)
        near = max(sc.formation.d_com_m,
                   sc.formation.d_safe_m + cfg.noncooperative_clearance_m) + cfg.margin_m
        timeout_s = sc.fsm.plan_timeout_s
        out = []
        for i in others:
            if i in view.members and m.heard_within(i, t_s, timeout_s):
                out.append(i)  # a link-graph member (`build`'s heard members)
                continue
            news = m.newest(i)
            if news is None:  # no news to judge by
                out.append(i)
                continue
            t_i, x_i = news
            travel = max(float(x_i[2]), v_max) * (max(0.0, t_s - t_i) + horizon_s)
            gap = math.hypot(x_i[0] - own[0], x_i[1] - own[1]) - travel - reach
            limit = near if m.alive(i) else max(near, NONCOOPERATIVE_NEAR_M + reach)
            if i in jammers or gap <= limit + 100.0:
                out.append(i)
        return out

    def build(
        self, t_s: float, own: NDArray[np.float64], view: FormationView,
        desired: NDArray[np.float64], plans: Mapping[int, Plan],
        prev_u: NDArray[np.float64] | None, desired_now: NDArray[np.float64] | None = None,
    ) -> dmpc.DmpcProblem:
        """The subproblem from `own` at `t_s` towards `desired` (N, 4); `prev_u` is the last
        solve's control sequence (move suppression against it, relative to `desired_now`)."""
        sc = self.scenario
        cfg = sc.dmpc
        n = cfg.horizon
        m = self.membership
        times = t_s + sc.dt_s * np.arange(1, n + 1)
        # collision avoidance covers every vehicle this agent has news of, member or not
        # (`NeighbourPrediction.track`): a live one whose news stopped is extrapolated for
        # track_memory_s; one whose agent is gone is flying its failsafe loiter, for good
        memory = max(sc.fsm.track_memory_s, sc.fsm.plan_timeout_s)
        others = self.may_interact(t_s, own, view, sorted(
            i for i in set(m.known) | set(m.traffic) if i != self.id and (
                not m.alive(i) or t_s - m.news_t(i) <= memory + 1e-9)))
        heard_ids = {i for i in others if m.heard_within(i, t_s, sc.fsm.plan_timeout_s)}
        nb = self.prediction.tracks(others, t_s, times, plans)
        comp = np.full((len(others), n), -1, dtype=np.int64)
        mem = [k for k, i in enumerate(others) if i in view.members and i in heard_ids]
        if mem:
            comp[mem] = link_components(nb[mem, :, :2], sc.formation.d_com_m)
        # the alpha term of (16): neighbours' predictions against their own slots
        nd_cost = 0.0
        tracked = [i for i in others if view.slot_of(i) is not None and i in plans]
        nd_desired = self.places.desired_of(view, tracked, times)
        for k, i in enumerate(others):
            if i in nd_desired:
                nd_cost += dmpc.neighbour_tracking_cost(
                    nb[k][None], nd_desired[i][None], self.weights)
        weights = self.weights
        if view.state == S5:
            weights = replace(weights, q_pos=weights.q_pos * S5_POSITION_WEIGHT)
        nfz = np.array([[z.north_m, z.east_m, z.radius_m] for z in sc.nfz]).reshape(-1, 3)
        ewr, adr = self._threat_rows(view, others)
        prev_rel = None
        if prev_u is not None and len(prev_u) == 2 * n and desired_now is not None:
            prev_rel = np.array([prev_u[0] - desired_now[2],
                                 float(wrap(prev_u[n] - desired_now[3]))])
        # move suppression smooths formation keeping; it must not slow the way out of a
        # vehicle that will not give way (paper, UAV3's agent lost at 140 s under 30 % loss:
        # 259 m with it, 554 m without)
        r_speed, r_heading = cfg.r_speed, cfg.r_heading
        wild = [k for k, i in enumerate(others) if not m.alive(i)]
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
                [0.0 if m.alive(i) else cfg.noncooperative_clearance_m for i in others]),
        ).interacting()

    def _threat_rows(self, view: FormationView, others: Sequence[int]
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The sensed radars as the DMPC's rows, (E, 5) EWR and (A, 6) ADR, each with its
        jammer's column: this UAV, a neighbour's index in `others`, or none."""
        sc = self.scenario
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
        return ewr, adr
