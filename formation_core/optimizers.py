"""Swarm optimisers for the DMPC plan (paper (19)-(32), MODEL.md §6): PSO, QPSO and RQPSO.

One source, two ways to run it:

- From Python, with any Python ``cost_fn``: every step is vectorised numpy over
  particles x dimensions (the "numpy baseline").
- From an ``@numba.njit`` function that passes an ``@numba.njit`` ``cost_fn``: the public
  optimisers are numba ``register_jitable`` functions, so the same source compiles into the
  caller (arguments may be positional; defaults and keywords work too), and the caller may
  use ``cache=True``.

How. The loop over iterations (random draws, bookkeeping of bests, modes, traces) is written
once, in the closures made by :func:`_pso_for` and :func:`_quantum_for`, which close over
``cost_fn``. Python runs the closure directly; in compiled code :func:`_bind` jit-compiles it
once per njit cost function, so the cost is called as a known function and no function
object is passed between compiled functions (passing one embeds its address in the machine
code and makes every caller uncacheable, numba issue #2956). The per-iteration array
kernels (``_pso_move``, ``_quantum_move``, ...) each have a numpy body, which Python runs,
and a plain-loop body (``<kernel>.loops``), which numba compiles in its place
(``numba.extending.overload``): numba's array expressions on 20 x 16 arrays spend as much
on allocation and broadcasting as on arithmetic (3.5-4.3 ms per 20 x 400 run, against
0.7-1.3 ms with loops) and compile three times slower. The two bodies perform the same
float operations in the same order; the tests check that they agree.

Contract. ``cost_fn(X, params) -> (cost, viol)``: ``X`` is an (M, D) float64 array of
candidates, ``params`` is passed through untouched (a tuple of arrays), and the two (M,)
float64 results are the objective (not NaN) and the total constraint violation (>= 0,
exactly 0 when feasible). Candidates are compared feasibility-first (Deb's rules,
:func:`better`).

Every optimiser evaluates the cost exactly ``particles * (iterations + 1)`` times, in
``iterations + 1`` calls of ``particles`` rows each (the initial swarm, then one batch per
iteration), so PSO, QPSO and RQPSO compare at equal cost. The global best is always a point
whose cost was evaluated; the traces hold its cost and violation after each iteration
(Figure 14 is that trace) and are monotone in Deb's order.

All randomness comes from the caller's ``numpy.random.Generator``. numba (0.68) shares the
generator's state with Python and reproduces numpy's streams for the four methods used here
(``random``, ``standard_exponential``, ``standard_normal``, ``integers``), so a seed fixes a
run in either mode (and, in practice, both modes give the same run).

Each optimiser returns the plain tuple ``(x, cost, violation, trace_cost, trace_violation)``;
:func:`as_result` wraps it in the frozen :class:`OptResult` for Python callers.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np
from numba.core import types
from numba.core.errors import TypingError
from numba.extending import overload, register_jitable
from numpy.typing import NDArray

from formation_core.errors import ConfigError
from formation_core.paper import B_DIVERGENCE, D_LOW, ITERATIONS, MUTATION_L, PARTICLES

__all__ = [
    "DIVERSITY_P",
    "DIVERSITY_X",
    "OptResult",
    "as_result",
    "best_index",
    "better",
    "box_diagonal",
    "diversity",
    "mutate",
    "pso",
    "qpso",
    "rqpso",
    "rqpso_diagnostics",
]

DIVERSITY_X = 0  # RQPSO diversity measured on current positions (the paper's DGQPSO_X)
DIVERSITY_P = 1  # ... on personal bests (DGQPSO_P)

Array = NDArray[np.float64]
CostFn = Callable[[Array, tuple], tuple[Array, Array]]
OptTuple = tuple[Array, float, float, Array, Array]


@dataclass(frozen=True)
class OptResult:
    """One optimiser run: best plan, its cost and violation, and the per-iteration traces."""

    x: Array
    cost: float
    violation: float
    trace_cost: Array
    trace_violation: Array

    @property
    def feasible(self) -> bool:
        return self.violation == 0.0


def as_result(tup: tuple) -> OptResult:
    """Wrap an optimiser's plain tuple ``(x, cost, viol, trace_cost, trace_viol, ...)``."""
    x, cost, viol, trace_cost, trace_viol = tup[:5]
    return OptResult(
        np.asarray(x, dtype=np.float64), float(cost), float(viol),
        np.asarray(trace_cost, dtype=np.float64), np.asarray(trace_viol, dtype=np.float64),
    )


