"""formation_core.geometry against hand-computed values (MODEL.md §1, §3, §8)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from formation_core.geometry import (
    assign_slots,
    body_to_map,
    geodetic_to_ned,
    is_connected,
    map_to_body,
    min_enclosing_circle,
    ned_to_geodetic,
    pairwise_distances,
    wrap_2pi,
    wrap_pi,
)

PI = math.pi

# --------------------------------------------------------------------------- wrapping


@pytest.mark.parametrize(
    "a, expected",
    [
        (0.0, 0.0),
        (PI, PI),  # (-pi, pi]: +pi stays
        (-PI, PI),  # ... and -pi maps to +pi
        (3 * PI, PI),
        (-3 * PI, PI),
        (PI + 0.1, -PI + 0.1),
        (-PI - 0.1, PI - 0.1),
        (2 * PI, 0.0),
        (math.radians(350.0), math.radians(-10.0)),  # 350 deg = -10 deg
        (math.radians(-190.0), math.radians(170.0)),
        (math.radians(720.0 + 45.0), math.radians(45.0)),
    ],
)
def test_wrap_pi_scalar(a: float, expected: float) -> None:
    got = wrap_pi(a)
    assert isinstance(got, float)
    assert got == pytest.approx(expected, abs=1e-12)
    assert -PI < got <= PI


def test_wrap_pi_array_and_range() -> None:
    a = np.linspace(-20.0, 20.0, 4001)
    w = wrap_pi(a)
    assert isinstance(w, np.ndarray) and w.shape == a.shape
    assert np.all(w > -PI) and np.all(w <= PI)
    # same angle: (a - w) is a multiple of 2 pi
    k = (a - w) / (2 * PI)
    assert np.allclose(k, np.round(k), atol=1e-9)
    assert np.array_equal(wrap_pi(np.array([PI, -PI])), np.array([PI, PI]))


def test_heading_difference_across_north() -> None:
    # from 350 deg to 10 deg is +20 deg (through north), not -340 deg
    d = wrap_pi(math.radians(10.0) - math.radians(350.0))
    assert d == pytest.approx(math.radians(20.0))
    d = wrap_pi(math.radians(350.0) - math.radians(10.0))
    assert d == pytest.approx(math.radians(-20.0))


@pytest.mark.parametrize(
    "a, expected",
    [(0.0, 0.0), (2 * PI, 0.0), (-PI / 2, 1.5 * PI), (-2 * PI, 0.0), (7.0, 7.0 - 2 * PI),
     (PI, PI), (-PI, PI)],
)
def test_wrap_2pi(a: float, expected: float) -> None:
    got = wrap_2pi(a)
    assert got == pytest.approx(expected, abs=1e-12)
    assert 0.0 <= got < 2 * PI


def test_wrap_2pi_array() -> None:
    w = wrap_2pi(np.array([-0.5, 0.5, 6.5]))
    assert np.allclose(w, [2 * PI - 0.5, 0.5, 6.5 - 2 * PI])


# --------------------------------------------------------------------------- frames


def test_body_to_map_heading_north() -> None:
    # heading 0 = north: forward is north, right is east
    n, e = body_to_map(1000.0, 2000.0, 0.0, 100.0, 300.0)
    assert (float(n), float(e)) == pytest.approx((1300.0, 2100.0))


def test_body_to_map_heading_east_right_is_south() -> None:
    # heading 90 = east: forward is east, right is SOUTH.
    # north = 0 + f cos90 - r sin90 = -100; east = 0 + f sin90 + r cos90 = 0
    n, e = body_to_map(0.0, 0.0, PI / 2, 100.0, 0.0)
    assert (float(n), float(e)) == pytest.approx((-100.0, 0.0), abs=1e-9)
    # forward 300 at heading east: 300 m east
    n, e = body_to_map(0.0, 0.0, PI / 2, 0.0, 300.0)
    assert (float(n), float(e)) == pytest.approx((0.0, 300.0), abs=1e-9)


def test_body_to_map_heading_south_and_west() -> None:
    # heading 180 (south): right = west; (r=100, f=0) -> north 0 - 100*sin(180)=0, east -100
    n, e = body_to_map(0.0, 0.0, PI, 100.0, 0.0)
    assert (float(n), float(e)) == pytest.approx((0.0, -100.0), abs=1e-9)
    # heading 270 (west): right = north
    n, e = body_to_map(0.0, 0.0, 1.5 * PI, 100.0, 0.0)
    assert (float(n), float(e)) == pytest.approx((100.0, 0.0), abs=1e-9)


def test_body_to_map_heading_30() -> None:
    # heading 30 deg: c = cos30 = 0.8660254, s = sin30 = 0.5; r = 200, f = 400
    # north = 10 + 400*0.8660254 - 200*0.5 = 10 + 346.41016 - 100 = 256.41016
    # east  = 20 + 400*0.5 + 200*0.8660254 = 20 + 200 + 173.20508 = 393.20508
    n, e = body_to_map(10.0, 20.0, math.radians(30.0), 200.0, 400.0)
    assert (float(n), float(e)) == pytest.approx((256.41016, 393.20508), abs=1e-4)


def test_body_map_round_trip_vectorised() -> None:
    rng = np.random.default_rng(0)
    right = rng.uniform(-2000, 2000, 50)
    fwd = rng.uniform(-2000, 2000, 50)
    for chi in (0.0, 0.3, PI / 2, 2.9, -2.0, 7.0):
        n, e = body_to_map(500.0, -300.0, chi, right, fwd)
        assert n.shape == (50,) and e.shape == (50,)
        r2, f2 = map_to_body(500.0, -300.0, chi, n, e)
        assert np.allclose(r2, right, atol=1e-8) and np.allclose(f2, fwd, atol=1e-8)
        # rotation keeps the distance to the reference
        assert np.allclose(np.hypot(n - 500.0, e + 300.0), np.hypot(right, fwd))


def test_map_to_body_hand_value() -> None:
    # a point 100 m south of a leader heading east is 100 m to its right, 0 forward
    r, f = map_to_body(0.0, 0.0, PI / 2, -100.0, 0.0)
    assert (float(r), float(f)) == pytest.approx((100.0, 0.0), abs=1e-9)


# --------------------------------------------------------------------------- enclosing circle


def _contains(c: tuple[float, float, float], pts: list[tuple[float, float]]) -> bool:
    return all(math.hypot(x - c[0], y - c[1]) <= c[2] + 1e-6 for x, y in pts)


def test_mec_square() -> None:
    # square 0..2: centre (1, 1), radius sqrt(2)
    c = min_enclosing_circle([(0, 0), (2, 0), (2, 2), (0, 2)])
    assert c == pytest.approx((1.0, 1.0, math.sqrt(2.0)))


def test_mec_acute_triangle_is_circumcircle() -> None:
    # (0,0), (4,0), (1,3) is acute (dot products at the vertices 4, 12, 6 > 0).
    # circumcentre on x = 2 (bisector of the base); |(2,y)-(0,0)|^2 = |(2,y)-(1,3)|^2:
    # 4 + y^2 = 1 + (3 - y)^2 -> 4 = 10 - 6y -> y = 1; radius sqrt(4 + 1) = sqrt(5)
    c = min_enclosing_circle([(0, 0), (4, 0), (1, 3)])
    assert c == pytest.approx((2.0, 1.0, math.sqrt(5.0)))


def test_mec_obtuse_triangle_is_longest_side() -> None:
    # (0,0), (10,0), (5,1): obtuse at (5,1); circle on the long side: centre (5,0), r 5
    c = min_enclosing_circle([(0, 0), (10, 0), (5, 1)])
    assert c == pytest.approx((5.0, 0.0, 5.0))


def test_mec_collinear_points() -> None:
    # all on the x axis from 0 to 5: centre (2.5, 0), r 2.5 (order must not matter)
    for perm in itertools.permutations([(0, 0), (1, 0), (5, 0), (3, 0)]):
        c = min_enclosing_circle(list(perm))
        assert c == pytest.approx((2.5, 0.0, 2.5))


def test_mec_single_point_and_two_points() -> None:
    assert min_enclosing_circle([(5, 5)]) == pytest.approx((5.0, 5.0, 0.0))
    assert min_enclosing_circle([(0, 0), (6, 8)]) == pytest.approx((3.0, 4.0, 5.0))
    with pytest.raises(ValueError):
        min_enclosing_circle([])


def test_mec_order_independent_and_minimal_random() -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        pts = [tuple(p) for p in rng.uniform(-10, 10, (7, 2))]
        c = min_enclosing_circle(pts)
        assert _contains(c, pts)
        c2 = min_enclosing_circle(pts[::-1])
        assert c2 == pytest.approx(c, abs=1e-9)
        # minimal: at least two points on the boundary
        on = sum(abs(math.hypot(x - c[0], y - c[1]) - c[2]) < 1e-6 for x, y in pts)
        assert on >= 2


def test_mec_paper_polygons() -> None:
    # MODEL.md §8, (east, north) km; square 12..18: centre (15, 15), r = 3 sqrt 2 = 4.2426
    c1 = min_enclosing_circle([(12000, 12000), (18000, 12000), (18000, 18000), (12000, 18000)])
    assert c1 == pytest.approx((15000.0, 15000.0, 3000.0 * math.sqrt(2.0)))
    # rectangle east 25..35, north 5..25: centre (30, 15), r = sqrt(5^2 + 10^2) = 11.1803 km
    c2 = min_enclosing_circle([(25000, 25000), (35000, 25000), (35000, 5000), (25000, 5000)])
    assert c2 == pytest.approx((30000.0, 15000.0, math.sqrt(125.0) * 1000.0))
    # the printed (erroneous) first zone: (12,12),(18,12),(18,18),(12,5) -> MODEL.md says
    # centre (15, 11.5) km, radius 7.16 km: (18,18) and (12,5) are a diameter:
    # centre ((18+12)/2, (18+5)/2) = (15, 11.5), r = hypot(6, 13)/2 = 7.1589 km
    c0 = min_enclosing_circle([(12000, 12000), (18000, 12000), (18000, 18000), (12000, 5000)])
    assert c0 == pytest.approx((15000.0, 11500.0, math.hypot(6000, 13000) / 2))


# --------------------------------------------------------------------------- slots


def test_assign_slots_obvious_permutation() -> None:
    slots = np.array([[0.0, 0.0], [1000.0, 0.0], [0.0, 1000.0], [-1000.0, 0.0]])
    # UAVs sit 10 m off slots 2, 0, 3, 1 in that order
    pos = slots[[2, 0, 3, 1]] + 10.0
    assert assign_slots(pos, slots).tolist() == [2, 0, 3, 1]


def test_assign_slots_minimises_sum_not_greedy() -> None:
    # 1-D on north: UAV0 at 0, UAV1 at 1; slot0 at 0.4, slot1 at -1.
    # greedy (UAV0 takes its nearest, 0.4): 0.4^2 + (1 - -1)^2 = 0.16 + 4 = 4.16
    # optimum (UAV0 -> -1, UAV1 -> 0.4): 1^2 + 0.6^2 = 1.36
    pos = np.array([[0.0, 0.0], [1.0, 0.0]])
    slots = np.array([[0.4, 0.0], [-1.0, 0.0]])
    assert assign_slots(pos, slots).tolist() == [1, 0]


def test_assign_slots_more_slots_than_uavs() -> None:
    slots = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0]])
    pos = np.array([[195.0, 0.0], [5.0, 0.0]])
    assert assign_slots(pos, slots).tolist() == [2, 0]


def test_assign_slots_ties_deterministic() -> None:
    # both UAVs at the same point, equidistant from both slots: any answer is optimal, but the
    # same data must give the same answer every time, and it must be a permutation
    pos = np.array([[0.0, 0.0], [0.0, 0.0]])
    slots = np.array([[1.0, 0.0], [-1.0, 0.0]])
    first = assign_slots(pos, slots).tolist()
    assert sorted(first) == [0, 1]
    for _ in range(5):
        assert assign_slots(pos.copy(), slots.copy()).tolist() == first


# --------------------------------------------------------------------------- geodetic


def test_one_km_north_in_latitude() -> None:
    # 1 km north = 0.008993 deg of latitude: 1000 m / 6371000 m = 1.569613e-4 rad
    # = 0.0089932 deg (a WGS-84 meridian degree at 47 deg is 111.17 km -> 0.0089952 deg)
    lat, lon = ned_to_geodetic(47.0, 8.0, 1000.0, 0.0)
    assert float(lat) - 47.0 == pytest.approx(0.008993, abs=3e-6)
    assert float(lon) == pytest.approx(8.0)
    n, e = geodetic_to_ned(47.0, 8.0, 47.0 + 0.008993, 8.0)
    assert float(n) == pytest.approx(1000.0, abs=0.4)
    assert float(e) == pytest.approx(0.0)


def test_north_and_east_axes() -> None:
    # north moves latitude only, east longitude only, with the signs of the axes
    lat, lon = ned_to_geodetic(47.0, 8.0, 1000.0, 0.0)
    assert float(lat) > 47.0 and float(lon) == pytest.approx(8.0)
    lat, lon = ned_to_geodetic(47.0, 8.0, 0.0, -1000.0)
    assert float(lat) == pytest.approx(47.0) and float(lon) < 8.0
    # equirectangular: at 60 deg latitude (cos 60 = 0.5) 1 km east spans twice the angle of
    # 1 km north
    dlat = float(ned_to_geodetic(60.0, 8.0, 1000.0, 0.0)[0]) - 60.0
    dlon = float(ned_to_geodetic(60.0, 8.0, 0.0, 1000.0)[1]) - 8.0
    assert dlon == pytest.approx(2.0 * dlat, rel=1e-9)
    assert dlat == pytest.approx(0.00899, abs=2e-5)  # about 1/111 deg per km, whatever radius


def test_geodetic_round_trip() -> None:
    north = np.array([0.0, 1000.0, -25000.0, 40000.0])
    east = np.array([0.0, -3000.0, 15000.0, 35000.0])
    lat, lon = ned_to_geodetic(47.397742, 8.545594, north, east)
    n2, e2 = geodetic_to_ned(47.397742, 8.545594, lat, lon)
    assert np.allclose(n2, north, atol=1e-6) and np.allclose(e2, east, atol=1e-6)


# --------------------------------------------------------------------------- graphs


def test_pairwise_distances() -> None:
    # points (n, e): A (0,0), B (3,4), C (0,-5): AB 5, AC 5, BC hypot(3, 9) = 9.48683
    d = pairwise_distances([0.0, 3.0, 0.0], [0.0, 4.0, -5.0])
    expected = np.array([[0, 5, 5], [5, 0, math.hypot(3, 9)], [5, math.hypot(3, 9), 0]])
    assert d.shape == (3, 3)
    assert np.allclose(d, expected)


def test_is_connected() -> None:
    t, f = True, False
    chain = np.array([[t, t, f, f], [t, t, t, f], [f, t, t, t], [f, f, t, t]])
    assert is_connected(chain)
    split = np.array([[t, t, f, f], [t, t, f, f], [f, f, t, t], [f, f, t, t]])
    assert not is_connected(split)
    isolated = np.eye(3, dtype=bool)
    assert not is_connected(isolated)
    assert is_connected(np.ones((1, 1), dtype=bool))
    assert is_connected(np.zeros((0, 0), dtype=bool))


def test_is_connected_from_distances_paper_table4() -> None:
    # Table 4's desired layout at heading 0 (forward = north, right = east), metres:
    slots = [(0.0, 1154.7005), (500.0, 1000.0), (-500.0, 1000.0),
             (1000.0, -577.3503), (-1000.0, -577.3503)]
    east = np.array([s[0] for s in slots])
    north = np.array([s[1] for s in slots])
    d = pairwise_distances(north, east)
    # UAV2-UAV5: hypot(1500, 1577.35) = 2176.7 > 2000 (MODEL.md §4: 2.18 km)
    assert d[1, 4] == pytest.approx(math.hypot(1500.0, 1577.3503), abs=1e-6)
    assert d[1, 4] > 2000.0
    # connected with d_com = 2 km although not all pairs are within it
    assert is_connected(d <= 2000.0 + 1e-3)
    assert not (d <= 2000.0 + 1e-3).all()
