"""PSO, QPSO and RQPSO (formation_core.optimizers), run from Python and compiled by numba."""

from __future__ import annotations

import math
from collections.abc import Callable

import numba
import numpy as np
import pytest

from formation_core import optimizers as opt
from formation_core.errors import ConfigError
from formation_core.optimizers import (
    DIVERSITY_P,
    DIVERSITY_X,
    as_result,
    best_index,
    better,
    box_diagonal,
    diversity,
    mutate,
    pso,
    qpso,
    rqpso,
    rqpso_diagnostics,
)

NAMES = ("pso", "qpso", "rqpso")
PY = {"pso": pso, "qpso": qpso, "rqpso": rqpso}
WHICH = {"pso": 0, "qpso": 1, "rqpso": 2}

# Test problems share one cost function; params = (kind, data), both float64 arrays.
SPHERE, ROSENBROCK, HALFPLANE, RASTRIGIN = 0, 1, 2, 3


def problem(kind: int, data: np.ndarray | list[float]) -> tuple[np.ndarray, np.ndarray]:
    return (np.array([float(kind)]), np.asarray(data, dtype=np.float64))


@numba.njit
def cost_nb(X, params):
    """Compiled test costs: loops, summing in the same order as :func:`cost_py`."""
    kind = int(params[0][0])
    data = params[1]
    M, D = X.shape
    cost = np.empty(M)
    viol = np.zeros(M)
    for i in range(M):
        if kind == SPHERE:  # sum (x - c)^2, minimum at c
            s = 0.0
            for j in range(D):
                d = X[i, j] - data[j]
                s += d * d
        elif kind == ROSENBROCK:  # minimum 0 at (1, ..., 1)
            s = 0.0
            for j in range(D - 1):
                a = X[i, j + 1] - X[i, j] * X[i, j]
                b = 1.0 - X[i, j]
                s += 100.0 * a * a + b * b
        elif kind == HALFPLANE:  # min |x|^2 s.t. sum x >= data[0]: x_j = data[0] / D
            s = 0.0
            t = 0.0
            for j in range(D):
                s += X[i, j] * X[i, j]
                t += X[i, j]
            viol[i] = max(0.0, data[0] - t)
        else:  # Rastrigin shifted to data, minimum 0 there
            s = 10.0 * D
            for j in range(D):
                z = X[i, j] - data[j]
                s += z * z - 10.0 * math.cos(2.0 * math.pi * z)
        cost[i] = s
    return cost, viol


def cost_py(X: np.ndarray, params: tuple) -> tuple[np.ndarray, np.ndarray]:
    """The same costs in numpy, vectorised over particles."""
    kind = int(params[0][0])
    data = params[1]
    M, D = X.shape
    viol = np.zeros(M)
    if kind == SPHERE:
        cost = np.zeros(M)
        for j in range(D):
            d = X[:, j] - data[j]
            cost += d * d
    elif kind == ROSENBROCK:
        cost = np.zeros(M)
        for j in range(D - 1):
            a = X[:, j + 1] - X[:, j] * X[:, j]
            b = 1.0 - X[:, j]
            cost += 100.0 * a * a + b * b
    elif kind == HALFPLANE:
        cost = np.zeros(M)
        t = np.zeros(M)
        for j in range(D):
            cost += X[:, j] * X[:, j]
            t += X[:, j]
        viol = np.maximum(0.0, data[0] - t)
    else:
        Z = X - data
        cost = 10.0 * D + np.sum(Z * Z - 10.0 * np.cos(2.0 * np.pi * Z), axis=1)
    return cost, viol


@numba.njit
def run_nb(which, params, lo, hi, rng, particles, iterations):
    """Compiled callers pass every argument positionally (defaults for the rest)."""
    if which == 0:
        return pso(cost_nb, params, lo, hi, rng, particles, iterations)
    if which == 1:
        return qpso(cost_nb, params, lo, hi, rng, particles, iterations)
    return rqpso(cost_nb, params, lo, hi, rng, particles, iterations)


