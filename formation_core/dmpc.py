"""Distributed MPC subproblem of one agent (paper (15)-(18), MODEL.md §5).

Agent i minimises over its own commands U_i = [v_c(k..k+N-1), chi_c(k..k+N-1)]

    J_i = sum_{s=1..N-1} ||e_i(k+s|k)||_Q^2 + w_T ||e_i(k+N|k)||_Q^2
          + alpha sum_{j != i} sum_s ||e_j(k+s|k)||_Q^2

with e = X - X_desired and Q = diag(q_pos, q_pos, q_speed, q_heading) (heading error
wrapped). The neighbours' term uses their published predictions: it does not depend on
U_i, so it is computed once per solve and reported (the formation cost (16)); the coupling
enters through the constraints of (18), evaluated against the neighbours' predictions:
no-fly zones, radars (with the jammer's position, own or a neighbour's), collision and
communication.

Constraint handling: feasibility first (an optimiser compares total violation before
cost; see `optimizers.better`), with every constraint tightened by `margin_m` so that
plant/predictor mismatch and neighbours' replanning do not turn a planned-feasible step
into a measured violation. Speed/heading ranges and rates are enforced by the model's
saturation and the search bounds.

The cost exists twice, on purpose: `dmpc_cost_kernel` (numba, explicit loops, the solver's
hot path) and `dmpc_cost_numpy` (plain vectorised numpy over particles, horizon and
neighbours: the benchmark's baseline). Both call the same formula functions and a test
checks they agree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numba
import numpy as np
from numpy.typing import NDArray

from formation_core import constraints as _constraints
from formation_core import optimizers as _optimizers
from formation_core import threats as _threats
from formation_core import vehicle as _vehicle
from formation_core.constraints import (
    COMM_ALL_PAIRS,
    COMM_CONNECTED,
    collision_violation,
    comm_violation,
)
from formation_core.jitable import register_pending
from formation_core.jitcache import stamp_with_sources
from formation_core.optimizers import pso, qpso, rqpso
from formation_core.paper import B_DIVERGENCE, D_LOW, MUTATION_L
from formation_core.threats import (
    adr_violation,
    ewr_effective_radius,
    ewr_violation,
    nfz_escape_violation,
    nfz_violation,
)
from formation_core.vehicle import VehicleParams, discrete_step, predict, wrap

if TYPE_CHECKING:
    from formation_core.scenario import DmpcConfig

# the formulas of vehicle, threats and constraints, noted without numba, join the kernel
register_pending()

# Constraint priority: communication is weighted below safety (collision, zones, radars), so
# that a plan which cannot satisfy everything gives up connectivity first.
COMM_WEIGHT = 0.1
# A plan that leaves no way out of a zone (`nfz_escape_violation`) is worse than one that
# cuts the clearance kept from a vehicle that will not give way: the zone's metres count
# this many times over
ESCAPE_WEIGHT = 10.0
# A jammer's share of the others' radar shadow: each of them holds its own shadow at full
# weight in its own problem; the jammer leads where it can, but never trades a zone or a
# collision for it (its station can lie against a zone: formation_core.jamming)
JAMMER_SHARE_WEIGHT = 1.0
JAM_NONE, JAM_SELF = -1, -2  # jammer column: -1 none assigned, -2 this agent, k >= 0 neighbour k

Params = tuple  # the packed problem handed to the cost functions (tuple of arrays)


@dataclass(frozen=True)
class DmpcWeights:
    q_pos: float  # 1/m^2
    q_speed: float  # 1/(m/s)^2
    q_heading: float  # 1/rad^2
    q_terminal: float  # multiple of Q at s = N

    def as_array(self) -> NDArray[np.float64]:
        return np.array([self.q_pos, self.q_speed, self.q_heading, self.q_terminal])


@dataclass(frozen=True)
class DmpcProblem:
    """One agent's subproblem at one control step, as plain arrays.

    - `x0` (4,) own state; `desired` (N, 4) own desired states at k+1..k+N
    - `neighbours` (K, N, 2) neighbours' predicted (north, east) at k+1..k+N
    - `neighbour_desired_cost` the alpha-term of (16) (constant in U_i)
    - `neighbour_component` (K, N) connected-component label of each neighbour among the
      neighbours alone (COMM_CONNECTED): the own UAV must reach every component
    - `nfz` (Z, 3) north, east, radius; `ewr` (E, 5) north, east, R_max, R_jam, jammer;
      `adr` (A, 6) north, east, R_max, R_adr, beta/2 (rad), jammer
    """

    x0: NDArray[np.float64]
    desired: NDArray[np.float64]
    vehicle: VehicleParams
    weights: DmpcWeights
    neighbours: NDArray[np.float64]
    neighbour_component: NDArray[np.int64]
    d_safe_m: float
    d_com_m: float
    margin_m: float
    comm_mode: int
    nfz: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    ewr: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 5)))
    adr: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 6)))
    neighbour_desired_cost: float = 0.0
    alpha: float = 0.0
    neighbour_clearance_m: NDArray[np.float64] | None = None  # (K,) added to d_safe per neighbour
    # move suppression: r_speed 1/(m/s)^2, r_heading 1/rad^2 on the step-to-step change of
    # the command relative to the desired state (so following a turning reference is free);
    # `command_prev_rel` is the previous applied command minus the desired state now (NaN: none)
    r_speed: float = 0.0
    r_heading: float = 0.0
    command_prev_rel: NDArray[np.float64] | None = None

    @property
    def horizon(self) -> int:
        return int(self.desired.shape[0])

    def pack(self) -> Params:
        return (
            np.ascontiguousarray(self.x0, dtype=np.float64),
            np.ascontiguousarray(self.desired, dtype=np.float64),
            self.vehicle.as_array(),
            self.weights.as_array(),
            np.ascontiguousarray(self.neighbours, dtype=np.float64).reshape(-1, self.horizon, 2),
            np.ascontiguousarray(self.neighbour_component, dtype=np.int64).reshape(
                -1, self.horizon
            ),
            np.array([self.d_safe_m, self.d_com_m, self.margin_m, float(self.comm_mode)]),
            np.ascontiguousarray(self.nfz, dtype=np.float64).reshape(-1, 3),
            np.ascontiguousarray(self.ewr, dtype=np.float64).reshape(-1, 5),
            np.ascontiguousarray(self.adr, dtype=np.float64).reshape(-1, 6),
            self.clearance(),
            self.move_params(),
        )

    def interacting(self) -> DmpcProblem:
        """This problem with only the neighbours that can matter to its cost within the
        horizon (issue 12: a solve costs what its neighbourhood costs, not the formation).

        The own UAV is within reach_s = dt (s + 1) max(v0, v_max) of x0 at step s, so a
        neighbour whose predicted distance from x0 exceeds reach_s + d_safe + its clearance
        + margin at every step adds no collision term, exactly. Kept besides: neighbours
        within reach_s + d_com + margin at some step (links it may make or break), each link
        component's nearest member at each step (a component out of reach still pulls), every
        radar's assigned jammer, and, when this UAV jams a radar, every neighbour that comes
        within that radar's range + margin (its share of their shadow). All-pairs
        communication counts every pair, so it keeps everyone. Exact for the collision and
        radar terms; the link term too while some kept member is within d_com - margin of
        the plan (a far component is then represented by the member nearest x0, which need
        not be the one nearest the plan). When every neighbour is kept the problem itself is
        returned: small formations solve exactly as before.
        """
        nb = np.asarray(self.neighbours, dtype=np.float64).reshape(-1, self.horizon, 2)
        k, n = nb.shape[0], nb.shape[1]
        if k == 0 or self.comm_mode == COMM_ALL_PAIRS:
            return self
        x0 = np.asarray(self.x0, dtype=np.float64)
        veh = self.vehicle
        reach = veh.dt_s * np.arange(1, n + 1) * max(float(x0[2]), veh.v_max_mps) + 1.0
        gap = np.hypot(nb[..., 0] - x0[0], nb[..., 1] - x0[1]) - reach  # (K, N) lower bound
        clr = self.clearance()
        keep = (gap <= (self.d_safe_m + clr + self.margin_m)[:, None]).any(axis=1)
        comp = np.asarray(self.neighbour_component, dtype=np.int64).reshape(k, n)
        if self.comm_mode == COMM_CONNECTED:
            keep |= ((gap <= self.d_com_m + self.margin_m) & (comp >= 0)).any(axis=1)
            for s in range(n if not keep.all() else 0):  # (a small formation: all kept)
                for c in np.unique(comp[comp[:, s] >= 0, s]):
                    members = np.flatnonzero(comp[:, s] == c)
                    keep[members[np.argmin(gap[members, s])]] = True
        for radars, col in ((self.ewr, 4), (self.adr, 5)):
            for r in np.asarray(radars, dtype=np.float64):
                j = int(r[col])
                if j >= 0:
                    keep[j] = True
                elif j == JAM_SELF:
                    to_radar = np.hypot(nb[..., 0] - r[0], nb[..., 1] - r[1])
                    keep |= (to_radar <= r[2] + self.margin_m).any(axis=1)
        if keep.all():
            return self
        idx = np.flatnonzero(keep)
        new_index = np.full(k, -1, dtype=np.int64)
        new_index[idx] = np.arange(len(idx))
        sub = comp[idx].copy()
        for s in range(n):  # labels 0..C'-1 again, in the order of their lowest kept member
            labels = sub[:, s]
            _, first = np.unique(labels, return_index=True)
            order = [int(labels[i]) for i in sorted(first) if labels[i] >= 0]
            relabel = {c: m for m, c in enumerate(order)}
            sub[:, s] = [relabel.get(int(c), -1) for c in labels]

        def rejam(radars: NDArray[np.float64], col: int) -> NDArray[np.float64]:
            out = np.array(radars, dtype=np.float64, copy=True)
            for row in out:
                if row[col] >= 0:
                    row[col] = float(new_index[int(row[col])])
            return out

        return replace(self, neighbours=nb[idx], neighbour_component=sub,
                       ewr=rejam(self.ewr, 4), adr=rejam(self.adr, 5),
                       neighbour_clearance_m=clr[idx])

    def move_params(self) -> NDArray[np.float64]:
        """[r_speed, r_heading, previous speed-command offset, heading offset, has previous]."""
        prev = self.command_prev_rel
        has = prev is not None and bool(np.all(np.isfinite(prev)))
        pv, pc = (float(prev[0]), float(prev[1])) if has else (0.0, 0.0)  # type: ignore[index]
        return np.array([self.r_speed, self.r_heading, pv, pc, 1.0 if has else 0.0])

    def clearance(self) -> NDArray[np.float64]:
        """(K,) each neighbour's protected distance beyond d_safe (0 unless given)."""
        k = int(np.asarray(self.neighbours).reshape(-1, self.horizon, 2).shape[0])
        if self.neighbour_clearance_m is None:
            return np.zeros(k)
        clr = np.ascontiguousarray(self.neighbour_clearance_m, dtype=np.float64).reshape(-1)
        if clr.shape != (k,):
            raise ValueError(f"neighbour_clearance_m: {clr.shape[0]} values for {k} neighbours")
        return clr

    def bounds(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Search box for U = [v_c(0..N-1), chi_c(0..N-1)].

        Commands beyond what the rate limits let step s reach have the same effect as the
        reachable extreme (the model saturates), so the box is the reachable set:
        v0 +- (s + alpha_v) dv_max tau and chi0 +- (s + alpha_chi) dchi_max tau, intersected
        with the speed range and the absolute heading bounds (unwrapped about chi0).
        """
        p = self.vehicle
        n = self.horizon
        s = np.arange(n)
        v0, chi0 = float(self.x0[2]), float(self.x0[3])
        dv = (s + p.alpha_v) * p.dv_max_mps2 * p.dt_s
        v_lo = np.maximum(p.v_min_mps, v0 - dv)
        v_hi = np.minimum(p.v_max_mps, v0 + dv)
        dchi = np.minimum(math.pi, (s + p.alpha_heading) * p.dheading_max_rps * p.dt_s)
        c_lo, c_hi = chi0 - dchi, chi0 + dchi
        if not math.isnan(p.heading_min_rad):
            mid = 0.5 * (p.heading_min_rad + p.heading_max_rad)
            half = 0.5 * (p.heading_max_rad - p.heading_min_rad)
            mid = chi0 + float(wrap(mid - chi0))
            c_lo = np.maximum(c_lo, mid - half)
            c_hi = np.minimum(c_hi, mid + half)
            bad = c_lo > c_hi
            c_lo[bad] = c_hi[bad] = np.clip(chi0, mid - half, mid + half)
        lo = np.concatenate([v_lo, c_lo])
        hi = np.concatenate([v_hi, c_hi])
        hi = np.maximum(hi, lo + 1e-9)  # a degenerate box would break the diversity measure
        return lo, hi


@dataclass(frozen=True)
class SolverOptions:
    """How one subproblem is solved: the optimiser and its settings, built once from the
    scenario's [dmpc] table (`from_config`) and passed to :func:`solve_problem`."""

    optimizer: str
    particles: int
    iterations: int
    d_low: float
    mutation_l: float
    diversity_mode: int  # 0: DGQPSO_X, 1: DGQPSO_P
    b_divergence: float

    @classmethod
    def from_config(cls, cfg: DmpcConfig, optimizer: str | None = None) -> SolverOptions:
        """The scenario's settings; `optimizer` overrides its choice (a CLI flag)."""
        return cls(optimizer=optimizer or cfg.optimizer, particles=cfg.particles,
                   iterations=cfg.iterations, d_low=cfg.d_low, mutation_l=cfg.mutation_l,
                   diversity_mode=0 if cfg.diversity == "x" else 1,
                   b_divergence=cfg.b_divergence)


@dataclass(frozen=True)
class DmpcSolution:
    commands: NDArray[np.float64]  # (N, 2) speed_cmd_mps, heading_cmd_rad
    states: NDArray[np.float64]  # (N, 4) predicted states at k+1..k+N
    cost: float  # own part of J_i
    violation: float  # total tightened-constraint violation of the plan (m)
    formation_cost: float  # own cost + alpha * neighbours' term (16)
    trace_cost: NDArray[np.float64]
    trace_violation: NDArray[np.float64]
    u: NDArray[np.float64]  # the decision vector, for warm starts


# --------------------------------------------------------------------------- cost kernel


@numba.njit(cache=True, inline="always")
def _dist(dx, dy):  # type: ignore[no-untyped-def]
    return math.sqrt(dx * dx + dy * dy)


# fastmath without nnan/ninf: the kernel compares against inf
@numba.njit(cache=True, fastmath={"nsz", "arcp", "contract", "afn", "reassoc"})
def dmpc_cost_kernel(U, params):  # type: ignore[no-untyped-def]
    """Cost and total violation of every particle: U is (M, 2N). Compiled, explicit loops."""
    x0, des, p, w, nb, comp, sc, nfz, ewr, adr, clr, mv = params
    M = U.shape[0]
    N = U.shape[1] // 2
    K = nb.shape[0]
    d_safe, d_com, margin = sc[0], sc[1], sc[2]
    mode = int(sc[3])
    cost = np.empty(M)
    viol = np.empty(M)
    mind = np.empty(max(K, 1))
    # neighbours' distances to each radar do not depend on the particle: once per solve
    E = ewr.shape[0]
    nb_ewr = np.empty((max(E, 1), N, max(K, 1)))
    for r in range(E):
        for s in range(N):
            for k in range(K):
                nb_ewr[r, s, k] = _dist(nb[k, s, 0] - ewr[r, 0], nb[k, s, 1] - ewr[r, 1])
    for m in range(M):
        n, e, v, chi = x0[0], x0[1], x0[2], x0[3]
        c = 0.0
        g = 0.0
        pv, pc = mv[2], mv[3]
        for s in range(N):
            # move suppression: change of the command's offset from the desired state
            ov = U[m, s] - des[s, 2]
            oc = wrap(U[m, N + s] - des[s, 3])
            if s > 0 or mv[4] > 0.0:
                c += mv[0] * (ov - pv) * (ov - pv) + mv[1] * wrap(oc - pc) * wrap(oc - pc)
            pv, pc = ov, oc
            n, e, v, chi = discrete_step(n, e, v, chi, U[m, s], U[m, N + s], p)
            dn = n - des[s, 0]
            de = e - des[s, 1]
            dv = v - des[s, 2]
            dh = wrap(chi - des[s, 3])
            term = w[0] * (dn * dn + de * de) + w[1] * dv * dv + w[2] * dh * dh
            if s == N - 1:
                term *= w[3]
            c += term
            for z in range(nfz.shape[0]):
                g += nfz_violation(_dist(n - nfz[z, 0], e - nfz[z, 1]), nfz[z, 2], margin)
            for k in range(K):
                mind[k] = np.inf
            for k in range(K):
                d = _dist(n - nb[k, s, 0], e - nb[k, s, 1])
                g += collision_violation(d, d_safe + clr[k], margin)
                if mode == COMM_ALL_PAIRS:
                    g += COMM_WEIGHT * comm_violation(d, d_com, margin)
                elif mode == COMM_CONNECTED:
                    ck = comp[k, s]
                    if ck >= 0 and d < mind[ck]:
                        mind[ck] = d
            if mode == COMM_CONNECTED:
                for ck in range(K):
                    if mind[ck] < np.inf:
                        g += COMM_WEIGHT * comm_violation(mind[ck], d_com, margin)
            for r in range(ewr.shape[0]):
                j = int(ewr[r, 4])
                dr = _dist(n - ewr[r, 0], e - ewr[r, 1])
                if j == JAM_SELF:
                    reff = ewr_effective_radius(ewr[r, 2], ewr[r, 3], dr)
                    for k in range(K):
                        g += JAMMER_SHARE_WEIGHT * ewr_violation(nb_ewr[r, s, k], reff, margin)
                elif j >= 0:
                    dj = nb_ewr[r, s, j]
                    g += ewr_violation(dr, ewr_effective_radius(ewr[r, 2], ewr[r, 3], dj), margin)
                else:
                    g += ewr_violation(dr, ewr[r, 2], margin)
            for r in range(adr.shape[0]):
                j = int(adr[r, 5])
                an, ae = n - adr[r, 0], e - adr[r, 1]
                rho_i = _dist(an, ae)
                if j == JAM_SELF:
                    for k in range(K):
                        bn, be = nb[k, s, 0] - adr[r, 0], nb[k, s, 1] - adr[r, 1]
                        rho_k = _dist(bn, be)
                        cs = (an * bn + ae * be) / max(rho_i * rho_k, 1e-9)
                        g += JAMMER_SHARE_WEIGHT * adr_violation(
                            rho_k, rho_i, cs, adr[r, 2], adr[r, 3], adr[r, 4], margin, True)
                elif j >= 0:
                    bn, be = nb[j, s, 0] - adr[r, 0], nb[j, s, 1] - adr[r, 1]
                    rho_j = _dist(bn, be)
                    cs = (an * bn + ae * be) / max(rho_i * rho_j, 1e-9)
                    g += adr_violation(rho_i, rho_j, cs, adr[r, 2], adr[r, 3], adr[r, 4],
                                       margin, True)
                else:
                    g += adr_violation(rho_i, 0.0, 1.0, adr[r, 2], adr[r, 3], adr[r, 4],
                                       margin, False)
        if nfz.shape[0] > 0:
            g += ESCAPE_WEIGHT * nfz_escape_violation(n, e, v, chi, nfz, margin, p)
        cost[m] = c
        viol[m] = g
    return cost, viol


def dmpc_cost_numpy(U: NDArray[np.float64], params: Params) -> tuple[NDArray, NDArray]:
    """The same cost as `dmpc_cost_kernel`, as plain vectorised numpy (the baseline)."""
    x0, des, p, w, nb, comp, sc, nfz, ewr, adr, clr, mv = params
    M = U.shape[0]
    N = U.shape[1] // 2
    d_safe, d_com, margin = sc[0], sc[1], sc[2]
    mode = int(sc[3])
    # roll the model over the horizon, vectorised over particles
    X = np.empty((M, N, 4))
    n, e, v, chi = (np.full(M, x0[k]) for k in range(4))
    for s in range(N):
        n, e, v, chi = discrete_step(n, e, v, chi, U[:, s], U[:, N + s], p)
        X[:, s, 0], X[:, s, 1], X[:, s, 2], X[:, s, 3] = n, e, v, chi
    err = X - des[None]
    err[..., 3] = wrap(err[..., 3])
    term = w[0] * (err[..., 0] ** 2 + err[..., 1] ** 2) + w[1] * err[..., 2] ** 2 + w[2] * err[
        ..., 3
    ] ** 2
    term[:, -1] *= w[3]
    cost = term.sum(axis=1)
    # move suppression (see the kernel)
    ov = U[:, :N] - des[None, :, 2]
    oc = wrap(U[:, N:] - des[None, :, 3])
    dv_ = np.diff(ov, axis=1)
    dc_ = wrap(np.diff(oc, axis=1))
    cost = cost + mv[0] * (dv_ ** 2).sum(axis=1) + mv[1] * (dc_ ** 2).sum(axis=1)
    if mv[4] > 0.0:
        cost = cost + mv[0] * (ov[:, 0] - mv[2]) ** 2 + mv[1] * wrap(oc[:, 0] - mv[3]) ** 2

    pn, pe = X[..., 0], X[..., 1]  # (M, N)
    g = np.zeros((M, N))
    for z in range(len(nfz)):
        g += nfz_violation(np.hypot(pn - nfz[z, 0], pe - nfz[z, 1]), nfz[z, 2], margin)
    K = nb.shape[0]
    if K:
        d = np.hypot(pn[:, :, None] - nb[None, :, :, 0].transpose(0, 2, 1),
                     pe[:, :, None] - nb[None, :, :, 1].transpose(0, 2, 1))  # (M, N, K)
        g += collision_violation(d, d_safe + clr[None, None, :], margin).sum(axis=2)
        if mode == COMM_ALL_PAIRS:
            g += COMM_WEIGHT * comm_violation(d, d_com, margin).sum(axis=2)
        elif mode == COMM_CONNECTED:
            compT = comp.T  # (N, K)
            for ck in range(K):
                mask = compT == ck  # (N, K)
                present = mask.any(axis=1)  # (N,)
                mind = np.where(mask[None], d, np.inf).min(axis=2)  # (M, N)
                g += COMM_WEIGHT * np.where(
                    present[None], comm_violation(np.where(present[None], mind, 0.0), d_com,
                                                  margin), 0.0)
    for r in range(len(ewr)):
        j = int(ewr[r, 4])
        dr = np.hypot(pn - ewr[r, 0], pe - ewr[r, 1])
        if j == JAM_SELF:
            reff = ewr_effective_radius(ewr[r, 2], ewr[r, 3], dr)  # (M, N)
            dk = np.hypot(nb[:, :, 0] - ewr[r, 0], nb[:, :, 1] - ewr[r, 1])  # (K, N)
            g += JAMMER_SHARE_WEIGHT * ewr_violation(dk[None], reff[:, None, :], margin).sum(axis=1)
        elif j >= 0:
            dj = np.hypot(nb[j, :, 0] - ewr[r, 0], nb[j, :, 1] - ewr[r, 1])  # (N,)
            g += ewr_violation(dr, ewr_effective_radius(ewr[r, 2], ewr[r, 3], dj)[None], margin)
        else:
            g += ewr_violation(dr, ewr[r, 2], margin)
    for r in range(len(adr)):
        j = int(adr[r, 5])
        an, ae = pn - adr[r, 0], pe - adr[r, 1]
        rho_i = np.hypot(an, ae)
        if j == JAM_SELF:
            bn, be = nb[:, :, 0] - adr[r, 0], nb[:, :, 1] - adr[r, 1]  # (K, N)
            rho_k = np.hypot(bn, be)
            cs = (an[:, None] * bn[None] + ae[:, None] * be[None]) / np.maximum(
                rho_i[:, None] * rho_k[None], 1e-9)
            g += JAMMER_SHARE_WEIGHT * adr_violation(rho_k[None], rho_i[:, None], cs, adr[r, 2],
                                                     adr[r, 3], adr[r, 4], margin, True
                                                     ).sum(axis=1)
        elif j >= 0:
            bn, be = nb[j, :, 0] - adr[r, 0], nb[j, :, 1] - adr[r, 1]
            rho_j = np.hypot(bn, be)
            cs = (an * bn + ae * be) / np.maximum(rho_i * rho_j, 1e-9)
            g += adr_violation(rho_i, rho_j[None], cs, adr[r, 2], adr[r, 3], adr[r, 4], margin,
                               True)
        else:
            g += adr_violation(rho_i, 0.0, 1.0, adr[r, 2], adr[r, 3], adr[r, 4], margin, False)
    viol = g.sum(axis=1)
    if len(nfz):
        last = X[:, -1]
        viol = viol + ESCAPE_WEIGHT * nfz_escape_violation(last[:, 0], last[:, 1], last[:, 2],
                                                           last[:, 3], nfz, margin, p)
    return cost, viol


# --------------------------------------------------------------------------- solving
# The whole solve is one compiled call: optimiser loop and cost kernel fused by numba. It
# releases the GIL (it touches no Python object but its own generator), so the agents of
# one step solve in parallel threads (`sim`, `agent --count`).


@numba.njit(cache=True, nogil=True)
def _solve_rqpso(params, lo, hi, rng, particles, iterations, d_low, mutation_l,  # type: ignore[no-untyped-def]
                 diversity_mode, b_divergence, init):
    return rqpso(dmpc_cost_kernel, params, lo, hi, rng, particles, iterations, d_low,
                 mutation_l, diversity_mode, b_divergence, init)


@numba.njit(cache=True, nogil=True)
def _solve_qpso(params, lo, hi, rng, particles, iterations, init):  # type: ignore[no-untyped-def]
    return qpso(dmpc_cost_kernel, params, lo, hi, rng, particles, iterations, init)


@numba.njit(cache=True, nogil=True)
def _solve_pso(params, lo, hi, rng, particles, iterations, init):  # type: ignore[no-untyped-def]
    return pso(dmpc_cost_kernel, params, lo, hi, rng, particles, iterations, 0.5, 2.0, 2.0,
               0.2, init)


_COMPILED = {"rqpso": _solve_rqpso, "qpso": _solve_qpso, "pso": _solve_pso}

# numba's cache stamps each function with this file only; the compiled code also holds
# the register_jitable functions of these modules (formation_core.jitcache)
KERNEL_SOURCES = tuple(m.__file__ for m in (_constraints, _optimizers, _threats, _vehicle))
KERNEL_DISPATCHERS = (_dist, dmpc_cost_kernel, _solve_rqpso, _solve_qpso, _solve_pso)
for _d in KERNEL_DISPATCHERS:
    stamp_with_sources(_d, KERNEL_SOURCES)


def neighbour_tracking_cost(
    predicted: NDArray[np.float64], desired: NDArray[np.float64], weights: DmpcWeights
) -> float:
    """sum_j sum_s ||e_j(k+s|k)||_Q^2 over the neighbours' published predictions (16)."""
    if predicted.size == 0:
        return 0.0
    err = predicted - desired
    err[..., 3] = wrap(err[..., 3])
    term = weights.q_pos * (err[..., 0] ** 2 + err[..., 1] ** 2) + weights.q_speed * err[
        ..., 2
    ] ** 2 + weights.q_heading * err[..., 3] ** 2
    term[..., -1] *= weights.q_terminal
    return float(term.sum())


def solve_problem(problem: DmpcProblem, options: SolverOptions, rng: np.random.Generator, *,
                  warm_start: NDArray[np.float64] | None = None,
                  compiled: bool = True) -> DmpcSolution:
    """:func:`solve` with the settings of `options`."""
    return solve(problem, options.optimizer, rng, options.particles, options.iterations,
                 warm_start=warm_start, d_low=options.d_low, mutation_l=options.mutation_l,
                 diversity_mode=options.diversity_mode, b_divergence=options.b_divergence,
                 compiled=compiled)


def solve(
    problem: DmpcProblem,
    optimizer: str,
    rng: np.random.Generator,
    particles: int,
    iterations: int,
    *,
    warm_start: NDArray[np.float64] | None = None,
    d_low: float = D_LOW,
    mutation_l: float = MUTATION_L,
    diversity_mode: int = 0,
    b_divergence: float = B_DIVERGENCE,
    compiled: bool = True,
) -> DmpcSolution:
    """Solve one DMPC subproblem; `compiled=False` runs the numpy baseline."""
    params = problem.pack()
    lo, hi = problem.bounds()
    init = None
    if warm_start is not None:
        init = np.clip(np.asarray(warm_start, float), lo, hi)
    if compiled:
        kernel = _COMPILED[optimizer]
        if optimizer == "rqpso":
            out = kernel(params, lo, hi, rng, particles, iterations, d_low, mutation_l,
                         diversity_mode, b_divergence, init)
        else:
            out = kernel(params, lo, hi, rng, particles, iterations, init)
    elif optimizer == "rqpso":
        out = rqpso(dmpc_cost_numpy, params, lo, hi, rng, particles, iterations, d_low,
                    mutation_l, diversity_mode, b_divergence, init)
    elif optimizer == "qpso":
        out = qpso(dmpc_cost_numpy, params, lo, hi, rng, particles, iterations, init)
    elif optimizer == "pso":
        out = pso(dmpc_cost_numpy, params, lo, hi, rng, particles, iterations, init=init)
    else:
        raise ValueError(f"unknown optimizer {optimizer!r} (rqpso, qpso, pso)")
    x, cost, viol, trace_c, trace_v = out
    n = problem.horizon
    commands = np.stack([x[:n], x[n:]], axis=1)
    states = predict(problem.x0, commands[None, :, 0], commands[None, :, 1], problem.vehicle)[0]
    return DmpcSolution(
        commands=commands,
        states=states,
        cost=float(cost),
        violation=float(viol),
        formation_cost=float(cost) + problem.alpha * problem.neighbour_desired_cost,
        trace_cost=np.asarray(trace_c),
        trace_violation=np.asarray(trace_v),
        u=np.asarray(x),
    )


def shift_warm_start(u: NDArray[np.float64], horizon: int) -> NDArray[np.float64]:
    """Previous plan shifted by one step, the last command repeated (python-control style)."""
    v, c = u[:horizon], u[horizon:]
    return np.concatenate([v[1:], v[-1:], c[1:], c[-1:]])