def _compiled_as(loops: Callable) -> Callable[[Callable], Callable]:
    """Let numba compile ``loops`` wherever the decorated numpy kernel is called in jitted code.

    Python calls the numpy body; ``kernel.loops`` keeps the loop body reachable for tests.
    """

    def register(kernel: Callable) -> Callable:
        @overload(kernel, inline="never", strict=False)
        def _typer(*args, **kwargs):  # numba typing hook: always the loop body
            return loops

        kernel.loops = loops  # type: ignore[attr-defined]
        return kernel

    return register


# --- comparison ------------------------------------------------------------------------------


@register_jitable
def better(cost_a: Array | float, viol_a: Array | float, cost_b: Array | float,
           viol_b: Array | float) -> NDArray[np.bool_] | bool:
    """Deb's feasibility-first order: is a strictly better than b? Elementwise; scalars too.

    Both feasible: lower cost wins. Otherwise lower violation wins, so a feasible candidate
    beats every infeasible one. Equal candidates are not better than each other.
    """
    return ((viol_a == 0.0) & (viol_b == 0.0) & (cost_a < cost_b)) | (viol_a < viol_b)


def _best_index_loops(cost: Array, viol: Array) -> int:
    best = -1
    for i in range(cost.shape[0]):
        if viol[i] == 0.0 and (best < 0 or cost[i] < cost[best]):
            best = i
    if best >= 0:
        return best
    best = 0
    for i in range(1, viol.shape[0]):
        if viol[i] < viol[best]:
            best = i
    return best


@_compiled_as(_best_index_loops)
def best_index(cost: Array, viol: Array) -> int:
    """Index of the best candidate in Deb's order (the first one among equals)."""
    feasible = viol == 0.0
    if feasible.any():
        i = int(np.argmin(np.where(feasible, cost, np.inf)))
        return i if feasible[i] else int(np.argmax(feasible))  # all feasible costs +inf
    return int(np.argmin(viol))


# --- diversity and mutation (28)-(30) ---------------------------------------------------------


@register_jitable
def box_diagonal(lo: Array, hi: Array) -> float:
    """|A| of (29): the length of the longest diagonal of the box [lo, hi], ||hi - lo||."""
    s = 0.0
    for j in range(lo.shape[0]):
        s += (hi[j] - lo[j]) * (hi[j] - lo[j])
    return math.sqrt(s)


def _diversity_loops(S: Array, width: Array) -> float:
    M, D = S.shape
    centre = np.zeros(D)
    for i in range(M):
        for j in range(D):
            centre[j] += S[i, j]
    for j in range(D):
        centre[j] /= M
    total = 0.0
    for i in range(M):
        s = 0.0
        for j in range(D):
            d = (S[i, j] - centre[j]) / width[j]
            s += d * d
        total += math.sqrt(s)
    return total / M / math.sqrt(D)


@_compiled_as(_diversity_loops)
def _diversity(S: Array, width: Array) -> float:
    M, D = S.shape
    centre = S.sum(axis=0) / M
    dist = np.sqrt(np.sum(((S - centre) / width) ** 2, axis=1))
    return float(dist.sum() / M / math.sqrt(D))


@register_jitable
def box_widths(lo: Array, hi: Array) -> Array:
    """Each dimension's search width hi - lo (floored, so a degenerate one cannot divide
    by zero)."""
    return np.maximum(hi - lo, 1e-12)


@register_jitable
def diversity(S: Array, lo: Array, hi: Array) -> float:
    """Diversity (28) of a swarm ``S`` (M, D): mean distance of its rows to their centroid,
    each dimension in units of its own search width, over sqrt(D).

    For equal bounds this is (28)-(29) exactly (|A| = width sqrt(D)). For the DMPC's box -
    speeds in m/s, headings in rad - the paper's |A| would be set by the speed widths
    alone (tens of m/s against tenths of a rad) and the measure blind to the headings;
    normalising per dimension weighs every dimension alike (a documented deviation from
    MODEL.md §6).
    """
    return _diversity(S, box_widths(lo, hi))