@numba.njit
def run_nb_init(params, lo, hi, rng, particles, iterations, init):
    # One compiled warm-start path (RQPSO, by keyword); the Python tests cover all three.
    return rqpso(cost_nb, params, lo, hi, rng, particles, iterations, init=init)


@numba.njit
def diagnostics_nb(params, lo, hi, rng, particles, iterations, d_low, mode):
    return rqpso_diagnostics(cost_nb, params, lo, hi, rng, particles, iterations, d_low,
                             0.000012, mode, 1.8)


@numba.njit
def better_nb(ca, va, cb, vb):
    return better(ca, va, cb, vb)


@numba.njit
def diversity_nb(S, lo, hi):
    return diversity(S, lo, hi)


def run(mode: str, name: str, params: tuple, lo: np.ndarray, hi: np.ndarray, seed: int,
        particles: int = 20, iterations: int = 400, init: np.ndarray | None = None) -> tuple:
    rng = np.random.default_rng(seed)
    if mode == "py":
        if init is None:
            return PY[name](cost_py, params, lo, hi, rng, particles, iterations)
        return PY[name](cost_py, params, lo, hi, rng, particles=particles,
                        iterations=iterations, init=init)
    if init is None:
        return run_nb(WHICH[name], params, lo, hi, rng, particles, iterations)
    assert name == "rqpso"
    return run_nb_init(params, lo, hi, rng, particles, iterations, init)


def box(D: int, half_width: float) -> tuple[np.ndarray, np.ndarray]:
    return -half_width * np.ones(D), half_width * np.ones(D)


def assert_trace_monotone(res: tuple) -> None:
    _, cost, viol, trace_cost, trace_viol = res
    for t in range(1, trace_cost.size):  # never worse than the iteration before, in Deb's order
        assert not better(trace_cost[t - 1], trace_viol[t - 1], trace_cost[t], trace_viol[t])
    assert np.all(np.diff(trace_viol) <= 0.0)
    assert (trace_cost[-1], trace_viol[-1]) == (cost, viol)


# --- better, best_index, diversity, mutation -------------------------------------------------


@pytest.mark.parametrize("fn", [better, better_nb], ids=["py", "nb"])
def test_better_truth_table(fn: Callable) -> None:
    assert fn(1.0, 0.0, 2.0, 0.0)  # both feasible: lower cost wins
    assert not fn(2.0, 0.0, 1.0, 0.0)
    assert not fn(1.0, 0.0, 1.0, 0.0)  # equal is not better
    assert fn(100.0, 0.0, -100.0, 0.1)  # feasible beats infeasible whatever the costs
    assert not fn(-100.0, 0.1, 100.0, 0.0)
    assert fn(100.0, 0.1, -100.0, 0.2)  # both infeasible: lower violation wins, cost ignored
    assert not fn(-100.0, 0.2, 100.0, 0.1)
    assert not fn(-100.0, 0.1, 100.0, 0.1)  # equal violations: neither is better


def test_better_elementwise() -> None:
    ca = np.array([1.0, 2.0, 100.0, -100.0, 100.0, 5.0])
    va = np.array([0.0, 0.0, 0.0, 0.1, 0.1, 0.3])
    cb = np.array([2.0, 1.0, -100.0, 100.0, -100.0, 5.0])
    vb = np.array([0.0, 0.0, 0.1, 0.0, 0.2, 0.3])
    expected = np.array([True, False, True, False, True, False])
    np.testing.assert_array_equal(better(ca, va, cb, vb), expected)
    compiled = [better_nb(*z) for z in zip(ca, va, cb, vb, strict=True)]
    np.testing.assert_array_equal(compiled, expected)


