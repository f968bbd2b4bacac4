"""formation_core.vehicle: the discrete model (1)-(3) and the continuous plant (MODEL.md §2)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from formation_core.geometry import wrap_pi
from formation_core.scenario import Limits
from formation_core.vehicle import (
    EAST,
    HEADING,
    NORTH,
    SPEED,
    VehicleParams,
    discrete_step,
    plant_advance,
    plant_step,
    predict,
    turn_rate_rps,
    wrap,
)

D5 = math.radians(5.0)  # 0.0872665 rad


def params(dt_s: float = 1.0, bounds_deg: tuple[float, float] | None = None) -> VehicleParams:
    lo, hi = (math.nan, math.nan) if bounds_deg is None else map(math.radians, bounds_deg)
    return VehicleParams(dt_s=dt_s, v_min_mps=100.0, v_max_mps=200.0, dv_max_mps2=20.0,
                         dheading_max_rps=D5, alpha_v=2.0, alpha_heading=2.0,
                         heading_min_rad=lo, heading_max_rad=hi)


def step(n: float, e: float, v: float, chi: float, vc: float, cc: float,
         p: VehicleParams) -> tuple[float, float, float, float]:
    out = discrete_step(n, e, v, chi, vc, cc, p.as_array())
    return tuple(float(x) for x in out)  # type: ignore[return-value]


# --------------------------------------------------------------------------- params


def test_from_limits() -> None:
    lim = Limits(v_min_mps=100.0, v_max_mps=200.0, dv_max_mps2=20.0, dheading_max_dps=5.0,
                 alpha_v=2.0, alpha_heading=3.0, heading_min_deg=80.0, heading_max_deg=110.0)
    p = VehicleParams.from_limits(lim, 0.5)
    assert p.dt_s == 0.5
    assert (p.v_min_mps, p.v_max_mps, p.dv_max_mps2) == (100.0, 200.0, 20.0)
    assert p.dheading_max_rps == pytest.approx(0.08726646)  # 5 deg/s in rad/s
    assert (p.alpha_v, p.alpha_heading) == (2.0, 3.0)
    assert p.heading_min_rad == pytest.approx(1.3962634)  # 80 deg
    assert p.heading_max_rad == pytest.approx(1.9198622)  # 110 deg
    free = VehicleParams.from_limits(Limits(100.0, 200.0, 20.0, 5.0, 2.0, 2.0), 1.0)
    assert math.isnan(free.heading_min_rad) and math.isnan(free.heading_max_rad)
    # packed per-step limits: dv_max * tau = 10 m/s, dchi_max * tau = 2.5 deg
    a = p.as_array()
    assert a[3] == pytest.approx(10.0) and a[4] == pytest.approx(math.radians(2.5))


def test_wrap_convention() -> None:
    # the numba-compatible wrap used by the model: (-pi, pi], like geometry.wrap_pi
    assert float(wrap(math.pi)) == pytest.approx(math.pi)
    assert float(wrap(-math.pi)) == pytest.approx(math.pi)
    assert float(wrap(math.radians(-340.0))) == pytest.approx(math.radians(20.0))
    a = np.linspace(-10.0, 10.0, 101)
    assert np.allclose(wrap(a), wrap_pi(a))


def test_turn_rate_across_north() -> None:
    # 359 deg -> 1 deg in 0.5 s: +2 deg / 0.5 s = +4 deg/s (not -716 deg/s)
    r = turn_rate_rps(math.radians(359.0), math.radians(1.0), 0.5)
    assert r == pytest.approx(math.radians(4.0))


# --------------------------------------------------------------------------- discrete model


def test_discrete_step_hand_computed() -> None:
    # north=0, east=0, v=150, chi=0.1, v_cmd=160, chi_cmd=0.5, tau=1, alpha=2, dv_max=20,
    # dchi_max=5 deg/s:
    #   north = 150 cos(0.1) * 1 = 150 * 0.99500417 = 149.250625
    #   east  = 150 sin(0.1) * 1 = 150 * 0.09983342 = 14.975012
    #   v     = 150 + sat_20((160 - 150) / 2 = 5) = 155
    #   chi   = 0.1 + sat_0.0872665((0.5 - 0.1) / 2 = 0.2) = 0.1 + 0.0872665 = 0.1872665
    n, e, v, chi = step(0.0, 0.0, 150.0, 0.1, 160.0, 0.5, params())
    assert n == pytest.approx(150.0 * math.cos(0.1)) and n == pytest.approx(149.250625)
    assert e == pytest.approx(150.0 * math.sin(0.1)) and e == pytest.approx(14.975012)
    assert v == pytest.approx(155.0)
    assert chi == pytest.approx(0.1 + D5) and chi == pytest.approx(0.1872665)


def test_discrete_step_unsaturated_and_dt() -> None:
    # tau = 0.5: v=150 chi=90deg, v_cmd=146, chi_cmd=92deg:
    #   north = 1000 + 150 cos(90deg) 0.5 = 1000; east = 2000 + 150 * 0.5 = 2075
    #   v = 150 + (146 - 150)/2 = 148 (|-2| < dv_max tau = 10)
    #   chi = 90 + (2/2) = 91 deg (1 < dchi_max tau = 2.5 deg)
    n, e, v, chi = step(1000.0, 2000.0, 150.0, math.radians(90.0), 146.0, math.radians(92.0),
                        params(0.5))
    assert (n, e) == pytest.approx((1000.0, 2075.0))
    assert v == pytest.approx(148.0)
    assert chi == pytest.approx(math.radians(91.0))


def test_discrete_step_rate_limits_scale_with_tau() -> None:
    # tau = 0.5: (200 - 120)/2 = 40 > dv_max tau = 10 -> +10; heading (60 deg)/2 = 30 deg
    # > 2.5 deg -> +2.5 deg; decreasing: (100 - 150)/2 = -25 -> -10
    _, _, v, chi = step(0.0, 0.0, 120.0, 0.0, 200.0, math.radians(60.0), params(0.5))
    assert v == pytest.approx(130.0) and chi == pytest.approx(math.radians(2.5))
    _, _, v, chi = step(0.0, 0.0, 150.0, 0.0, 100.0, math.radians(-60.0), params(0.5))
    assert v == pytest.approx(140.0) and chi == pytest.approx(math.radians(-2.5))


def test_discrete_heading_command_across_north() -> None:
    # chi = 350 deg, chi_cmd = 10 deg: wrap(10 - 350) = +20 deg; /2 = 10; sat 5 -> 355 deg
    # (turns +, through north; not -340 deg the long way)
    _, _, _, chi = step(0.0, 0.0, 150.0, math.radians(350.0), 150.0, math.radians(10.0),
                        params())
    assert chi == pytest.approx(math.radians(355.0))
    # and the other way: chi = 10, cmd = 350 -> -20; /2 = -10; sat -5 -> 5 deg
    _, _, _, chi = step(0.0, 0.0, 150.0, math.radians(10.0), 150.0, math.radians(350.0),
                        params())
    assert chi == pytest.approx(math.radians(5.0))
    # small error across north, unsaturated: chi = 359, cmd = 1 -> +2/2 = +1 -> 360 deg
    _, _, _, chi = step(0.0, 0.0, 150.0, math.radians(359.0), 150.0, math.radians(1.0),
                        params())
    assert chi == pytest.approx(math.radians(360.0))


def test_discrete_heading_bounds_clamp() -> None:
    p = params(bounds_deg=(80.0, 110.0))
    # 108 + sat(22/2 = 11 -> 5) = 113 -> clamped to 110
    _, _, _, chi = step(0.0, 0.0, 150.0, math.radians(108.0), 150.0, math.radians(130.0), p)
    assert chi == pytest.approx(math.radians(110.0))
    # 82 + sat(-22/2 -> -5) = 77 -> clamped to 80
    _, _, _, chi = step(0.0, 0.0, 150.0, math.radians(82.0), 150.0, math.radians(60.0), p)
    assert chi == pytest.approx(math.radians(80.0))
    # inside the bounds: 95 + 2/2 = 96 untouched
    _, _, _, chi = step(0.0, 0.0, 150.0, math.radians(95.0), 150.0, math.radians(97.0), p)
    assert chi == pytest.approx(math.radians(96.0))
    # the same heading one turn up (108 + 360 deg): clamped in its own branch, 110 + 360
    _, _, _, chi = step(0.0, 0.0, 150.0, math.radians(468.0), 150.0, math.radians(130.0), p)
    assert chi == pytest.approx(math.radians(470.0))


def test_discrete_heading_bounds_straddling_north() -> None:
    p = params(bounds_deg=(-20.0, 20.0))
    # 355 deg = -5 deg is inside; cmd 30: +35/2 = 17.5 -> 5: 360 deg = 0, inside
    _, _, _, chi = step(0.0, 0.0, 150.0, math.radians(355.0), 150.0, math.radians(30.0), p)
    assert chi == pytest.approx(math.radians(360.0))
    # 18 deg, cmd 40: +5 = 23 -> 20
    _, _, _, chi = step(0.0, 0.0, 150.0, math.radians(18.0), 150.0, math.radians(40.0), p)
    assert chi == pytest.approx(math.radians(20.0))


def test_discrete_speed_range_clamp() -> None:
    # 195 + sat((260 - 195)/2 = 32.5 -> 20) = 215 -> 200
    _, _, v, _ = step(0.0, 0.0, 195.0, 0.0, 260.0, 0.0, params())
    assert v == pytest.approx(200.0)
    # 105 + sat((0 - 105)/2 = -52.5 -> -20) = 85 -> 100
    _, _, v, _ = step(0.0, 0.0, 105.0, 0.0, 0.0, 0.0, params())
    assert v == pytest.approx(100.0)


def test_discrete_step_on_arrays() -> None:
    p = params()
    v = np.array([150.0, 195.0, 105.0])
    chi = np.array([0.1, math.radians(350.0), 0.0])
    vc = np.array([160.0, 260.0, 0.0])
    cc = np.array([0.5, math.radians(10.0), 0.0])
    n, e, v2, c2 = discrete_step(np.zeros(3), np.zeros(3), v, chi, vc, cc, p.as_array())
    assert np.allclose(v2, [155.0, 200.0, 100.0])
    assert np.allclose(c2, [0.1 + D5, math.radians(355.0), 0.0])
    assert np.allclose(n, v * np.cos(chi)) and np.allclose(e, v * np.sin(chi))


# --------------------------------------------------------------------------- predict


def test_predict_equals_repeated_steps() -> None:
    p = params(bounds_deg=(80.0, 110.0))
    x0 = np.array([100.0, -50.0, 150.0, math.radians(95.0)])
    vc = np.array([160.0, 180.0, 120.0, 100.0, 200.0])
    cc = np.radians([120.0, 100.0, 70.0, 85.0, 95.0])
    out = predict(x0, vc, cc, p)
    assert out.shape == (5, 4)
    s = tuple(x0)
    for k in range(5):
        s = step(*s, vc[k], cc[k], p)
        assert out[k] == pytest.approx(np.array(s), abs=1e-9)


def test_predict_broadcasts_over_particles() -> None:
    p = params()
    rng = np.random.default_rng(1)
    M, N = 7, 6
    x0 = np.array([0.0, 0.0, 150.0, 0.2])
    vc = rng.uniform(80.0, 220.0, (M, N))
    cc = rng.uniform(-1.0, 1.5, (M, N))
    out = predict(x0, vc, cc, p)
    assert out.shape == (M, N, 4)
    for m in range(M):
        assert np.allclose(out[m], predict(x0, vc[m], cc[m], p))
    # per-particle initial states too
    x0s = np.tile(x0, (M, 1))
    x0s[:, SPEED] = np.linspace(100.0, 200.0, M)
    out2 = predict(x0s, vc, cc, p)
    for m in range(M):
        assert np.allclose(out2[m], predict(x0s[m], vc[m], cc[m], p))


# --------------------------------------------------------------------------- plant


def advance(x0: list[float], cmd: list[float], p: VehicleParams, t: float) -> np.ndarray:
    return plant_advance(np.array(x0), np.array(cmd), p, t, 0.05)


def test_plant_speed_step_first_order_lag() -> None:
    # v0 = 150, cmd 160, T_v = alpha_v tau = 2 s; initial rate 10/2 = 5 < 20 m/s^2 (no rate
    # limit): v(t) = 160 - 10 exp(-t / 2); v(2) = 160 - 10/e = 156.321206
    p = params()
    for t, expect in ((1.0, 160 - 10 * math.exp(-0.5)), (2.0, 156.321206),
                      (6.0, 160 - 10 * math.exp(-3.0))):
        x = advance([0.0, 0.0, 150.0, 0.0], [160.0, 0.0], p, t)
        assert x[SPEED] == pytest.approx(expect, abs=1e-6)


def test_plant_time_constant_uses_tau() -> None:
    # tau = 0.5: T_v = 2 * 0.5 = 1 s: v(1) = 160 - 10/e = 156.321206
    x = advance([0.0, 0.0, 150.0, 0.0], [160.0, 0.0], params(0.5), 1.0)
    assert x[SPEED] == pytest.approx(156.321206, abs=1e-6)


def test_plant_speed_rate_limit() -> None:
    # v0 = 100, cmd 200, T = 2 s: (200 - 100)/2 = 50 > 20 m/s^2 -> ramps at 20 m/s^2 until
    # (200 - v)/2 = 20, i.e. v = 160 at t = 3 s; then v = 200 - 40 exp(-(t - 3)/2):
    #   v(1) = 120, v(2) = 140, v(5) = 200 - 40/e = 185.2848
    p = params()
    assert advance([0.0, 0.0, 100.0, 0.0], [200.0, 0.0], p, 1.0)[SPEED] == pytest.approx(120.0)
    assert advance([0.0, 0.0, 100.0, 0.0], [200.0, 0.0], p, 2.0)[SPEED] == pytest.approx(140.0)
    v5 = advance([0.0, 0.0, 100.0, 0.0], [200.0, 0.0], p, 5.0)[SPEED]
    assert v5 == pytest.approx(200.0 - 40.0 / math.e, abs=0.05)
    # never faster than dv_max on any physics step
    x = np.array([0.0, 0.0, 100.0, 0.0])
    for _ in range(100):
        x2 = plant_step(x, np.array([200.0, 0.0]), p, 0.05)
        assert x2[SPEED] - x[SPEED] <= 20.0 * 0.05 + 1e-12
        x = x2


def test_plant_heading_lag_and_rate_limit() -> None:
    p = params()
    # small step: 0.1 rad, T = 2 s, initial rate 0.05 < 0.0873 rad/s:
    # chi(2) = 0.1 (1 - 1/e) = 0.0632121
    x = advance([0.0, 0.0, 150.0, 0.0], [150.0, 0.1], p, 2.0)
    assert x[HEADING] == pytest.approx(0.1 * (1 - math.exp(-1.0)), abs=1e-7)
    # large step 0.5 rad: initial rate 0.25 > 0.0873 -> 5 deg/s ramp: chi(2) = 10 deg
    x = advance([0.0, 0.0, 150.0, 0.0], [150.0, 0.5], p, 2.0)
    assert x[HEADING] == pytest.approx(math.radians(10.0), abs=1e-9)
    # converges to the command
    x = advance([0.0, 0.0, 150.0, 0.0], [150.0, 0.5], p, 40.0)
    assert x[HEADING] == pytest.approx(0.5, abs=1e-4)


def test_plant_heading_across_north() -> None:
    # 350 deg -> cmd 10 deg: +20 deg through north at 5 deg/s (error 20/2 = 10 > 5 deg/s)
    # chi(1) = 355 deg, chi(2) = 360 deg; never decreasing
    p = params()
    x = advance([0.0, 0.0, 150.0, math.radians(350.0)], [150.0, math.radians(10.0)], p, 1.0)
    assert x[HEADING] == pytest.approx(math.radians(355.0), abs=1e-9)
    x = advance([0.0, 0.0, 150.0, math.radians(350.0)], [150.0, math.radians(10.0)], p, 2.0)
    assert math.cos(x[HEADING]) == pytest.approx(1.0, abs=1e-9)
    x = advance([0.0, 0.0, 150.0, math.radians(350.0)], [150.0, math.radians(10.0)], p, 40.0)
    assert wrap_pi(x[HEADING] - math.radians(10.0)) == pytest.approx(0.0, abs=1e-4)
    # the turn is positive all the way (heading never decreases): the short way round
    x = np.array([0.0, 0.0, 150.0, math.radians(350.0)])
    for _ in range(200):
        x2 = plant_step(x, np.array([150.0, math.radians(10.0)]), p, 0.05)
        assert x2[HEADING] >= x[HEADING]
        x = x2
    assert x[EAST] > 0


def test_plant_straight_line_position() -> None:
    # command = state: 10 s at 150 m/s heading 0.3 rad -> 1500 (cos 0.3, sin 0.3)
    x = advance([10.0, 20.0, 150.0, 0.3], [150.0, 0.3], params(), 10.0)
    assert x[NORTH] == pytest.approx(10.0 + 1500.0 * math.cos(0.3), abs=1e-6)
    assert x[EAST] == pytest.approx(20.0 + 1500.0 * math.sin(0.3), abs=1e-6)
    assert x[SPEED] == pytest.approx(150.0) and x[HEADING] == pytest.approx(0.3)


def test_plant_turn_position_close_to_arc() -> None:
    # 5 deg/s turn at 150 m/s: circle radius 150 / 0.0872665 = 1718.87 m. Start heading 0 at
    # the origin, command far to the right so the rate limit holds: after 18 s (90 deg)
    # the vehicle sits at (R, R) in (north, east). The lag's start-up is avoided by
    # integrating with cmd = chi + big offset re-issued each step.
    p = params()
    R = 150.0 / D5
    x = np.array([0.0, 0.0, 150.0, 0.0])
    for _ in range(18 * 20):
        x = plant_step(x, np.array([150.0, x[HEADING] + 1.0]), p, 0.05)
    assert x[HEADING] == pytest.approx(math.pi / 2, abs=1e-9)
    assert x[NORTH] == pytest.approx(R, abs=1.0) and x[EAST] == pytest.approx(R, abs=1.0)


def test_plant_speed_command_clamped_to_range() -> None:
    p = params()
    assert advance([0.0, 0.0, 190.0, 0.0], [300.0, 0.0], p, 30.0)[SPEED] == pytest.approx(200.0)
    assert advance([0.0, 0.0, 110.0, 0.0], [20.0, 0.0], p, 30.0)[SPEED] == pytest.approx(100.0)
    assert advance([0.0, 0.0, 110.0, 0.0], [20.0, 0.0], p, 30.0)[SPEED] >= 100.0


def test_plant_heading_bounds() -> None:
    p = params(bounds_deg=(80.0, 110.0))
    x = advance([0.0, 0.0, 150.0, math.radians(100.0)], [150.0, math.radians(170.0)], p, 30.0)
    assert x[HEADING] == pytest.approx(math.radians(110.0))


def test_plant_vectorised_over_vehicles() -> None:
    p = params()
    states = np.array([[0.0, 0.0, 150.0, 0.0], [5.0, 5.0, 100.0, 1.0]])
    cmds = np.array([[160.0, 0.1], [200.0, -1.0]])
    both = plant_advance(states, cmds, p, 3.0, 0.05)
    assert both.shape == (2, 4)
    for i in range(2):
        assert np.allclose(both[i], plant_advance(states[i], cmds[i], p, 3.0, 0.05))


def test_plant_advance_step_count() -> None:
    # duration not a multiple of h: 0.12 s in steps of at most 0.05 -> 3 steps of 0.04 s
    p = params()
    x0 = np.array([0.0, 0.0, 150.0, 0.0])
    a = plant_advance(x0, np.array([160.0, 0.0]), p, 0.12, 0.05)
    b = x0
    for _ in range(3):
        b = plant_step(b, np.array([160.0, 0.0]), p, 0.04)
    assert np.allclose(a, b)


def test_float_twins_of_wrap_and_clamp_heading_are_bit_for_bit() -> None:
    from formation_core.vehicle import clamp_heading, clamp_heading_float, wrap, wrap_float

    angles = np.random.default_rng(3).uniform(-20.0, 20.0, 2000)
    for a in [*angles.tolist(), math.pi, -math.pi, 0.0, 2 * math.pi]:
        assert wrap_float(a) == float(wrap(a))
        for lo, hi in ((math.radians(80), math.radians(110)),
                       (math.radians(-10), math.radians(20)), (math.nan, math.nan)):
            assert clamp_heading_float(a, lo, hi) == float(clamp_heading(a, lo, hi))


def test_one_vehicle_plant_step_is_the_fleet_step_bit_for_bit() -> None:
    """`sim` integrates each vehicle on its own (the float path); `vehicle --count K` integrates
    a group as arrays: the two must give the same bits, or `up` and `sim` would part."""
    from formation_core.vehicle import VehicleParams, plant_step

    rng = np.random.default_rng(11)
    for bounds in ((80.0, 110.0), (None, None)):
        params = VehicleParams.from_limits(
            Limits(v_min_mps=100.0, v_max_mps=220.0, dv_max_mps2=20.0, dheading_max_dps=5.0,
                   alpha_v=2.0, alpha_heading=1.5, heading_min_deg=bounds[0],
                   heading_max_deg=bounds[1]), 1.0)
        states = np.column_stack([rng.uniform(-1e4, 1e4, 500), rng.uniform(-1e4, 1e4, 500),
                                  rng.uniform(60.0, 260.0, 500), rng.uniform(-7.0, 7.0, 500)])
        cmds = np.column_stack([rng.uniform(0.0, 300.0, 500), rng.uniform(-7.0, 7.0, 500)])
        fleet = plant_step(states, cmds, params, 0.05)
        for k in range(500):
            one = plant_step(states[k], cmds[k], params, 0.05)
            assert one.shape == (4,)
            assert np.array_equal(one, fleet[k]), k