def _mutant_loops(G: Array, eps: Array, scale: Array, lo: Array, hi: Array) -> Array:
    out = np.empty(G.shape[0])
    for j in range(G.shape[0]):
        out[j] = min(max(G[j] + scale[j] * eps[j], lo[j]), hi[j])
    return out


@_compiled_as(_mutant_loops)
def _mutant(G: Array, eps: Array, scale: Array, lo: Array, hi: Array) -> Array:
    return np.minimum(np.maximum(G + scale * eps, lo), hi)


@register_jitable
def mutate(G: Array, lo: Array, hi: Array, mutation_l: float,
           rng: np.random.Generator) -> Array:
    """Mutation (30), per dimension: ``G_j + l sqrt(D) (hi_j - lo_j) eps_j``, eps ~ N(0, 1),
    clipped to [lo, hi] - for equal bounds exactly (30)'s ``l |A| eps``."""
    eps = rng.standard_normal(G.shape[0])
    return _mutant(G, eps, mutation_l * math.sqrt(G.shape[0]) * box_widths(lo, hi), lo, hi)


# --- per-iteration kernels --------------------------------------------------------------------


def _uniform_swarm_loops(U: Array, lo: Array, hi: Array) -> Array:
    M, D = U.shape
    X = np.empty((M, D))
    for i in range(M):
        for j in range(D):
            X[i, j] = lo[j] + (hi[j] - lo[j]) * U[i, j]
    return X


@_compiled_as(_uniform_swarm_loops)
def _uniform_swarm(U: Array, lo: Array, hi: Array) -> Array:
    """Map U(0, 1) draws (M, D) into the box."""
    return lo + (hi - lo) * U


def _update_personal_loops(X: Array, cost: Array, viol: Array,
                           P: Array, Pcost: Array, Pviol: Array) -> None:
    M, D = X.shape
    for i in range(M):
        if better(cost[i], viol[i], Pcost[i], Pviol[i]):
            for j in range(D):
                P[i, j] = X[i, j]
            Pcost[i] = cost[i]
            Pviol[i] = viol[i]


@_compiled_as(_update_personal_loops)
def _update_personal(X: Array, cost: Array, viol: Array,
                     P: Array, Pcost: Array, Pviol: Array) -> None:
    """Step 4: each personal best moves to the new position if that is better (in place)."""
    imp = better(cost, viol, Pcost, Pviol)
    P[imp] = X[imp]
    Pcost[imp] = cost[imp]
    Pviol[imp] = viol[imp]


def _pso_move_loops(X: Array, V: Array, P: Array, G: Array, r1: Array, r2: Array, w: float,
                    c1: float, c2: float, vmax_frac: float, lo: Array, hi: Array) -> None:
    M, D = X.shape
    for i in range(M):
        for j in range(D):
            vm = vmax_frac * (hi[j] - lo[j])
            v = w * V[i, j] + c1 * r1[i, j] * (P[i, j] - X[i, j]) + c2 * r2[i, j] * (G[j] - X[i, j])
            v = min(max(v, -vm), vm)
            V[i, j] = v
            X[i, j] = min(max(X[i, j] + v, lo[j]), hi[j])


@_compiled_as(_pso_move_loops)
def _pso_move(X: Array, V: Array, P: Array, G: Array, r1: Array, r2: Array, w: float,
              c1: float, c2: float, vmax_frac: float, lo: Array, hi: Array) -> None:
    """PSO velocity and position update, in place (V clamped, X clipped)."""
    vmax = vmax_frac * (hi - lo)
    V[:] = w * V + c1 * r1 * (P - X) + c2 * r2 * (G - X)
    np.minimum(np.maximum(V, -vmax), vmax, out=V)
    np.minimum(np.maximum(X + V, lo), hi, out=X)


def _column_mean_loops(S: Array) -> Array:
    M, D = S.shape
    out = np.zeros(D)
    for i in range(M):
        for j in range(D):
            out[j] += S[i, j]
    for j in range(D):
        out[j] /= M
    return out


@_compiled_as(_column_mean_loops)
def _column_mean(S: Array) -> Array:
    """Mbest (24): the mean of the rows."""
    return S.sum(axis=0) / S.shape[0]


def _other_index_loops(offsets: NDArray[np.int64]) -> NDArray[np.int64]:
    M = offsets.shape[0]
    k = np.empty(M, dtype=np.int64)
    for i in range(M):
        k[i] = (i + offsets[i]) % M
    return k