@pytest.mark.parametrize("fn", [best_index, best_index.loops], ids=["numpy", "loops"])
def test_best_index(fn: Callable) -> None:
    assert fn(np.array([3.0, 1.0, 2.0]), np.zeros(3)) == 1
    assert fn(np.array([3.0, -9.0, 2.0]), np.array([0.0, 0.5, 0.0])) == 2  # feasible first
    assert fn(np.array([3.0, -9.0, 2.0]), np.array([0.2, 0.5, 0.1])) == 2  # least violation
    assert fn(np.array([1.0, 1.0, 0.5]), np.array([0.1, 0.0, 0.0])) == 2
    assert fn(np.array([4.0, 4.0]), np.zeros(2)) == 0  # ties: the first
    assert fn(np.array([-1.0, np.inf]), np.array([1.0, 0.0])) == 1  # feasible at +inf cost


@pytest.mark.parametrize("fn", [diversity, diversity_nb], ids=["py", "nb"])
def test_diversity_hand_example(fn: Callable) -> None:
    # Corners of the square [0, 2]^2: centroid (1, 1), every distance sqrt(2); |A| = 2 sqrt(2).
    S = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0], [2.0, 2.0]])
    lo, hi = np.zeros(2), 2.0 * np.ones(2)
    assert fn(S, lo, hi) == pytest.approx(0.5, rel=1e-15)
    # Three points on a line in a 3-D box 10 x 10 x 10: distances 1, 0, 1 -> mean 2/3.
    S = np.array([[1.0, 5.0, 5.0], [2.0, 5.0, 5.0], [3.0, 5.0, 5.0]])
    lo, hi = np.zeros(3), 10.0 * np.ones(3)
    assert box_diagonal(lo, hi) == pytest.approx(10.0 * math.sqrt(3.0))  # (29), equal bounds
    assert fn(S, lo, hi) == pytest.approx((2.0 / 3.0) / (10.0 * math.sqrt(3.0)), rel=1e-14)
    assert fn(np.tile([1.0, 2.0, 3.0], (5, 1)), lo, hi) == 0.0  # a collapsed swarm


def test_box_diagonal_unequal_bounds() -> None:
    assert box_diagonal(np.array([0.0, -1.0]), np.array([3.0, 3.0])) == pytest.approx(5.0)


@pytest.mark.parametrize("fn", [diversity, diversity_nb], ids=["py", "nb"])
def test_diversity_weighs_every_dimension_by_its_width(fn: Callable) -> None:
    # A speed-like dimension 100 wide and a heading-like one 0.5 wide, both spread over
    # +-1/4 of their width: each contributes alike, and the narrow one is not lost.
    lo, hi = np.array([100.0, 1.0]), np.array([200.0, 1.5])
    S = np.array([[125.0, 1.125], [175.0, 1.375], [125.0, 1.375], [175.0, 1.125]])
    assert fn(S, lo, hi) == pytest.approx(math.sqrt(2 * 0.25 ** 2) / math.sqrt(2), rel=1e-14)
    # the headings collapsed: diversity halves in the normalised measure ...
    S2 = S.copy()
    S2[:, 1] = 1.25
    assert fn(S2, lo, hi) == pytest.approx(0.25 / math.sqrt(2), rel=1e-14)
    # ... where the longest-diagonal measure of (29) would barely notice (-0.001 %)
    diag = box_diagonal(lo, hi)
    d_paper = lambda A: np.mean(np.linalg.norm(A - A.mean(axis=0), axis=1)) / diag  # noqa: E731
    assert d_paper(S2) / d_paper(S) > 0.9999


def test_mutation_scales_each_dimension_by_its_width() -> None:
    lo, hi = np.array([100.0, 1.0]), np.array([200.0, 1.5])
    G = np.array([150.0, 1.25])
    rng = np.random.default_rng(5)
    steps = np.array([mutate(G, lo, hi, 0.01, rng) - G for _ in range(4000)])
    want = 0.01 * math.sqrt(2) * (hi - lo)
    np.testing.assert_allclose(steps.std(axis=0) / want, 1.0, atol=0.05)


