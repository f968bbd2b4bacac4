"""formation_core.threats (7)-(12) and formation_core.constraints (13)-(14), MODEL.md §4.

Every formula on scalars, on numpy arrays, and compiled by numba (register_jitable).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest

from formation_core.constraints import (
    COMM_ALL_PAIRS,
    COMM_CONNECTED,
    COMM_MODES,
    collision_violation,
    comm_violation,
    components,
)
from formation_core.jitable import register_pending
from formation_core.threats import (
    adr_violation,
    cos_between,
    ewr_effective_radius,
    ewr_violation,
    nfz_escape_violation,
    nfz_violation,
)

HALF_BEAM = math.radians(5.0)  # beta = 10 deg (paper's ADR)


def f(x: object) -> float:
    return float(x)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- EWR (7), (10)


@pytest.mark.parametrize(
    "r_max, r_jam, d_jammer, expected",
    [
        (20000.0, 1500.0, 12000.0, 10500.0),  # min(20000, max(0, 12000 - 1500)) = 10500
        (20000.0, 1500.0, 25000.0, 20000.0),  # min(20000, 23500) = 20000: no gain far out
        (20000.0, 1500.0, 21500.0, 20000.0),  # min(20000, 20000)
        (20000.0, 1500.0, 1000.0, 0.0),  # max(0, -500) = 0: jammer on top of the radar
        (20000.0, 1500.0, 1500.0, 0.0),
        (20000.0, 0.0, 7000.0, 7000.0),
    ],
)
def test_ewr_effective_radius(r_max: float, r_jam: float, d_jammer: float,
                              expected: float) -> None:
    assert f(ewr_effective_radius(r_max, r_jam, d_jammer)) == pytest.approx(expected)


def test_ewr_effective_radius_arrays() -> None:
    d = np.array([12000.0, 25000.0, 1000.0])
    out = ewr_effective_radius(20000.0, 1500.0, d)
    assert isinstance(out, np.ndarray)
    assert np.allclose(out, [10500.0, 20000.0, 0.0])


@pytest.mark.parametrize(
    "d, r_eff, margin, expected",
    [
        (9000.0, 10500.0, 0.0, 1500.0),  # 10500 - 9000 inside the disc
        (11000.0, 10500.0, 0.0, 0.0),  # outside
        (10500.0, 10500.0, 0.0, 0.0),  # on the edge: detected only while d < R_eff
        (10500.0, 10500.0, 60.0, 60.0),  # tightened by the margin
        (10000.0, 10500.0, 60.0, 560.0),  # 10500 + 60 - 10000
        (0.0, 0.0, 0.0, 0.0),  # R_eff = 0: nobody detected
    ],
)
def test_ewr_violation(d: float, r_eff: float, margin: float, expected: float) -> None:
    assert f(ewr_violation(d, r_eff, margin)) == pytest.approx(expected)


def test_ewr_violation_arrays() -> None:
    out = ewr_violation(np.array([9000.0, 11000.0]), np.array([10500.0, 10500.0]), 0.0)
    assert np.allclose(out, [1500.0, 0.0])


# --------------------------------------------------------------------------- ADR (8), (11)

R_MAX, R_ADR, RHO_J = 12000.0, 500.0, 8000.0


def adr(rho_i: float, angle_deg: float, jammed: bool, margin: float = 0.0) -> float:
    cs = math.cos(math.radians(angle_deg))
    return f(adr_violation(rho_i, RHO_J, cs, R_MAX, R_ADR, HALF_BEAM, margin, jammed))


def test_adr_no_jammer() -> None:
    assert adr(13000.0, 0.0, False) == 0.0  # outside R_max
    assert adr(12000.0, 0.0, False) == 0.0  # on the edge: detected only while rho < R_max
    assert adr(11000.0, 0.0, False) == pytest.approx(1000.0)  # 12000 - 11000
    assert adr(11000.0, 0.0, False, margin=60.0) == pytest.approx(1060.0)
    # without a jammer, hiding "behind" position does not help
    assert adr(9000.0, 0.0, False) == pytest.approx(3000.0)


def test_adr_jammed_outside_range_is_safe() -> None:
    for angle in (0.0, 30.0, 180.0):
        assert adr(13000.0, angle, True) == 0.0


def test_adr_jammed_in_the_strobe_is_safe() -> None:
    # 9000 - 8000 - 500 = 500 > 0 behind the jammer, and 2 deg < beta/2 = 5 deg off its bearing
    assert adr(9000.0, 2.0, True) == 0.0
    assert adr(9000.0, 0.0, True) == 0.0
    # the beam edge is inside: cos(angle) >= cos(beta/2)
    assert adr(9000.0, 5.0 - 1e-9, True) == 0.0


def test_adr_jammed_not_far_enough_behind() -> None:
    # 8300 - 8000 - 500 = -200: 200 m short of the strobe; outside-range deficit 3700
    # -> violation min(3700, 200 + 0) = 200
    assert adr(8300.0, 0.0, True) == pytest.approx(200.0)
    # in front of the jammer: 8000 + 500 - 5000 = 3500 < 12000 - 5000 = 7000 -> 3500
    assert adr(5000.0, 0.0, True) == pytest.approx(3500.0)


def test_adr_jammed_outside_the_beam() -> None:
    # far enough behind (500 m) but 10 deg off: lateral deficit 9000 * (10 - 5) deg
    # = 9000 * 0.0872665 = 785.398; outside deficit 3000 -> 785.398
    v = adr(9000.0, 10.0, True)
    assert v > 0.0
    assert v == pytest.approx(9000.0 * math.radians(5.0))
    # on the far side of the radar: min(outside 12000 - 11000 = 1000, strobe 11000 * 175 deg)
    assert adr(11000.0, 180.0, True) == pytest.approx(1000.0)


def test_adr_jammed_exactly_r_adr_behind_is_detected() -> None:
    # 8500 - 8000 - 500 = 0, not > 0: not in the strobe; inside R_max (12000) -> detected
    assert adr(8500.0, 0.0, True) > 0.0


def test_adr_margin_tightens() -> None:
    # margin 60: 9000 vs 8000 + 500 + 60 = 8560 -> range part 0; lateral: angle 2 deg <
    # 5 deg - 60/9000 rad = 5 deg - 0.382 deg -> 0
    assert adr(9000.0, 2.0, True, margin=60.0) == 0.0
    # 8520 < 8560: 40 m short
    assert adr(8520.0, 0.0, True, margin=60.0) == pytest.approx(40.0)


def test_adr_arrays() -> None:
    rho_i = np.array([13000.0, 9000.0, 8300.0, 9000.0, 11000.0])
    ang = np.radians([0.0, 2.0, 0.0, 10.0, 0.0])
    out = adr_violation(rho_i, RHO_J, np.cos(ang), R_MAX, R_ADR, HALF_BEAM, 0.0, True)
    assert isinstance(out, np.ndarray) and out.shape == (5,)
    expect = [adr(r, math.degrees(a), True) for r, a in zip(rho_i, ang, strict=True)]
    assert np.allclose(out, expect)
    assert np.allclose(out, [0.0, 0.0, 200.0, 9000.0 * HALF_BEAM, 0.0])
    free = adr_violation(rho_i, RHO_J, np.cos(ang), R_MAX, R_ADR, HALF_BEAM, 0.0, False)
    assert np.allclose(free, np.maximum(0.0, 12000.0 - rho_i))


def test_cos_between() -> None:
    assert cos_between(1.0, 0.0, 0.0, 1.0) == pytest.approx(0.0)
    assert cos_between(1.0, 1.0, 2.0, 2.0) == pytest.approx(1.0)
    assert cos_between(1.0, 0.0, -3.0, 0.0) == pytest.approx(-1.0)
    assert cos_between(3.0, 4.0, 4.0, 3.0) == pytest.approx(24.0 / 25.0)
    assert cos_between(0.0, 0.0, 1.0, 0.0) == 1.0


# --------------------------------------------------------------------------- NFZ (9), (12)


@pytest.mark.parametrize(
    "d, radius, margin, expected",
    [
        (3000.0, 4242.64, 0.0, 1242.64),  # paper zone 1: 4242.64 - 3000 inside
        (5000.0, 4242.64, 0.0, 0.0),
        (4242.64, 4242.64, 0.0, 0.0),  # inside only while d < radius
        (4242.64, 4242.64, 60.0, 60.0),
        (0.0, 100.0, 10.0, 110.0),  # at the centre: radius + margin
    ],
)
def test_nfz_violation(d: float, radius: float, margin: float, expected: float) -> None:
    assert f(nfz_violation(d, radius, margin)) == pytest.approx(expected)


def test_nfz_violation_arrays() -> None:
    out = nfz_violation(np.array([[3000.0, 5000.0], [0.0, 4000.0]]), 4242.64, 0.0)
    assert out.shape == (2, 2)
    assert np.allclose(out, [[1242.64, 0.0], [4242.64, 242.64]])


# --------------------------------------------------------------------------- pairs (13), (14)


@pytest.mark.parametrize(
    "d, margin, expected",
    [(400.0, 0.0, 100.0), (600.0, 0.0, 0.0), (500.0, 0.0, 0.0), (500.0, 60.0, 60.0),
     (0.0, 0.0, 500.0)],
)
def test_collision_violation(d: float, margin: float, expected: float) -> None:
    # d_safe = 500 m (paper): 500 + margin - d when short, 0 when d >= d_safe + margin
    assert f(collision_violation(d, 500.0, margin)) == pytest.approx(expected)


@pytest.mark.parametrize(
    "d, margin, expected",
    [(2100.0, 0.0, 100.0), (2000.0, 0.0, 0.0), (1900.0, 0.0, 0.0), (1980.0, 60.0, 40.0),
     (1940.0, 60.0, 0.0)],
)
def test_comm_violation(d: float, margin: float, expected: float) -> None:
    # d_com = 2000 m: d - (2000 - margin) when beyond; 1980 - 1940 = 40
    assert f(comm_violation(d, 2000.0, margin)) == pytest.approx(expected)


def test_pair_constraints_arrays() -> None:
    d = np.array([400.0, 1000.0, 2500.0])
    assert np.allclose(collision_violation(d, 500.0, 0.0), [100.0, 0.0, 0.0])
    assert np.allclose(comm_violation(d, 2000.0, 0.0), [0.0, 0.0, 500.0])


def test_comm_modes() -> None:
    assert COMM_MODES == {"all_pairs": COMM_ALL_PAIRS, "connected": COMM_CONNECTED}
    assert COMM_ALL_PAIRS != COMM_CONNECTED


def test_components() -> None:
    t, fl = True, False
    # edges 0-3, 1-4; node 2 isolated -> labels by lowest node: {0,3} 0, {1,4} 1, {2} 2
    adj = np.eye(5, dtype=bool)
    for a, b in ((0, 3), (1, 4)):
        adj[a, b] = adj[b, a] = t
    assert components(adj).tolist() == [0, 1, 2, 0, 1]
    # a chain 0-1-2 is one component
    chain = np.array([[t, t, fl], [t, t, t], [fl, t, t]])
    assert components(chain).tolist() == [0, 0, 0]
    # transitive: 0-2, 2-1 -> one component even though 0-1 is not a link
    tri = np.array([[t, fl, t], [fl, t, t], [t, t, t]])
    assert components(tri).tolist() == [0, 0, 0]
    assert components(np.zeros((0, 0), dtype=bool)).tolist() == []


# --------------------------------------------------------------------------- compiled

register_pending()  # the formulas were noted without numba (formation_core.jitable)


@numba.njit(cache=False)
def _compiled_all(d, reff, rho_i, rho_j, cs, jammed):  # type: ignore[no-untyped-def]
    return (
        ewr_effective_radius(20000.0, 1500.0, d),
        ewr_violation(d, reff, 0.0),
        adr_violation(rho_i, rho_j, cs, 12000.0, 500.0, HALF_BEAM, 0.0, jammed),
        nfz_violation(d, 4242.64, 0.0),
        collision_violation(d, 500.0, 0.0),
        comm_violation(d, 2000.0, 0.0),
    )


def test_compiled_scalars_match_numpy() -> None:
    cases = [(12000.0, 10500.0, 9000.0, 8000.0, math.cos(0.2), True),
             (3000.0, 10500.0, 8300.0, 8000.0, 1.0, True),
             (450.0, 0.0, 11000.0, 8000.0, 1.0, False)]
    for d, reff, rho_i, rho_j, cs, jammed in cases:
        got = _compiled_all(d, reff, rho_i, rho_j, cs, jammed)
        want = (
            ewr_effective_radius(20000.0, 1500.0, d),
            ewr_violation(d, reff, 0.0),
            adr_violation(rho_i, rho_j, cs, 12000.0, 500.0, HALF_BEAM, 0.0, jammed),
            nfz_violation(d, 4242.64, 0.0),
            collision_violation(d, 500.0, 0.0),
            comm_violation(d, 2000.0, 0.0),
        )
        assert [float(x) for x in got] == pytest.approx([float(x) for x in want], rel=1e-12)


# --------------------------------------------------------------------------- the way out


def _paper_vehicle() -> np.ndarray:
    from formation_core.vehicle import VehicleParams

    return VehicleParams(dt_s=1.0, v_min_mps=100.0, v_max_mps=200.0, dv_max_mps2=20.0,
                         dheading_max_rps=math.radians(5.0), alpha_v=2.0, alpha_heading=2.0,
                         heading_min_rad=math.radians(80.0),
                         heading_max_rad=math.radians(110.0)).as_array()


def _flown_out(x: tuple[float, ...], heading: float, p: np.ndarray, zone: tuple[float, ...],
               steps: int = 4000) -> float:
    """Brute force: the model commanded to `heading` at v_min for `steps` steps of 0.1 s
    (the same turn, then the straight line, sampled every 10-20 m); metres inside."""
    from formation_core.vehicle import discrete_step

    fine = p.copy()
    fine[0] = 0.1  # dt
    fine[3] *= 0.1  # dv per step
    fine[4] *= 0.1  # dchi per step
    fine[5] *= 10.0  # lags in steps
    fine[6] *= 10.0
    n, e, v, chi = x
    worst = 0.0
    for _ in range(steps):
        worst = max(worst, float(nfz_violation(math.hypot(n - zone[0], e - zone[1]),
                                               zone[2], 0.0)))
        n, e, v, chi = discrete_step(n, e, v, chi, p[1], heading, fine)
    return worst


def test_the_way_out_is_the_best_of_the_bounds_and_the_course() -> None:
    p = _paper_vehicle()
    east = math.radians(90.0)
    # a zone 3 km to the north-east: holding the course east clears it (it passes 3 km off)
    zone = np.array([[3000.0, 6000.0, 2000.0]])
    assert nfz_escape_violation(0.0, 0.0, 150.0, east, zone, 0.0, p) == 0.0
    # a zone ahead wider than the bounds' spread: 80, 90 and 110 deg all run into it (the
    # 110 deg line passes 8 km x sin 20 deg = 2.74 km from its centre, 3 km off)
    wall = np.array([[0.0, 8000.0, 3000.0]])
    got = nfz_escape_violation(0.0, 0.0, 150.0, east, wall, 0.0, p)
    assert got > 260.0
    # without heading bounds a vehicle may turn round: never cornered
    free = p.copy()
    free[7] = free[8] = math.nan
    assert nfz_escape_violation(0.0, 0.0, 150.0, east, wall, 0.0, free) == 0.0


def test_a_vehicle_heading_into_a_zone_at_its_bound_is_cornered_as_flown() -> None:
    """At the 80 deg bound, 200 m/s, a zone ahead: the way out is the turn to 110 deg; the
    violation is what the model itself flies into (brute force, 0.1 s steps), within the
    coarser turn of the 1 s steps. 12 km off the zone is passed, 8 km off it is not."""
    p = _paper_vehicle()
    x = (0.0, 0.0, 200.0, math.radians(80.0))
    for zone, cornered in (((0.0, 8000.0, 3000.0), True), ((0.0, 12000.0, 3000.0), False)):
        got = float(nfz_escape_violation(*x, np.array([zone]), 0.0, p))
        flown = min(_flown_out(x, h, p, zone) for h in (p[7], p[8], x[3]))
        assert (got > 0.0) == cornered, (zone, got, flown)
        assert got == pytest.approx(flown, abs=60.0), (zone, got, flown)


def test_the_way_out_compiled_matches_numpy() -> None:
    p = _paper_vehicle()
    zones = np.array([[3200.0, 9000.0, 2500.0], [-4000.0, 7000.0, 1500.0]])
    rng = np.random.default_rng(5)
    n, e = rng.uniform(-3000, 3000, 40), rng.uniform(-2000, 2000, 40)
    v, chi = rng.uniform(100, 200, 40), np.radians(rng.uniform(80, 110, 40))
    arrays = nfz_escape_violation(n, e, v, chi, zones, 60.0, p)
    assert (arrays > 0).any() and (arrays == 0).any()
    scalars = [_compiled_escape(n[k], e[k], v[k], chi[k], zones, 60.0, p) for k in range(40)]
    np.testing.assert_allclose(scalars, arrays, rtol=1e-9, atol=1e-6)


@numba.njit(cache=False)
def _compiled_escape(n, e, v, chi, zones, margin, p):  # type: ignore[no-untyped-def]
    return nfz_escape_violation(n, e, v, chi, zones, margin, p)