@_compiled_as(_other_index_loops)
def _other_index(offsets: NDArray[np.int64]) -> NDArray[np.int64]:
    """k_i = (i + offset_i) mod M: with offsets in [1, M), a uniformly random k_i != i."""
    M = offsets.shape[0]
    return (np.arange(M) + offsets) % M


def _quantum_move_loops(X: Array, P: Array, Pcost: Array, Pviol: Array, G: Array,
                        k: NDArray[np.int64], mbest: Array, u: Array, expo: Array, b: float,
                        lo: Array, hi: Array) -> None:
    M, D = X.shape
    for i in range(M):
        ki = k[i]
        chosen = better(Pcost[ki], Pviol[ki], Pcost[i], Pviol[i])
        for j in range(D):
            second = P[ki, j] if chosen else G[j]
            two_u = 2.0 * u[i, j]
            plus = two_u >= 1.0
            zeta = two_u - 1.0 if plus else two_u
            p = zeta * P[i, j] + (1.0 - zeta) * second
            step = b * abs(mbest[j] - X[i, j]) * expo[i, j]
            x = p + step if plus else p - step
            X[i, j] = min(max(x, lo[j]), hi[j])


@_compiled_as(_quantum_move_loops)
def _quantum_move(X: Array, P: Array, Pcost: Array, Pviol: Array, G: Array,
                  k: NDArray[np.int64], mbest: Array, u: Array, expo: Array, b: float,
                  lo: Array, hi: Array) -> None:
    """Attractor (23)/(31)-(32) and update (25), in place; X clipped to [lo, hi].

    The second point of particle i is P_k (k = k[i]) if P_k is better than P_i, else G; with
    k[i] == i (plain QPSO) it is always G. One U(0, 1) draw u per element gives both the sign
    (u >= 1/2) and zeta = frac(2u) (exactly uniform, independent of the sign); ``expo`` is a
    standard exponential, distributed as ln(1/u') for u' ~ U(0, 1).
    """
    chosen = better(Pcost[k], Pviol[k], Pcost, Pviol)
    second = np.where(chosen.reshape((-1, 1)), P[k], G)
    two_u = 2.0 * u
    plus = two_u >= 1.0
    zeta = np.where(plus, two_u - 1.0, two_u)
    p = zeta * P + (1.0 - zeta) * second
    step = b * np.abs(mbest - X) * expo
    np.minimum(np.maximum(np.where(plus, p + step, p - step), lo), hi, out=X)


# --- the optimisers ---------------------------------------------------------------------------


@register_jitable
def _check(lo: Array, hi: Array, particles: int, iterations: int) -> None:
    if lo.ndim != 1 or hi.ndim != 1 or lo.shape[0] != hi.shape[0] or lo.shape[0] < 1:
        raise ConfigError("optimizer: lo and hi must be 1-D arrays of the same, nonzero length")
    for j in range(lo.shape[0]):
        if not (math.isfinite(lo[j]) and math.isfinite(hi[j]) and lo[j] < hi[j]):
            raise ConfigError("optimizer: every bound must be finite with lo < hi")
    if particles < 2:
        raise ConfigError("optimizer: particles must be >= 2")
    if iterations < 1:
        raise ConfigError("optimizer: iterations must be >= 1")


@register_jitable
def _check_batch(cost: Array, viol: Array, M: int) -> None:
    if cost.shape[0] != M or viol.shape[0] != M:
        raise ConfigError("optimizer: cost_fn must return two arrays of one value per row of X")


def _place_init_loops(X: Array, init: Array, lo: Array, hi: Array) -> None:
    if init.ndim != 1 or init.shape[0] != lo.shape[0]:
        raise ConfigError("optimizer: init must be a 1-D array of the length of lo")
    for j in range(lo.shape[0]):
        X[0, j] = min(max(init[j], lo[j]), hi[j])


def _place_no_init(X: Array, init: None, lo: Array, hi: Array) -> None:
    return None


def _place_init(X: Array, init: Array | None, lo: Array, hi: Array) -> None:
    """Warm start: particle 0 at ``init`` clipped to the box; nothing when ``init`` is None."""
    if init is None:
        return
    if init.ndim != 1 or init.shape[0] != lo.shape[0]:
        raise ConfigError("optimizer: init must be a 1-D array of the length of lo")
    X[0] = np.minimum(np.maximum(init, lo), hi)