def test_mutation_scale_and_bounds() -> None:
    lo, hi = box(4, 1.0)
    G = np.array([0.0, 0.5, -0.25, 1.0])  # last coordinate on the upper bound
    rng = np.random.default_rng(3)
    ell = 0.01
    steps = np.array([mutate(G, lo, hi, ell, rng) - G for _ in range(4000)])
    scale = ell * box_diagonal(lo, hi)  # l |A| = 0.04
    assert np.all(G + steps <= hi) and np.all(G + steps >= lo)
    np.testing.assert_allclose(steps[:, :3].std(axis=0) / scale, 1.0, atol=0.05)
    np.testing.assert_allclose(steps[:, :3].mean(axis=0) / scale, 0.0, atol=0.06)
    assert np.all(steps[:, 3] <= 0.0)  # clipped at the bound half the time
    assert np.mean(steps[:, 3] == 0.0) == pytest.approx(0.5, abs=0.05)


# --- the numpy kernels and their compiled loop bodies agree -----------------------------------


def test_kernels_numpy_and_loops_agree() -> None:
    rng = np.random.default_rng(11)
    M, D = 7, 5
    lo, hi = -np.arange(1.0, D + 1), np.arange(1.0, D + 1) * 2.0
    U = rng.random((M, D))
    X = opt._uniform_swarm(U, lo, hi)
    np.testing.assert_array_equal(X, opt._uniform_swarm.loops(U, lo, hi))
    assert np.all(lo <= X) and np.all(hi >= X)
    X0, X1 = X.copy(), X.copy()
    init = rng.normal(0.0, 5.0, D)  # partly outside the box: clipped
    opt._place_init(X0, init, lo, hi)
    opt._place_init_loops(X1, init, lo, hi)
    np.testing.assert_array_equal(X0, X1)
    np.testing.assert_array_equal(X0[0], np.clip(init, lo, hi))
    np.testing.assert_array_equal(X0[1:], X[1:])
    P = opt._uniform_swarm(rng.random((M, D)), lo, hi)
    np.testing.assert_array_equal(opt._column_mean(P), opt._column_mean.loops(P))
    offsets = rng.integers(1, M, size=M)
    k = opt._other_index(offsets)
    np.testing.assert_array_equal(k, opt._other_index.loops(offsets))
    assert np.all(k != np.arange(M))
    Pcost, Pviol = rng.random(M), np.where(rng.random(M) < 0.5, 0.0, rng.random(M))
    G = P[best_index(Pcost, Pviol)].copy()
    mbest, u, expo = opt._column_mean(P), rng.random((M, D)), rng.standard_exponential((M, D))
    for kk in (k, np.arange(M)):
        X1, X2 = X.copy(), X.copy()
        opt._quantum_move(X1, P, Pcost, Pviol, G, kk, mbest, u, expo, 0.8, lo, hi)
        opt._quantum_move.loops(X2, P, Pcost, Pviol, G, kk, mbest, u, expo, 0.8, lo, hi)
        np.testing.assert_array_equal(X1, X2)
        assert np.all(lo <= X1) and np.all(hi >= X1)
    V = rng.normal(0.0, 1.0, (M, D))
    r1, r2 = rng.random((M, D)), rng.random((M, D))
    X1, X2, V1, V2 = X.copy(), X.copy(), V.copy(), V.copy()
    opt._pso_move(X1, V1, P, G, r1, r2, 0.5, 2.0, 2.0, 0.2, lo, hi)
    opt._pso_move.loops(X2, V2, P, G, r1, r2, 0.5, 2.0, 2.0, 0.2, lo, hi)
    np.testing.assert_array_equal(X1, X2)
    np.testing.assert_array_equal(V1, V2)
    assert np.all(np.abs(V1) <= 0.2 * (hi - lo))
    cost, viol = rng.random(M), np.where(rng.random(M) < 0.5, 0.0, rng.random(M))
    bests = [(P.copy(), Pcost.copy(), Pviol.copy()) for _ in range(2)]
    opt._update_personal(X, cost, viol, *bests[0])
    opt._update_personal.loops(X, cost, viol, *bests[1])
    for a, b in zip(bests[0], bests[1], strict=True):
        np.testing.assert_array_equal(a, b)
    moved = np.any(bests[0][0] != P, axis=1)
    np.testing.assert_array_equal(moved, better(cost, viol, Pcost, Pviol))
    assert moved.any() and not moved.all()
    eps = rng.standard_normal(D)
    scale = np.linspace(0.1, 0.5, D)
    np.testing.assert_array_equal(opt._mutant(G, eps, scale, lo, hi),
                                  opt._mutant.loops(G, eps, scale, lo, hi))
    width = opt.box_widths(lo, hi)
    assert opt._diversity(P, width) == pytest.approx(opt._diversity.loops(P, width), rel=1e-14)


