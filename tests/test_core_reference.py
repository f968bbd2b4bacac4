"""formation_core.reference: virtual leader (4), slots (5)-(6), NFZ conflicts and detours.

MODEL.md §3 and §7 "No-fly zones and S5"; the paper's numbers from §8.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation_core.geometry import wrap_pi
from formation_core.reference import (
    current_reference,
    desired_states,
    formation_turn_rate_limit_rps,
    inflated_radius_m,
    mission_reference,
    path_conflict,
    slot_positions,
)
from formation_core.scenario import Scenario, load_scenario, parse_scenario

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"
N, E, V, H = 0, 1, 2, 3


@pytest.fixture(scope="module")
def paper() -> Scenario:
    return load_scenario(PAPER)


SMALL: dict[str, Any] = {
    "scenario": {"name": "small", "duration_s": 150.0, "dt_s": 1.0},
    "origin": {"lat_deg": 47.0, "lon_deg": 8.0, "alt_m": 500.0},
    "limits": {"v_min_mps": 100.0, "v_max_mps": 200.0, "dv_max_mps2": 20.0,
               "dheading_max_dps": 5.0, "alpha_v": 2.0, "alpha_heading": 2.0},
    "formation": {"d_safe_m": 200.0, "d_com_m": 2000.0, "comm": "connected",
                  "slots": [{"right_m": 300.0, "forward_m": 0.0},
                            {"right_m": -300.0, "forward_m": 0.0}]},
    "reference": {"east_m": 0.0, "north_m": 0.0, "heading_deg": 0.0,
                  "segments": [{"until_s": 150.0, "speed_mps": 150.0, "turn_rate_dps": 0.0}]},
    "vehicles": [{"id": 1, "east_m": 300.0, "north_m": 0.0, "speed_mps": 150.0,
                  "heading_deg": 0.0}],
    "fsm": {"nfz_lookahead_m": 8000.0},
}


def small(heading_deg: float = 0.0, segments: list[dict[str, float]] | None = None,
          nfz: list[dict[str, float]] | None = None) -> Scenario:
    d = copy.deepcopy(SMALL)
    d["reference"]["heading_deg"] = heading_deg
    if segments is not None:
        d["reference"]["segments"] = segments
    if nfz is not None:
        d["threats"] = {"nfz": nfz}
    return parse_scenario(d, "small.toml")


# --------------------------------------------------------------------------- mission (4)


def test_mission_straight_paper(paper: Scenario) -> None:
    ref = mission_reference(paper, 0.0)
    assert ref.t0_s == 0.0 and ref.dt_s == 1.0
    # start (east 2800, north 8200), 152 m/s, heading 90 deg
    assert ref.states[0] == pytest.approx([8200.0, 2800.0, 152.0, math.pi / 2])
    # after 10 s: east = 2800 + 152 * 10 = 4320, north unchanged
    assert ref.at(10.0) == pytest.approx([8200.0, 4320.0, 152.0, math.pi / 2], abs=1e-6)
    # interpolation between samples: 10.5 s -> east 2800 + 1596 = 4396
    assert ref.at(10.5)[E] == pytest.approx(4396.0)
    # covers the whole run: 200 s -> east 2800 + 30400 = 33200
    assert ref.at(200.0)[E] == pytest.approx(33200.0)
    assert np.all(ref.turn_rate_rps == 0.0)
    assert np.allclose(ref.at(np.array([0.0, 10.0]))[:, E], [2800.0, 4320.0])


def test_mission_turning_segment() -> None:
    # from (0, 0), heading 90 deg, 150 m/s, +2 deg/s for 10 s then straight; tau = 1 s:
    #   k=1: north 0 + 150 cos 90 = 0, east 150, chi 92 deg
    #   k=2: north 150 cos 92 = -5.23497, east 150 + 150 sin 92 = 299.90862, chi 94 deg
    #   k=10: chi = 90 + 20 = 110 deg, stays 110 afterwards (second segment turns 0)
    sc = small(90.0, [{"until_s": 10.0, "speed_mps": 150.0, "turn_rate_dps": 2.0},
                      {"until_s": 150.0, "speed_mps": 120.0, "turn_rate_dps": 0.0}])
    ref = mission_reference(sc, 0.0)
    assert ref.states[1] == pytest.approx([0.0, 150.0, 150.0, math.radians(92.0)], abs=1e-9)
    assert ref.states[2][:2] == pytest.approx([-5.23497, 299.90862], abs=1e-4)
    assert ref.states[2][H] == pytest.approx(math.radians(94.0))
    assert ref.states[10][H] == pytest.approx(math.radians(110.0))
    assert ref.states[30][H] == pytest.approx(math.radians(110.0))
    assert ref.states[9][V] == 150.0 and ref.states[10][V] == 120.0
    assert ref.turn_rate_rps[5] == pytest.approx(math.radians(2.0))
    assert ref.turn_rate_rps[10] == 0.0
    # straight part: 120 m/s at 110 deg: north -= 120 * 0.342020 = -41.0424 per step
    dn = ref.states[21][N] - ref.states[20][N]
    assert dn == pytest.approx(120.0 * math.cos(math.radians(110.0)))


def test_mission_turn_through_north_short_way() -> None:
    # heading 350 deg, +2 deg/s: the heading goes 350, 352, ..., 360, 362 (never -340)
    sc = small(350.0, [{"until_s": 20.0, "speed_mps": 150.0, "turn_rate_dps": 2.0},
                       {"until_s": 150.0, "speed_mps": 150.0, "turn_rate_dps": 0.0}])
    ref = mission_reference(sc, 0.0)
    chi = ref.states[:25, H]
    assert np.allclose(np.diff(chi[:21]), math.radians(2.0))
    assert wrap_pi(chi[20]) == pytest.approx(math.radians(30.0))
    # the track: always mostly north (150 cos(heading) >= 150 cos 30 = 129.9 m per step),
    # first west (350..358 deg: east decreases), then east (362.. deg)
    assert np.all(np.diff(ref.states[:25, N]) >= 150.0 * math.cos(math.radians(30.0)) - 1e-9)
    de = np.diff(ref.states[:25, E])
    assert np.all(de[:5] < 0.0) and de[5] == pytest.approx(0.0, abs=1e-9)
    assert np.all(de[6:] > 0.0)
    # ReferenceSamples.at interpolates the continuous heading: between 358 and 360 -> 359
    assert ref.at(4.5)[H] == pytest.approx(math.radians(359.0))


# --------------------------------------------------------------------------- slots (5)-(6)


def test_slot_positions_paper_heading_east(paper: Scenario) -> None:
    ref = np.array([8200.0, 2800.0, 152.0, math.pi / 2])
    pos = slot_positions(paper, ref)
    assert pos.shape == (5, 2)
    # heading 90: forward = east, right = south
    # UAV1 (r 0, f 1154.7): 1154.7 m east of the reference -> (8200, 3954.7)
    # UAV2 (r 500, f 1000): 500 m south, 1000 m east -> (7700, 3800)
    # UAV3 (r -500, f 1000): (8700, 3800)
    # UAV4 (r 1000, f -577.35): (7200, 2222.65); UAV5 (r -1000, f -577.35): (9200, 2222.65)
    expect = [(8200.0, 3954.7005), (7700.0, 3800.0), (8700.0, 3800.0),
              (7200.0, 2222.6497), (9200.0, 2222.6497)]
    assert pos == pytest.approx(np.array(expect), abs=1e-3)


def test_slot_positions_heading_north_and_broadcast(paper: Scenario) -> None:
    # heading 0: forward = north, right = east; UAV2 (r 500, f 1000) -> (1000, 500)
    refs = np.array([[0.0, 0.0, 152.0, 0.0], [0.0, 0.0, 152.0, math.pi / 2]])
    pos = slot_positions(paper, refs)
    assert pos.shape == (2, 5, 2)
    assert pos[0, 1] == pytest.approx([1000.0, 500.0])
    assert pos[1, 1] == pytest.approx([-500.0, 1000.0])


def test_desired_states(paper: Scenario) -> None:
    ref = mission_reference(paper, 0.0)
    des = desired_states(paper, ref, 1, np.array([0.0, 10.0]))
    # UAV2's slot at t = 10 s: reference (8200, 4320) -> (7700, 5320), v_r 152, chi_r 90 deg
    assert des.shape == (2, 4)
    assert des[1] == pytest.approx([7700.0, 5320.0, 152.0, math.pi / 2], abs=1e-6)
    assert des[0] == pytest.approx([7700.0, 3800.0, 152.0, math.pi / 2], abs=1e-6)


# --------------------------------------------------------------------------- conflicts (I3/I4)


def test_turn_rate_limit_paper(paper: Scenario) -> None:
    # r = 1154.70 m, v = 152: room = min(200 - 152, 152 - 100) = 48 m/s;
    # 0.8 * 48 / 1154.70 = 0.0332554 rad/s (1.905 deg/s) < 5 deg/s
    assert formation_turn_rate_limit_rps(paper, 152.0) == pytest.approx(0.8 * 48 / 1154.7005)
    # at 190 m/s: room 10 -> 0.8 * 10 / 1154.70 = 0.0069282
    assert formation_turn_rate_limit_rps(paper, 190.0) == pytest.approx(0.0069282, abs=1e-7)


def test_inflated_radius_paper(paper: Scenario) -> None:
    # zone 2: 11180.34 + formation radius 1154.70 + d_safe 500 = 12835.04
    assert inflated_radius_m(paper, paper.nfz[1]) == pytest.approx(12835.04, abs=0.01)
    assert inflated_radius_m(paper, paper.nfz[1], 60.0) == pytest.approx(12895.04, abs=0.01)


def test_path_conflict_paper_zone2(paper: Scenario) -> None:
    ref = mission_reference(paper, 0.0)
    # the straight track (north 8200) meets the inflated zone 2 (centre (e 30000, n 15000),
    # r 12835.04) at east = 30000 - sqrt(12835.04^2 - 6800^2) = 30000 - 10885.7 = 19114.3 m
    # (MODEL.md §8: "about 19 km east"). Samples every 152 m from east 2800:
    #   look-ahead 16500: last sample 2800 + 108 * 152 = 19216 >= 19114.3 -> zone index 1
    #   look-ahead 16000: last sample 2800 + 105 * 152 = 18760 < 19114.3 -> clear (None)
    assert path_conflict(paper, ref, 0.0, 16500.0) == 1
    assert path_conflict(paper, ref, 0.0, 16000.0) is None
    # zone 1 (square, inflated r 4242.64 + 1654.70 = 5897.3) is 6800 m from the track: never
    assert path_conflict(paper, ref, 0.0, 1e7) == 1
    # from t = 26 s (east 6752) with the paper's 12.5 km look-ahead it is seen; at 25 s not:
    #   t=25: 6600 + 82 * 152 = 19064 < 19114.3;  t=26: 6752 + 82 * 152 = 19216
    assert path_conflict(paper, ref, 26.0, 12500.0) == 1
    assert path_conflict(paper, ref, 25.0, 12500.0) is None
    # extra_m inflates further: +400 m radius -> meets the track at
    # 30000 - sqrt(13235.04^2 - 6800^2) = 30000 - 11354.6 = 18645.4 <= 18760: seen
    assert path_conflict(paper, ref, 0.0, 16000.0, extra_m=400.0) == 1


def test_path_conflict_clear_track() -> None:
    # a zone 5 km east of a northbound track (r 2000 + 300 + 200 = 2500 < 5000): clear
    sc = small(0.0, nfz=[{"east_m": 5000.0, "north_m": 10000.0, "radius_m": 2000.0}])
    assert path_conflict(sc, mission_reference(sc, 0.0), 0.0, 1e6) is None
    no_zones = small(0.0)
    assert path_conflict(no_zones, mission_reference(no_zones, 0.0), 0.0, 1e6) is None


def test_path_conflict_first_zone_along_the_path() -> None:
    # two zones on a northbound track; the nearer one is reported even though it is listed
    # second
    sc = small(0.0, nfz=[{"east_m": 0.0, "north_m": 15000.0, "radius_m": 1000.0},
                         {"east_m": 0.0, "north_m": 6000.0, "radius_m": 1000.0}])
    assert path_conflict(sc, mission_reference(sc, 0.0), 0.0, 1e6) == 1


# --------------------------------------------------------------------------- detours (S5)


def _check_detour(sc: Scenario, detour_t: float, zone: int) -> np.ndarray:
    """Common checks of a detoured current reference; returns its states."""
    mission = mission_reference(sc, 0.0)
    ref = current_reference(sc, ((detour_t, zone),))
    st = ref.states
    z = sc.nfz[zone]
    # never enters the inflated circle (formation radius + d_safe)
    d = np.hypot(st[:, N] - z.north_m, st[:, E] - z.east_m)
    assert d.min() >= inflated_radius_m(sc, z)
    # identical to the mission before the entry time
    k = int(detour_t / sc.dt_s)
    assert np.allclose(st[: k + 1], mission.states[: k + 1])
    # turn rate within the formation's limit at every step, both from the samples and the
    # published rate
    rate = np.abs(np.diff(st[:, H])) / sc.dt_s
    lim = np.array([formation_turn_rate_limit_rps(sc, v) for v in st[:-1, V]])
    assert np.all(rate <= lim * (1 + 1e-9) + 1e-12)
    assert np.all(np.abs(ref.turn_rate_rps[:-1]) <= lim * (1 + 1e-9) + 1e-12)
    # the detoured path is clear again: I4 holds from the entry on
    assert path_conflict(sc, ref, detour_t, sc.fsm.nfz_lookahead_m) is None
    return st


def test_detour_paper_zone2(paper: Scenario) -> None:
    mission = mission_reference(paper, 0.0)
    t_entry = next(float(t) for t in range(200)
                   if path_conflict(paper, mission, float(t), paper.fsm.nfz_lookahead_m))
    st = _check_detour(paper, t_entry, 1)
    heading_deg = np.degrees(st[:, H])
    # heading bounds 80..110 deg (Table 1)
    assert heading_deg.min() >= 80.0 - 1e-9 and heading_deg.max() <= 110.0 + 1e-9
    # it goes south (MODEL.md §8: "the formation must detour south")
    assert st[:, N].min() < 8200.0 - 3000.0
    # beyond the zone (east of its centre + radius 30000 + 11180) it heads back north towards
    # the mission track (north 8200) and its cross-track distance shrinks step by step
    past = st[:, E] > 30000.0 + 11180.34
    assert past.sum() > 10
    cross = 8200.0 - st[past, N]
    assert np.all(np.diff(cross) < 0.0)
    assert np.all(heading_deg[past][5:] < 90.0)


@pytest.mark.parametrize(
    "heading_deg, zone_east",
    [(0.0, 300.0), (0.0, -300.0), (350.0, -2000.0), (10.0, 2000.0)],
)
def test_detour_across_north_short_way(heading_deg: float, zone_east: float) -> None:
    # a northbound (or nearly) track with a zone on it; no heading bounds: the detour swings
    # a few tens of degrees either side of north, never the long way round
    sc = small(heading_deg, nfz=[{"east_m": zone_east, "north_m": 12000.0, "radius_m": 2000.0}])
    mission = mission_reference(sc, 0.0)
    t_entry = next(float(t) for t in range(150)
                   if path_conflict(sc, mission, float(t), sc.fsm.nfz_lookahead_m) is not None)
    st = _check_detour(sc, t_entry, 0)
    dev = np.degrees(wrap_pi(st[:, H] - math.radians(heading_deg)))
    assert np.abs(dev).max() < 60.0
    # the unwrapped heading stays within 60 deg of the start as well (no full spin)
    assert np.abs(np.degrees(st[:, H]) - heading_deg).max() < 60.0
    # rejoins the mission track: at the end within 50 m of the mission line
    chi0 = math.radians(heading_deg)
    cross_track = st[-1, N] * -math.sin(chi0) + st[-1, E] * math.cos(chi0)
    assert abs(cross_track) < 50.0


def test_current_reference_is_deterministic_and_defaults_to_mission(paper: Scenario) -> None:
    plain = current_reference(paper)
    mission = mission_reference(paper, 0.0)
    assert np.allclose(plain.states[: len(mission.states)], mission.states)
    a = current_reference(paper, ((26.0, 1),))
    b = current_reference(paper, ((26.0, 1),))
    assert np.array_equal(a.states, b.states)