@overload(_place_init, inline="never", strict=False)
def _place_init_typer(X, init, lo, hi):  # chosen by init's type at compile time
    if init is None or isinstance(init, (types.NoneType, types.Omitted)):
        return _place_no_init
    return _place_init_loops


# The loops over iterations, as closures over ``cost_fn`` (see the module docstring). The
# public functions and the ``_run_*`` hops are inlined into a compiled caller, so the njit
# cost function never crosses a compiled call as a value.

_BOUND: dict[tuple[Callable, object], Callable] = {}


def _bind(factory: Callable, cost_fn_type: types.Type) -> Callable:
    """The compiled closure ``factory(cost_fn)`` for the njit cost function of this type."""
    if not isinstance(cost_fn_type, types.Dispatcher):
        raise TypingError(f"optimizer: cost_fn must be an @numba.njit function, not {cost_fn_type}")
    key = (factory, cost_fn_type.dispatcher)
    if key not in _BOUND:
        _BOUND[key] = numba.njit(factory(cost_fn_type.dispatcher))
    return _BOUND[key]


def _pso_for(cost_fn: Callable) -> Callable:
    def run(params, lo, hi, rng, particles, iterations, w, c1, c2, vmax_frac, init):
        M = int(particles)
        T = int(iterations)
        _check(lo, hi, M, T)
        D = lo.shape[0]
        X = _uniform_swarm(rng.random((M, D)), lo, hi)
        _place_init(X, init, lo, hi)
        cost, viol = cost_fn(X, params)
        _check_batch(cost, viol, M)
        P = X.copy()
        Pcost = cost.copy()
        Pviol = viol.copy()
        g = best_index(Pcost, Pviol)
        G = P[g].copy()
        Gcost = Pcost[g]
        Gviol = Pviol[g]
        V = np.zeros((M, D))
        trace_cost = np.empty(T)
        trace_viol = np.empty(T)
        for t in range(T):
            r1 = rng.random((M, D))
            r2 = rng.random((M, D))
            _pso_move(X, V, P, G, r1, r2, w, c1, c2, vmax_frac, lo, hi)
            cost, viol = cost_fn(X, params)
            _check_batch(cost, viol, M)
            _update_personal(X, cost, viol, P, Pcost, Pviol)
            i = best_index(Pcost, Pviol)
            if better(Pcost[i], Pviol[i], Gcost, Gviol):
                G = P[i].copy()
                Gcost = Pcost[i]
                Gviol = Pviol[i]
            trace_cost[t] = Gcost
            trace_viol[t] = Gviol
        return G, float(Gcost), float(Gviol), trace_cost, trace_viol

    return run