@pytest.mark.parametrize("kernel", [opt._quantum_move, opt._quantum_move.loops],
                         ids=["numpy", "loops"])
def test_attractor_selection_and_quantum_step(kernel: Callable) -> None:
    rng = np.random.default_rng(5)
    M, D = 6, 4
    lo, hi = box(D, 100.0)
    P = rng.uniform(-5.0, 5.0, (M, D))
    Pcost = np.array([5.0, 1.0, 3.0, 0.5, -9.0, 2.0])
    Pviol = np.array([0.0, 0.0, 0.0, 0.0, 1.0, 0.0])  # particle 4 is infeasible
    G = P[3].copy()  # the best: feasible, cost 0.5
    k = np.array([1, 0, 3, 4, 3, 2])
    # (31): P_k when it is better than P_i (Deb), else G.
    second = np.array([P[1], G, P[3], G, P[3], G])
    u = rng.random((M, D))
    zeta = np.where(u >= 0.5, 2.0 * u - 1.0, 2.0 * u)
    sign = np.where(u >= 0.5, 1.0, -1.0)
    attractor = zeta * P + (1.0 - zeta) * second  # (32)
    mbest = P.mean(axis=0)
    X0 = rng.uniform(-5.0, 5.0, (M, D))
    expo = rng.standard_exponential((M, D))
    for b in (0.0, 0.7):
        X = X0.copy()
        kernel(X, P, Pcost, Pviol, G, k, mbest, u, expo, b, lo, hi)
        # (25): X = p +- b |Mbest - X| ln(1/u'), ln(1/u') drawn as a standard exponential.
        expected = attractor + sign * b * np.abs(mbest - X0) * expo
        np.testing.assert_allclose(X, expected, rtol=0.0, atol=1e-12)


# --- known minima, both modes -----------------------------------------------------------------

