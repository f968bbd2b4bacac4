"""formation_core.dmpc: the search box, and the cost (15)-(18) in its two implementations.

`dmpc_cost_kernel` (numba) and `dmpc_cost_numpy` must agree; a few costs and violations are
computed by hand. The optimisers and `dmpc.solve` are not tested here.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest

from formation_core.constraints import COMM_ALL_PAIRS, COMM_CONNECTED, COMM_NONE
from formation_core.dmpc import (
    COMM_WEIGHT,
    JAM_NONE,
    JAM_SELF,
    DmpcProblem,
    DmpcWeights,
    dmpc_cost_kernel,
    dmpc_cost_numpy,
)
from formation_core.vehicle import VehicleParams, predict

D5 = math.radians(5.0)
W = DmpcWeights(q_pos=1e-4, q_speed=2e-3, q_heading=4.0, q_terminal=2.0)


def vparams(bounds_deg: tuple[float, float] | None = None) -> VehicleParams:
    lo, hi = (math.nan, math.nan) if bounds_deg is None else map(math.radians, bounds_deg)
    return VehicleParams(dt_s=1.0, v_min_mps=100.0, v_max_mps=200.0, dv_max_mps2=20.0,
                         dheading_max_rps=D5, alpha_v=2.0, alpha_heading=2.0,
                         heading_min_rad=lo, heading_max_rad=hi)


def make(x0: list[float], desired: np.ndarray, *, neighbours: np.ndarray | None = None,
         comp: np.ndarray | None = None, comm: int = COMM_NONE, margin: float = 10.0,
         nfz: list[list[float]] | None = None, ewr: list[list[float]] | None = None,
         adr: list[list[float]] | None = None, vehicle: VehicleParams | None = None,
         weights: DmpcWeights = W) -> DmpcProblem:
    n = desired.shape[0]
    nb = np.zeros((0, n, 2)) if neighbours is None else neighbours
    if comp is None:
        comp = np.zeros((nb.shape[0], n), dtype=np.int64)
    return DmpcProblem(
        x0=np.asarray(x0, float), desired=desired, vehicle=vehicle or vparams(), weights=weights,
        neighbours=nb, neighbour_component=comp, d_safe_m=500.0, d_com_m=2000.0,
        margin_m=margin, comm_mode=comm,
        nfz=np.zeros((0, 3)) if nfz is None else np.asarray(nfz, float),
        ewr=np.zeros((0, 5)) if ewr is None else np.asarray(ewr, float),
        adr=np.zeros((0, 6)) if adr is None else np.asarray(adr, float),
    )


def both(problem: DmpcProblem, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cost and violation from both implementations, checked equal; returns the kernel's."""
    params = problem.pack()
    ck, gk = dmpc_cost_kernel(U, params)
    cn, gn = dmpc_cost_numpy(U, params)
    assert ck.shape == cn.shape == gk.shape == gn.shape == (U.shape[0],)
    np.testing.assert_allclose(ck, cn, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(gk, gn, rtol=1e-9, atol=1e-9)
    return ck, gk


# --------------------------------------------------------------------------- bounds


def test_bounds_hand_computed_with_heading_bounds() -> None:
    # v0 = 150, chi0 = 95 deg, N = 4, alpha = 2, dv_max tau = 20, dchi_max tau = 5 deg:
    #   speed: 150 -+ (s + 2) * 20 = 40, 60, 80, 100 -> lo 110, 100, 100, 100 (v_min 100)
    #                                                  hi 190, 200, 200, 200 (v_max 200)
    #   heading: 95 -+ (s + 2) * 5 = 10, 15, 20, 25 deg -> [85, 105], [80, 110], [75, 115],
    #            [70, 120] intersected with [80, 110] -> lo 85, 80, 80, 80; hi 105, 110, 110, 110
    p = make([0.0, 0.0, 150.0, math.radians(95.0)], np.zeros((4, 4)),
             vehicle=vparams((80.0, 110.0)))
    lo, hi = p.bounds()
    assert lo.shape == hi.shape == (8,)
    assert lo[:4] == pytest.approx([110.0, 100.0, 100.0, 100.0])
    assert hi[:4] == pytest.approx([190.0, 200.0, 200.0, 200.0])
    assert np.degrees(lo[4:]) == pytest.approx([85.0, 80.0, 80.0, 80.0])
    assert np.degrees(hi[4:]) == pytest.approx([105.0, 110.0, 110.0, 110.0])


def test_bounds_without_heading_bounds() -> None:
    # chi0 = 0: -+ (s + 2) * 5 deg = 10, 15, 20, 25 deg; speed from 180: hi 200 everywhere,
    # lo 180 - 40 = 140, 120, 100, 100
    p = make([0.0, 0.0, 180.0, 0.0], np.zeros((4, 4)))
    lo, hi = p.bounds()
    assert lo[:4] == pytest.approx([140.0, 120.0, 100.0, 100.0])
    assert hi[:4] == pytest.approx([200.0, 200.0, 200.0, 200.0])
    assert np.degrees(hi[4:]) == pytest.approx([10.0, 15.0, 20.0, 25.0])
    assert np.degrees(lo[4:]) == pytest.approx([-10.0, -15.0, -20.0, -25.0])


def test_bounds_heading_range_capped_at_pi() -> None:
    # N = 40: (39 + 2) * 5 = 205 deg > 180 -> capped at +-180 about chi0
    p = make([0.0, 0.0, 150.0, 1.0], np.zeros((40, 4)))
    lo, hi = p.bounds()
    assert hi[40 + 39] - lo[40 + 39] == pytest.approx(2 * math.pi)
    assert hi[40 + 39] == pytest.approx(1.0 + math.pi)


@pytest.mark.parametrize("turns", [1, -1, 2])
def test_bounds_heading_unwrapped_about_chi0(turns: int) -> None:
    # chi0 = 95 deg + turns * 360 deg: the box is the same as for 95 deg, shifted by the turns
    shift = turns * 2 * math.pi
    base = make([0.0, 0.0, 150.0, math.radians(95.0)], np.zeros((4, 4)),
                vehicle=vparams((80.0, 110.0))).bounds()
    moved = make([0.0, 0.0, 150.0, math.radians(95.0) + shift], np.zeros((4, 4)),
                 vehicle=vparams((80.0, 110.0))).bounds()
    assert moved[0][4:] == pytest.approx(base[0][4:] + shift)
    assert moved[1][4:] == pytest.approx(base[1][4:] + shift)
    assert moved[0][:4] == pytest.approx(base[0][:4])


def test_bounds_heading_outside_absolute_bounds() -> None:
    # chi0 = 60 deg, bounds 80..110: s = 0 reaches [50, 70] -> empty with [80, 110]:
    # the box collapses onto the nearest bound, 80 deg (plus the 1e-9 width guard);
    # s = 1: [45, 75] empty -> 80; s = 2: [40, 80] -> [80, 80]; s = 3: [35, 85] -> [80, 85]
    p = make([0.0, 0.0, 150.0, math.radians(60.0)], np.zeros((4, 4)),
             vehicle=vparams((80.0, 110.0)))
    lo, hi = p.bounds()
    assert np.degrees(lo[4:]) == pytest.approx([80.0, 80.0, 80.0, 80.0])
    assert np.degrees(hi[4:]) == pytest.approx([80.0, 80.0, 80.0, 85.0], abs=1e-6)
    assert np.all(hi > lo)


def test_bounds_straddling_north() -> None:
    # bounds -20..20 deg, chi0 = 350 deg (= -10): reach [340, 360], [335, 365], ...
    # intersected with [340, 380] (the bounds unwrapped about 350): lo 340, 340, 340, 340;
    # hi 360, 365, 370, 375
    p = make([0.0, 0.0, 150.0, math.radians(350.0)], np.zeros((4, 4)),
             vehicle=vparams((-20.0, 20.0)))
    lo, hi = p.bounds()
    assert np.degrees(lo[4:]) == pytest.approx([340.0, 340.0, 340.0, 340.0])
    assert np.degrees(hi[4:]) == pytest.approx([360.0, 365.0, 370.0, 375.0])


def test_bounds_reachable_extreme_is_reached() -> None:
    # the upper bound of step s is the smallest command that gives the largest x(s+1):
    # commanding more gives the same predicted states. v0 = 120, chi0 = 0, N = 3:
    #   v hi = 120 + (s + 2) 20 = 160, 180, 200; v = 120 + min(40/2, 20) = 140, then 160, 180
    #   chi hi = (s + 2) 5 deg = 10, 15, 20; chi = min(10/2, 5) = 5, then 10, 15 deg
    p = make([0.0, 0.0, 120.0, 0.0], np.zeros((3, 4)))
    lo, hi = p.bounds()
    assert hi[:3] == pytest.approx([160.0, 180.0, 200.0])
    a = predict(p.x0, hi[:3], hi[3:], p.vehicle)
    b = predict(p.x0, hi[:3] + 50.0, hi[3:] + 0.3, p.vehicle)
    assert np.allclose(a, b)
    assert a[:, 2] == pytest.approx([140.0, 160.0, 180.0])
    assert np.degrees(a[:, 3]) == pytest.approx([5.0, 10.0, 15.0])
    # and symmetrically for the lower heading bound. (The speed box is cut at v_min/v_max:
    # commands outside the speed range are not searched, as the plant clamps them.)
    c = predict(p.x0, lo[:3], lo[3:], p.vehicle)
    d = predict(p.x0, lo[:3], lo[3:] - 0.3, p.vehicle)
    assert np.allclose(c, d)
    assert np.degrees(c[:, 3]) == pytest.approx([-5.0, -10.0, -15.0])


# --------------------------------------------------------------------------- hand costs

X0 = [0.0, 0.0, 150.0, 0.0]  # heading north at 150 m/s: one step = 150 m north, east 0


def hold(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Commands holding speed and heading, and the trajectory they give: (1, 2N), (N, 4)."""
    U = np.concatenate([np.full(n, 150.0), np.zeros(n)])[None]
    traj = predict(np.array(X0), U[:, :n], U[:, n:], vparams())[0]
    return U, traj


def test_trajectory_of_hold_is_straight_north() -> None:
    _, traj = hold(4)
    assert traj[:, 0] == pytest.approx([150.0, 300.0, 450.0, 600.0])
    assert traj[:, 1] == pytest.approx([0.0, 0.0, 0.0, 0.0])


def test_exact_tracking_costs_zero_and_far_from_everything_no_violation() -> None:
    U, traj = hold(4)
    # a neighbour flying 1000 m east in parallel (500 <= 1000 <= 2000), zones and radars
    # 50+ km away
    nb = traj[None, :, :2] + np.array([0.0, 1000.0])
    p = make(X0, traj.copy(), neighbours=nb, comm=COMM_ALL_PAIRS,
             nfz=[[50000.0, 0.0, 1000.0]],
             ewr=[[0.0, 80000.0, 20000.0, 1000.0, JAM_NONE]],
             adr=[[-60000.0, 0.0, 12000.0, 500.0, D5, JAM_NONE]])
    cost, viol = both(p, U)
    assert cost[0] == pytest.approx(0.0, abs=1e-12)
    assert viol[0] == 0.0


def test_tracking_cost_hand_computed_with_heading_wrap() -> None:
    U, traj = hold(4)
    des = traj.copy()
    des[:, 0] += 100.0  # 100 m north of the UAV: q_pos * 100^2 = 1e-4 * 1e4 = 1
    des[:, 2] = 160.0  # 10 m/s: q_speed * 10^2 = 2e-3 * 100 = 0.2
    des[:, 3] = 0.1 - 2 * math.pi  # error 0 - (0.1 - 2 pi) = 2 pi - 0.1 -> wrap -0.1:
    #                                  q_heading * 0.01 = 4 * 0.01 = 0.04
    # per step 1 + 0.2 + 0.04 = 1.24; steps 1..3 weight 1, step 4 weight q_terminal 2:
    # (3 + 2) * 1.24 = 6.2
    cost, viol = both(make(X0, des), U)
    assert cost[0] == pytest.approx(6.2)
    assert viol[0] == 0.0


def test_nfz_violation_is_sum_over_steps() -> None:
    U, traj = hold(4)
    # zone at (north 400, east 0), radius 200, margin 10 (radius + margin = 210):
    # distances at north 150, 300, 450, 600 -> 250, 100, 50, 200
    # violations max(0, 210 - d) = 0, 110, 160, 10 -> 280
    cost, viol = both(make(X0, traj.copy(), nfz=[[400.0, 0.0, 200.0]]), U)
    assert viol[0] == pytest.approx(280.0)
    assert cost[0] == pytest.approx(0.0, abs=1e-12)
    # two zones add: the second at (north 600, east 100), r 100: d = hypot(450-600, 100) ...
    # only step 4 (north 600): d = 100 -> 110 - 100 = 10; step 3: hypot(150, 100) = 180.3 > 110
    _, viol2 = both(make(X0, traj.copy(), nfz=[[400.0, 0.0, 200.0], [600.0, 100.0, 100.0]]), U)
    assert viol2[0] == pytest.approx(290.0)


def test_collision_and_all_pairs_comm_hand_computed() -> None:
    U, traj = hold(3)
    # neighbour A 300 m east of every predicted position: collision 500 + 10 - 300 = 210/step
    # neighbour B 2500 m west: comm 2500 - (2000 - 10) = 510/step (all pairs), weighted by
    # COMM_WEIGHT below the safety constraints
    nb = np.stack([traj[:, :2] + [0.0, 300.0], traj[:, :2] + [0.0, -2500.0]])
    _, viol = both(make(X0, traj.copy(), neighbours=nb, comm=COMM_ALL_PAIRS), U)
    assert viol[0] == pytest.approx(3 * (210.0 + COMM_WEIGHT * 510.0))
    # no comm constraint: only the collision part
    _, viol = both(make(X0, traj.copy(), neighbours=nb, comm=COMM_NONE), U)
    assert viol[0] == pytest.approx(3 * 210.0)


def test_connected_comm_per_component_hand_computed() -> None:
    U, traj = hold(3)
    # three neighbours east at 1500, 2500 and 3000 m
    nb = np.stack([traj[:, :2] + [0.0, d] for d in (1500.0, 2500.0, 3000.0)])
    # all in component 0: the nearest (1500) is in range -> 0
    comp = np.zeros((3, 3), dtype=np.int64)
    _, viol = both(make(X0, traj.copy(), neighbours=nb, comp=comp, comm=COMM_CONNECTED), U)
    assert viol[0] == pytest.approx(0.0)
    # components {1500}, {2500, 3000}: the second needs its nearest, 2500 - 1990 = 510/step
    comp = np.array([[0, 0, 0], [1, 1, 1], [1, 1, 1]])
    _, viol = both(make(X0, traj.copy(), neighbours=nb, comp=comp, comm=COMM_CONNECTED), U)
    assert viol[0] == pytest.approx(COMM_WEIGHT * 3 * 510.0)
    # each alone: 510 + (3000 - 1990 = 1010) per step
    comp = np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2]])
    _, viol = both(make(X0, traj.copy(), neighbours=nb, comp=comp, comm=COMM_CONNECTED), U)
    assert viol[0] == pytest.approx(COMM_WEIGHT * 3 * (510.0 + 1010.0))
    # label -1 = not a member: ignored. Step 1 only: 3000 is a non-member -> 510 at steps 1..3
    # plus 1010 at steps 2..3
    comp = np.array([[0, 0, 0], [1, 1, 1], [-1, 2, 2]])
    _, viol = both(make(X0, traj.copy(), neighbours=nb, comp=comp, comm=COMM_CONNECTED), U)
    assert viol[0] == pytest.approx(COMM_WEIGHT * (3 * 510.0 + 2 * 1010.0))


# one step, own UAV ends at (north 150, east 0)
U1 = np.array([[150.0, 0.0]])
DES1 = np.array([[150.0, 0.0, 150.0, 0.0]])
RADAR = (150.0, 8000.0)  # 8000 m east of the own UAV after the step


def test_ewr_hand_computed_jammer_none_self_neighbour() -> None:
    rn, re = RADAR
    # R_max 20000, R_jam 1000, margin 10
    # none: own at 8000 < 20000: 20000 + 10 - 8000 = 12010 (neighbours are theirs to check)
    nb = np.array([[[150.0, re - 6500.0]]])  # neighbour 6500 m from the radar
    p = make(X0, DES1, neighbours=nb, ewr=[[rn, re, 20000.0, 1000.0, JAM_NONE]])
    assert both(p, U1)[1][0] == pytest.approx(12010.0)
    # self: R_eff = min(20000, 8000 - 1000) = 7000; the neighbour at 6500 is seen:
    # 7000 + 10 - 6500 = 510; the jammer itself is exempt
    p = make(X0, DES1, neighbours=nb, ewr=[[rn, re, 20000.0, 1000.0, JAM_SELF]])
    assert both(p, U1)[1][0] == pytest.approx(510.0)
    # neighbour 0 jams from 9500 m: R_eff = 8500; own at 8000: 8500 + 10 - 8000 = 510
    nb2 = np.array([[[150.0, re + 9500.0]]])
    p = make(X0, DES1, neighbours=nb2, ewr=[[rn, re, 20000.0, 1000.0, 0]])
    assert both(p, U1)[1][0] == pytest.approx(510.0)
    # neighbour jams from 6500 m: R_eff 5500 < 8000: safe
    p = make(X0, DES1, neighbours=nb, ewr=[[rn, re, 20000.0, 1000.0, 0]])
    assert both(p, U1)[1][0] == pytest.approx(0.0)


def test_adr_hand_computed_jammer_none_self_neighbour() -> None:
    rn, re = RADAR
    row = [rn, re, 12000.0, 500.0, D5]  # R_max 12000, R_adr 500, beta/2 5 deg; margin 10
    # none: own at rho 8000: 12000 + 10 - 8000 = 4010
    p = make(X0, DES1, adr=[[*row, JAM_NONE]])
    assert both(p, U1)[1][0] == pytest.approx(4010.0)
    # neighbour 0 jams at rho 7000 on the own UAV's bearing (west of the radar): own is 1000 m
    # behind it (> 500 + 10) and 0 deg off (< 5 deg - 10/8000 rad): hidden -> 0
    nb = np.array([[[150.0, re - 7000.0]]])
    p = make(X0, DES1, neighbours=nb, adr=[[*row, 0]])
    assert both(p, U1)[1][0] == pytest.approx(0.0)
    # the same jammer (rho 7000, 1000 m from the own UAV: no collision term) with R_adr 1200:
    # own is 1000 m behind, short of 1200 + 10: 7000 + 1210 - 8000 = 210
    p = make(X0, DES1, neighbours=nb, adr=[[rn, re, 12000.0, 1200.0, D5, 0]])
    assert both(p, U1)[1][0] == pytest.approx(210.0)
    # self: the own UAV (rho 8000, west) jams; neighbour k0 at rho 9000 behind it (west): hidden;
    # neighbour k1 at rho 3000 due north of the radar, 90 deg off the bearing:
    #   outside deficit 12010 - 3000 = 9010;
    #   strobe (8000 + 510 - 3000 = 5510) + 3000 * (pi/2 - 5 deg + 10/3000) = 9970.6
    #   -> min = 9010; total 0 + 9010
    nb = np.array([[[150.0, re - 9000.0]], [[rn + 3000.0, re]]])
    p = make(X0, DES1, neighbours=nb, adr=[[*row, JAM_SELF]])
    assert both(p, U1)[1][0] == pytest.approx(9010.0)


# --------------------------------------------------------------------------- agreement

N_AGREE = 6


NB = 0  # in the parametrisation: "a neighbour jams" (the one placed for that radar)
EWR_JAMMER, ADR_JAMMER = 3, 4  # neighbour indices placed so that their jamming matters


def random_problem(comm: int, ewr_jam: int, adr_jam: int, k: int, seed: int) -> DmpcProblem:
    """Own UAV near the origin heading 0.3 rad; up to 5 neighbours around it: 0 close
    (collision), 1-2 at 1.5-2.5 km (comm), 3 west of it, farther from the EWR than the own
    UAV (its jamming leaves the own UAV inside R_eff), 4 between the ADR and the own UAV (a
    strobe the own UAV may hide in). Random desired states, components with -1 labels."""
    rng = np.random.default_rng(seed)
    p0 = vparams()
    x0 = np.array([0.0, 0.0, 150.0, 0.3])
    nominal = predict(x0, np.full(N_AGREE, 150.0), np.full(N_AGREE, 0.3), p0)
    des = nominal + rng.normal(0.0, [200.0, 200.0, 10.0, 0.2], nominal.shape)
    des[:, 3] += 2 * math.pi * rng.integers(-1, 2, N_AGREE)  # heading errors need wrapping
    ewr_pos, adr_pos = np.array([2000.0, 3000.0]), np.array([1500.0, -2000.0])
    offsets = np.array([[300.0, 0.0], [-1200.0, 1500.0], [2500.0, -500.0], [0.0, -2100.0],
                        [0.0, 0.0]])
    nb = nominal[None, :, :2] + offsets[:, None, :] + rng.normal(0.0, 100.0, (5, N_AGREE, 2))
    nb[4] = nominal[:, :2] + 0.4 * (adr_pos - nominal[:, :2]) + rng.normal(0.0, 30.0,
                                                                          (N_AGREE, 2))
    nb = nb[:k]
    comp = rng.integers(-1, max(k, 1), (k, N_AGREE))  # includes -1 = non-member
    ej = EWR_JAMMER if ewr_jam == NB else ewr_jam
    aj = ADR_JAMMER if adr_jam == NB else adr_jam
    return make(
        x0, des, neighbours=nb, comp=comp, comm=comm, margin=60.0,
        nfz=[[500.0, 300.0, 400.0], [-3000.0, 0.0, 500.0]],
        ewr=[[*ewr_pos, 6000.0, 500.0, ej], [-9000.0, 0.0, 2000.0, 100.0, JAM_NONE]],
        adr=[[*adr_pos, 3000.0, 200.0, D5, aj],
             [600.0, 2500.0, 2500.0, 300.0, math.radians(8.0), aj]],
        vehicle=p0,
    )


JAMS = (JAM_NONE, JAM_SELF, NB)
CASES = list(itertools.product((COMM_NONE, COMM_ALL_PAIRS, COMM_CONNECTED), JAMS, JAMS))


@pytest.mark.parametrize("comm, ewr_jam, adr_jam", CASES)
def test_kernel_and_numpy_agree(comm: int, ewr_jam: int, adr_jam: int) -> None:
    seed = 100 * comm + 10 * (ewr_jam + 2) + adr_jam + 2
    prob = random_problem(comm, ewr_jam, adr_jam, k=5, seed=seed)
    lo, hi = prob.bounds()
    rng = np.random.default_rng(7)
    U = lo + (hi - lo) * rng.random((64, lo.size))
    # a few particles beyond the box (the model saturates them)
    U[:4] += rng.normal(0.0, 1.0, (4, lo.size)) * (hi - lo)
    cost, viol = both(prob, U)
    assert np.all(cost > 0.0)
    assert np.count_nonzero(viol) > 5  # the constraints are really exercised
    assert np.all(viol >= 0.0)


def test_kernel_and_numpy_agree_without_neighbours() -> None:
    for ewr_jam, adr_jam in ((JAM_NONE, JAM_NONE), (JAM_SELF, JAM_SELF)):
        prob = random_problem(COMM_CONNECTED, ewr_jam, adr_jam, k=0, seed=3)
        lo, hi = prob.bounds()
        U = lo + (hi - lo) * np.random.default_rng(1).random((32, lo.size))
        both(prob, U)


def test_jammer_choice_changes_the_violation() -> None:
    # the same particles under the three jammer settings give different violations: the
    # kernel really reads the jammer column
    lo = hi = None
    results = []
    for jam in JAMS:
        prob = random_problem(COMM_NONE, jam, jam, k=5, seed=11)
        lo, hi = prob.bounds()
        U = lo + (hi - lo) * np.random.default_rng(2).random((32, lo.size))
        results.append(both(prob, U)[1])
    assert not np.allclose(results[0], results[1])
    assert not np.allclose(results[0], results[2])


def test_pack_shapes() -> None:
    prob = random_problem(COMM_CONNECTED, JAM_SELF, JAM_NONE, k=3, seed=0)
    x0, des, p, w, nb, comp, sc, nfz, ewr, adr, clr, mv = prob.pack()
    assert mv.tolist() == [0.0, 0.0, 0.0, 0.0, 0.0]  # no move suppression, no previous
    assert x0.shape == (4,) and des.shape == (N_AGREE, 4)
    assert np.array_equal(p, prob.vehicle.as_array(), equal_nan=True)
    assert nb.shape == (3, N_AGREE, 2) and comp.shape == (3, N_AGREE) and comp.dtype == np.int64
    assert sc.tolist() == [500.0, 2000.0, 60.0, float(COMM_CONNECTED)]
    assert nfz.shape == (2, 3) and ewr.shape == (2, 5) and adr.shape == (2, 6)
    assert w.tolist() == [1e-4, 2e-3, 4.0, 2.0]
    assert prob.horizon == N_AGREE
    assert clr.tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("prev", [None, (12.0, -0.05)])
def test_move_suppression_against_hand_values(prev: tuple[float, float] | None) -> None:
    """r_speed and r_heading price each step's change of (command - desired state); a
    plan that follows the desired speed and heading exactly pays only the first step's
    change from the previous command, and the compiled and numpy costs agree."""
    base = random_problem(COMM_NONE, JAM_NONE, JAM_NONE, k=0, seed=3)
    r_v, r_c = 0.01, 300.0
    prob = replace(base, r_speed=r_v, r_heading=r_c,
                   command_prev_rel=None if prev is None else np.array(prev))
    follow = np.concatenate([base.desired[:, 2], base.desired[:, 3]])[None]
    extra = both(prob, follow)[0] - both(base, follow)[0]
    want = 0.0 if prev is None else r_v * prev[0] ** 2 + r_c * prev[1] ** 2
    np.testing.assert_allclose(extra, [want], rtol=1e-12, atol=1e-12)
    # a constant 5 m/s above the desired speed changes only at the first step
    faster = follow.copy()
    faster[0, :N_AGREE] += 5.0
    extra = both(prob, faster)[0] - both(base, faster)[0]
    want = 0.0 if prev is None else r_v * (5.0 - prev[0]) ** 2 + r_c * prev[1] ** 2
    np.testing.assert_allclose(extra, [want], rtol=1e-12, atol=1e-12)
    # a zig-zag of +-5 m/s pays 10 m/s at every later step
    zig = follow.copy()
    zig[0, :N_AGREE] += 5.0 * (-1.0) ** np.arange(N_AGREE)
    extra = both(prob, zig)[0] - both(base, zig)[0]
    first = 0.0 if prev is None else r_v * (5.0 - prev[0]) ** 2 + r_c * prev[1] ** 2
    np.testing.assert_allclose(extra, [first + r_v * 100.0 * (N_AGREE - 1)], rtol=1e-12)


def test_a_neighbours_clearance_widens_its_protected_distance() -> None:
    """Each neighbour may carry its own clearance beyond d_safe (a vehicle that cannot give
    way): both implementations agree, and it counts exactly the metres inside the wider disc."""
    prob = random_problem(COMM_CONNECTED, JAM_NONE, JAM_NONE, k=3, seed=4)
    lo, hi = prob.bounds()
    U = lo + (hi - lo) * np.random.default_rng(5).random((64, lo.size))
    _, g0 = both(prob, U)
    wide = replace(prob, neighbour_clearance_m=np.array([0.0, 0.0, 2500.0]))
    _, g1 = both(wide, U)
    assert np.all(g1 >= g0 - 1e-9) and np.any(g1 > g0 + 1.0)
    # one neighbour dead ahead on the own straight track, 1000 m away at every step
    x0 = np.array([0.0, 0.0, 150.0, 0.0])
    own = predict(x0, np.full(N_AGREE, 150.0), np.zeros(N_AGREE), vparams())
    nb = own[None, :, :2] + np.array([1000.0, 0.0])
    one = DmpcProblem(x0=x0, desired=own, vehicle=vparams(), weights=prob.weights,
                      neighbours=nb, neighbour_component=np.full((1, N_AGREE), -1),
                      d_safe_m=500.0, d_com_m=2000.0, margin_m=60.0, comm_mode=COMM_CONNECTED)
    straight = np.concatenate([np.full(N_AGREE, 150.0), np.zeros(N_AGREE)])[None]
    assert both(one, straight)[1][0] == pytest.approx(0.0, abs=1e-6)
    _, g = both(replace(one, neighbour_clearance_m=np.array([600.0])), straight)
    assert g[0] == pytest.approx(N_AGREE * (500.0 + 60.0 + 600.0 - 1000.0), rel=1e-6)
    with pytest.raises(ValueError, match="neighbour_clearance_m"):
        replace(one, neighbour_clearance_m=np.zeros(2)).pack()


def test_solver_options_come_from_the_scenario_once() -> None:
    """The agent, sim's traces and the benchmark solve with the same settings."""
    from pathlib import Path

    from formation_core.dmpc import SolverOptions, solve, solve_problem
    from formation_core.scenario import load_scenario

    sc = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml")
    sc = sc.with_dmpc(diversity="p", b_divergence=1.5, particles=8, iterations=30)
    opts = SolverOptions.from_config(sc.dmpc)
    assert (opts.optimizer, opts.particles, opts.iterations, opts.diversity_mode,
            opts.b_divergence) == ("rqpso", 8, 30, 1, 1.5)
    assert SolverOptions.from_config(sc.dmpc, "pso").optimizer == "pso"
    prob = random_problem(COMM_CONNECTED, JAM_NONE, JAM_NONE, k=2, seed=1)
    a = solve_problem(prob, opts, np.random.default_rng(3))
    b = solve(prob, "rqpso", np.random.default_rng(3), 8, 30, d_low=opts.d_low,
              mutation_l=opts.mutation_l, diversity_mode=1, b_divergence=1.5)
    np.testing.assert_array_equal(a.u, b.u)