def _quantum_for(cost_fn: Callable) -> Callable:
    """QPSO (``revised=False``) or RQPSO (``revised=True``), with the diversity traces.

    One iteration t (the paper's Steps 2-12; the diversity test of Steps 9-11 is done at the
    end of the previous iteration, which is the same loop rotated):

    1. b = 1 - 0.5 t / (T - 1), 1 -> 0.5 (26); ``b_divergence`` while divergent (RQPSO).
    2. Mbest = mean of the personal bests (24).
    3. Attractor p = zeta P_i + (1 - zeta) G_i, zeta ~ U(0, 1) per element ((23) with
       c1 = c2 read as one uniform weight; (32)). QPSO: G_i = G. RQPSO selection (31): a
       uniformly random k != i, and G_i = P_k if P_k is better than P_i (Deb), else G.
    4. X = p +- b |Mbest - X| ln(1/u) (25), random sign, clipped to [lo, hi].
    5. RQPSO, divergent: the particle that owns G is placed at the mutated G (30) instead of
       its own move, so the mutant is evaluated in this batch and replaces G only by beating
       it. G is never an unevaluated point and each batch still has M rows.
    6. Evaluate the batch; update personal bests, then G (Steps 4-6).
    7. RQPSO: divergent := diversity (28) of X (``diversity_mode=0``) or of P (``1``) < d_low.
       Divergence mode thus lasts exactly until diversity is back at or above d_low, with a
       mutation in every divergent iteration. The initial swarm is tested too.

    Draws per iteration: U(0, 1) (M, D), standard exponential (M, D); RQPSO adds M integers
    for k and, when divergent, D standard normals for (30).
    """

    def run(params, lo, hi, rng, particles, iterations, revised, d_low, mutation_l,
            diversity_mode, b_divergence, init):
        M = int(particles)
        T = int(iterations)
        _check(lo, hi, M, T)
        if diversity_mode != DIVERSITY_X and diversity_mode != DIVERSITY_P:
            raise ConfigError("rqpso: diversity_mode must be 0 (positions) or 1 (personal bests)")
        D = lo.shape[0]
        width = box_widths(lo, hi)
        step = mutation_l * math.sqrt(D) * width  # (30) per dimension (see `mutate`)
        X = _uniform_swarm(rng.random((M, D)), lo, hi)
        _place_init(X, init, lo, hi)
        cost, viol = cost_fn(X, params)
        _check_batch(cost, viol, M)
        P = X.copy()
        Pcost = cost.copy()
        Pviol = viol.copy()
        g = best_index(Pcost, Pviol)
        G = P[g].copy()
        Gcost = Pcost[g]
        Gviol = Pviol[g]
        k = np.arange(M)  # plain QPSO: every particle "selects" itself, so G_i = G
        divergent = False
        if revised:
            divergent = _diversity(X if diversity_mode == DIVERSITY_X else P, width) < d_low
        trace_cost = np.empty(T)
        trace_viol = np.empty(T)
        trace_div = np.zeros(T)
        trace_divergent = np.zeros(T, dtype=np.bool_)
        for t in range(T):
            trace_divergent[t] = divergent
            if divergent:
                b = b_divergence
            elif T > 1:
                b = 1.0 - 0.5 * t / (T - 1)
            else:
                b = 1.0
            mbest = _column_mean(P)
            u = rng.random((M, D))
            expo = rng.standard_exponential((M, D))
            if revised:
                k = _other_index(rng.integers(1, M, size=M))
            _quantum_move(X, P, Pcost, Pviol, G, k, mbest, u, expo, b, lo, hi)
            if divergent:
                X[g] = _mutant(G, rng.standard_normal(D), step, lo, hi)
            cost, viol = cost_fn(X, params)
            _check_batch(cost, viol, M)
            _update_personal(X, cost, viol, P, Pcost, Pviol)
            i = best_index(Pcost, Pviol)
            if better(Pcost[i], Pviol[i], Gcost, Gviol):
                g = i
                G = P[i].copy()
                Gcost = Pcost[i]
                Gviol = Pviol[i]
            trace_cost[t] = Gcost
            trace_viol[t] = Gviol
            if revised:
                d = _diversity(X if diversity_mode == DIVERSITY_X else P, width)
                trace_div[t] = d
                divergent = d < d_low
        return G, float(Gcost), float(Gviol), trace_cost, trace_viol, trace_div, trace_divergent

    return run


def _run_pso(cost_fn, params, lo, hi, rng, particles, iterations, w, c1, c2, vmax_frac, init):
    return _pso_for(cost_fn)(params, lo, hi, rng, particles, iterations, w, c1, c2, vmax_frac,
                             init)


@overload(_run_pso, inline="always", strict=False)
def _run_pso_typer(cost_fn, params, lo, hi, rng, particles, iterations, w, c1, c2, vmax_frac,
                   init):
    run = _bind(_pso_for, cost_fn)

    def impl(cost_fn, params, lo, hi, rng, particles, iterations, w, c1, c2, vmax_frac, init):
        return run(params, lo, hi, rng, particles, iterations, w, c1, c2, vmax_frac, init)

    return impl


def _run_quantum(cost_fn, params, lo, hi, rng, particles, iterations, revised, d_low,
                 mutation_l, diversity_mode, b_divergence, init):
    return _quantum_for(cost_fn)(params, lo, hi, rng, particles, iterations, revised, d_low,
                                 mutation_l, diversity_mode, b_divergence, init)


@overload(_run_quantum, inline="always", strict=False)
def _run_quantum_typer(cost_fn, params, lo, hi, rng, particles, iterations, revised, d_low,
                       mutation_l, diversity_mode, b_divergence, init):
    run = _bind(_quantum_for, cost_fn)

    def impl(cost_fn, params, lo, hi, rng, particles, iterations, revised, d_low, mutation_l,
             diversity_mode, b_divergence, init):
        return run(params, lo, hi, rng, particles, iterations, revised, d_low, mutation_l,
                   diversity_mode, b_divergence, init)

    return impl