MODES = ("py", "nb")
CENTRE4 = np.array([1.5, -2.0, 0.5, 3.0])


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", NAMES)
def test_shifted_sphere(mode: str, name: str) -> None:
    lo, hi = box(4, 5.0)
    for seed in (0, 1):
        x, cost, viol, *_ = run(mode, name, problem(SPHERE, CENTRE4), lo, hi, seed)
        assert viol == 0.0
        assert np.max(np.abs(x - CENTRE4)) < 1e-4  # the box is 10 wide
        assert cost < 1e-8


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", NAMES)
def test_rosenbrock(mode: str, name: str) -> None:
    lo, hi = box(2, 2.0)
    x, cost, *_ = run(mode, name, problem(ROSENBROCK, []), lo, hi, seed=5)
    assert np.max(np.abs(x - 1.0)) < 3e-3 and cost < 1e-6
    # 3-D, 8,000 evaluations: the valley is not solved to precision (QPSO's b 1 -> 0.5 stalls
    # it in 0.1-0.2 over most seeds), but every method gets far below the ~100s of a random point.
    lo, hi = box(3, 2.0)
    _, cost, *_ = run(mode, name, problem(ROSENBROCK, []), lo, hi, seed=5)
    assert cost < 0.5


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", NAMES)
def test_constrained_minimum_on_the_boundary(mode: str, name: str) -> None:
    # min x^2 + y^2 s.t. x + y >= 1: the unconstrained minimum (0, 0) is infeasible,
    # the constrained one is (0.5, 0.5) with cost 0.5.
    lo, hi = box(2, 2.0)
    for seed in (0, 1):
        x, cost, viol, *_ = run(mode, name, problem(HALFPLANE, [1.0]), lo, hi, seed)
        assert viol == 0.0
        np.testing.assert_allclose(x, [0.5, 0.5], atol=2e-2)
        assert 0.5 <= cost < 0.5 + 1e-3


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", NAMES)
def test_trace_monotone_from_infeasible_start(mode: str, name: str) -> None:
    # The feasible set x + y >= 3.5 is 0.8 % of the box [-2, 2]^2; with seed 3 every method
    # is still infeasible after its first iteration, so the trace covers both halves of the order.
    lo, hi = box(2, 2.0)
    res = run(mode, name, problem(HALFPLANE, [3.5]), lo, hi, seed=3, iterations=150)
    assert res[3].shape == (150,) and res[4].shape == (150,)
    assert res[4][0] > 0.0 and res[2] == 0.0  # the violation trace goes from > 0 to 0
    assert_trace_monotone(res)
    assert res[1] == pytest.approx(3.5**2 / 2.0, abs=0.2)  # optimum (1.75, 1.75), 6.125


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", NAMES)
def test_same_seed_same_run(mode: str, name: str) -> None:
    lo, hi = box(3, 5.0)
    params = problem(RASTRIGIN, [0.4, -1.2, 2.2])
    a = run(mode, name, params, lo, hi, seed=7, iterations=100)
    b = run(mode, name, params, lo, hi, seed=7, iterations=100)
    c = run(mode, name, params, lo, hi, seed=8, iterations=100)
    for u, v in zip(a, b, strict=True):
        np.testing.assert_array_equal(u, v)
    assert not np.array_equal(a[0], c[0])


@pytest.mark.parametrize("name", NAMES)
def test_python_and_compiled_give_the_same_run(name: str) -> None:
    # Not a contract, but the loop kernels do the numpy kernels' float operations in the same
    # order and numba replays numpy's random streams, so a seed gives one run in both modes.
    lo, hi = box(4, 5.0)
    for params in (problem(SPHERE, CENTRE4), problem(HALFPLANE, [1.0])):
        a = run("py", name, params, lo, hi, seed=4, iterations=200)
        b = run("nb", name, params, lo, hi, seed=4, iterations=200)
        for u, v in zip(a, b, strict=True):
            np.testing.assert_array_equal(u, v)


def test_as_result() -> None:
    lo, hi = box(2, 2.0)
    tup = run("py", "rqpso", problem(HALFPLANE, [1.0]), lo, hi, seed=0, iterations=20)
    res = as_result(tup)
    assert res.cost == tup[1] and res.violation == tup[2] and res.feasible
    np.testing.assert_array_equal(res.x, tup[0])
    assert res.trace_cost.shape == (20,)
    with pytest.raises(AttributeError):
        res.cost = 0.0  # type: ignore[misc]


# --- evaluation count, bounds, warm start -----------------------------------------------------


class Recorder:
    """A Python cost that keeps every batch it was asked to evaluate."""

    def __init__(self, params: tuple) -> None:
        self.params = params
        self.batches: list[np.ndarray] = []

    def __call__(self, X: np.ndarray, params: tuple) -> tuple[np.ndarray, np.ndarray]:
        assert params is self.params  # passed through unchanged
        self.batches.append(X.copy())
        return cost_py(X, params)