@register_jitable(inline="always")
def pso(cost_fn: CostFn, params: tuple, lo: Array, hi: Array, rng: np.random.Generator,
        particles: int = 20, iterations: int = 400, w: float = 0.5, c1: float = 2.0,
        c2: float = 2.0, vmax_frac: float = 0.2, init: Array | None = None) -> OptTuple:
    """Global-best PSO, the paper's baseline (Section 7: w = 0.5, c1 = c2 = 2).

    ``V = w V + c1 r1 (P_i - X) + c2 r2 (G - X)``, r1, r2 ~ U(0, 1) per element, V clamped to
    +-``vmax_frac`` (hi - lo), X clipped to [lo, hi]; velocities start at zero.
    ``init`` (D,) puts particle 0 there (clipped). Evaluates the cost exactly
    ``particles * (iterations + 1)`` times.
    Returns ``(x, cost, violation, trace_cost, trace_violation)``.
    """
    return _run_pso(cost_fn, params, lo, hi, rng, particles, iterations, w, c1, c2, vmax_frac,
                    init)


@register_jitable(inline="always")
def qpso(cost_fn: CostFn, params: tuple, lo: Array, hi: Array, rng: np.random.Generator,
         particles: int = 20, iterations: int = 400, init: Array | None = None) -> OptTuple:
    """Quantum-behaved PSO: attractor (23), mean best (24), update (25), b 1 -> 0.5 (26).

    ``init`` (D,) puts particle 0 there (clipped). Evaluates the cost exactly
    ``particles * (iterations + 1)`` times.
    Returns ``(x, cost, violation, trace_cost, trace_violation)``.
    """
    out = _run_quantum(cost_fn, params, lo, hi, rng, particles, iterations, False, -1.0, 0.0,
                       DIVERSITY_X, 1.0, init)
    return out[0], out[1], out[2], out[3], out[4]


@register_jitable(inline="always")
def rqpso(cost_fn: CostFn, params: tuple, lo: Array, hi: Array, rng: np.random.Generator,
          particles: int = PARTICLES, iterations: int = ITERATIONS, d_low: float = D_LOW,
          mutation_l: float = MUTATION_L, diversity_mode: int = 0,
          b_divergence: float = B_DIVERGENCE,
          init: Array | None = None) -> OptTuple:
    """Revised QPSO (Section 6.2, Steps 1-13): QPSO plus selection (31)-(32) and diversity
    guidance (28)-(30); the iteration is spelled out in :func:`_quantum_for`.

    Diversity is measured on positions (``diversity_mode=0``, DGQPSO_X) or on personal bests
    (``1``, DGQPSO_P), per dimension in units of its search width (:func:`diversity`). While
    it is below ``d_low`` the swarm is divergent: b = ``b_divergence``, and the global best is
    mutated by ``mutation_l sqrt(D) (hi - lo) eps`` (:func:`mutate`)
    into the next batch in place of its own particle's move, so the cost is evaluated exactly
    ``particles * (iterations + 1)`` times. ``init`` (D,) puts particle 0 there (clipped).
    Returns ``(x, cost, violation, trace_cost, trace_violation)``.
    """
    out = _run_quantum(cost_fn, params, lo, hi, rng, particles, iterations, True, d_low,
                       mutation_l, diversity_mode, b_divergence, init)
    return out[0], out[1], out[2], out[3], out[4]


@register_jitable(inline="always")
def rqpso_diagnostics(cost_fn: CostFn, params: tuple, lo: Array, hi: Array,
                      rng: np.random.Generator, particles: int = PARTICLES,
                      iterations: int = ITERATIONS, d_low: float = D_LOW,
                      mutation_l: float = MUTATION_L, diversity_mode: int = 0,
                      b_divergence: float = B_DIVERGENCE,
                      init: Array | None = None) -> tuple:
    """:func:`rqpso`'s run (same draws, same result) plus two more traces:
    ``trace_diversity[t]`` (diversity after iteration t) and ``trace_divergent[t]`` (whether
    iteration t ran in divergence mode, i.e. with b = b_divergence and a mutated G).

    Returns ``(x, cost, violation, trace_cost, trace_violation, trace_diversity,
    trace_divergent)``.
    """
    return _run_quantum(cost_fn, params, lo, hi, rng, particles, iterations, True, d_low,
                        mutation_l, diversity_mode, b_divergence, init)