@pytest.mark.parametrize("name", NAMES)
def test_evaluation_count_and_bounds(name: str) -> None:
    # The sphere's centre (3, -3, 0.2) lies outside the box for two coordinates.
    lo, hi = box(3, 1.0)
    params = problem(SPHERE, [3.0, -3.0, 0.2])
    rec = Recorder(params)
    kwargs = {"d_low": 0.05} if name == "rqpso" else {}  # RQPSO: many divergent iterations
    x, *_ = PY[name](rec, params, lo, hi, np.random.default_rng(0), particles=9, iterations=60,
                     **kwargs)
    assert len(rec.batches) == 61 and all(b.shape == (9, 3) for b in rec.batches)
    allx = np.concatenate(rec.batches)
    assert np.all(allx >= lo) and np.all(allx <= hi)
    np.testing.assert_allclose(x, [1.0, -1.0, 0.2], atol=1e-3)


@pytest.mark.parametrize("name", NAMES)
def test_warm_start_python(name: str) -> None:
    lo, hi = box(5, 5.12)
    params = problem(RASTRIGIN, [0.5, -1.0, 1.5, 0.0, -2.0])
    init = np.array([0.45, -1.05, 1.5, 0.02, -2.0])  # in the global basin, cost ~ 1
    init_cost, init_viol = cost_py(init[None, :], params)
    rec = Recorder(params)
    res = PY[name](rec, params, lo, hi, np.random.default_rng(1), iterations=50, init=init)
    np.testing.assert_array_equal(rec.batches[0][0], init)
    assert not better(init_cost[0], init_viol[0], res[1], res[2])  # at least as good as init
    # Outside the box, init is clipped.
    rec = Recorder(params)
    PY[name](rec, params, lo, hi, np.random.default_rng(1), iterations=1, init=init + 10.0)
    np.testing.assert_array_equal(rec.batches[0][0], hi)


def test_warm_start_compiled() -> None:
    lo, hi = box(5, 5.12)
    params = problem(RASTRIGIN, [0.5, -1.0, 1.5, 0.0, -2.0])
    init = np.array([0.45, -1.05, 1.5, 0.02, -2.0])
    init_cost = cost_py(init[None, :], params)[0][0]
    res = run("nb", "rqpso", params, lo, hi, seed=1, iterations=1, init=init)
    assert res[1] <= init_cost
    cold = run("nb", "rqpso", params, lo, hi, seed=1, iterations=1)
    assert cold[1] > 3.0 * init_cost  # the warm start is what made the difference


@pytest.mark.parametrize(
    ("lo", "hi", "particles", "iterations", "init"),
    [
        (np.zeros(2), np.ones(3), 20, 10, None),
        (np.zeros(2), np.array([1.0, 0.0]), 20, 10, None),
        (np.zeros(2), np.array([1.0, np.inf]), 20, 10, None),
        (np.zeros(2), np.ones(2), 1, 10, None),
        (np.zeros(2), np.ones(2), 20, 0, None),
        (np.zeros(2), np.ones(2), 20, 10, np.zeros(3)),
    ],
)
def test_bad_configuration(lo: np.ndarray, hi: np.ndarray, particles: int, iterations: int,
                           init: np.ndarray | None) -> None:
    for fn in (pso, qpso, rqpso):
        with pytest.raises(ConfigError):
            fn(cost_py, problem(SPHERE, [0.0, 0.0]), lo, hi, np.random.default_rng(0),
               particles=particles, iterations=iterations, init=init)
    with pytest.raises(ConfigError, match="diversity_mode"):
        rqpso(cost_py, problem(SPHERE, [0.0, 0.0]), np.zeros(2), np.ones(2),
              np.random.default_rng(0), diversity_mode=2)


# --- RQPSO's diversity guidance ---------------------------------------------------------------


@pytest.mark.parametrize("mode", [DIVERSITY_X, DIVERSITY_P])
def test_divergence_mode_follows_diversity(mode: int) -> None:
    lo, hi = box(3, 2.0)
    params = problem(SPHERE, [0.3, -0.7, 1.1])
    d_low = 0.01
    rec = Recorder(params)
    _, cost, _, _, _, div, divergent = rqpso_diagnostics(
        rec, params, lo, hi, np.random.default_rng(0), 20, 200, d_low, 0.000012, mode)
    assert 10 < divergent.sum() < 200
    # Divergent exactly when the last measured diversity was below d_low.
    np.testing.assert_array_equal(divergent[1:], div[:-1] < d_low)
    assert not divergent[0]  # a uniform initial swarm is diverse
    S = [rec.batches[t + 1] for t in range(200)] if mode == DIVERSITY_X else None
    if S is not None:  # the recorded diversity is that of the evaluated positions
        np.testing.assert_allclose(div, [diversity(s, lo, hi) for s in S], rtol=1e-12)
    # Every divergent batch holds the mutated global best: a row within a few l |A| of the
    # best point evaluated so far.
    allx = np.concatenate(rec.batches)
    allc, allv = cost_py(allx, params)
    scale = 0.000012 * box_diagonal(lo, hi)
    for t in np.flatnonzero(divergent):
        seen = slice(0, 20 * (t + 1))
        best = allx[seen][best_index(allc[seen], allv[seen])]
        gap = np.min(np.linalg.norm(rec.batches[t + 1] - best, axis=1))
        assert gap < 6.0 * scale * math.sqrt(3.0)
    assert cost < 1e-6


def test_divergence_keeps_diversity_near_d_low() -> None:
    # Without guidance (d_low = 0) the swarm collapses onto one point; with it, diversity
    # stays of the order of d_low for the rest of the run. Compiled, to cover that path.
    lo, hi = box(3, 2.0)
    params = problem(SPHERE, [0.3, -0.7, 1.1])
    for seed in range(3):
        free = diagnostics_nb(params, lo, hi, np.random.default_rng(seed), 20, 400, 0.0, 0)
        held = diagnostics_nb(params, lo, hi, np.random.default_rng(seed), 20, 400, 0.01, 0)
        assert not free[6].any() and np.median(free[5][200:]) < 1e-6
        assert np.median(held[5][200:]) > 0.2 * 0.01
        assert held[6][200:].mean() > 0.2
        assert held[1] < 1e-6  # and it still converges
        np.testing.assert_array_equal(held[6][1:], held[5][:-1] < 0.01)


def test_rqpso_against_pso_on_rastrigin(capsys: pytest.CaptureFixture[str]) -> None:
    # 10-D shifted Rastrigin, 10 seeds each, compiled. Reported, not ranked: at 20 x 400 the
    # order is not robust (over seeds 100-149 the medians were PSO 9.9, QPSO 5.2, RQPSO 15.0;
    # at 2,000 iterations RQPSO 3.0 beat PSO 9.9 on 98 % of seeds). Asserted: every method
    # ends far below the best of the same budget of uniform random points.
    D = 10
    lo, hi = box(D, 5.12)
    params = problem(RASTRIGIN, np.linspace(-1.3, 1.7, D) * 0.7)
    finals = {name: [run("nb", name, params, lo, hi, seed)[1] for seed in range(10)]
              for name in NAMES}
    rand = np.random.default_rng(0).uniform(lo, hi, (8000, D))
    random_best = cost_py(rand, params)[0].min()
    with capsys.disabled():
        print("\nRastrigin 10-D, 20 x 400, 10 seeds: median final cost "
              + ", ".join(f"{n} {np.median(v):.2f}" for n, v in finals.items())
              + f"; best of 8000 random points {random_best:.1f}")
    for name in NAMES:
        assert np.median(finals[name]) < 0.3 * random_best


def test_compiled_callers_are_cacheable() -> None:
    # numba refuses cache=True for machine code that embeds a function object's address, as
    # passing an njit function between compiled functions does (numba issue #2956).
    lo, hi = box(4, 5.0)
    run("nb", "rqpso", problem(SPHERE, CENTRE4), lo, hi, seed=0, iterations=2)
    assert run_nb.overloads
    for cres in run_nb.overloads.values():
        assert not cres.library.has_dynamic_globals
