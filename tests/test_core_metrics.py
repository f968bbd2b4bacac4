"""formation_core.metrics.compute_report on small hand-made RunRecords (INTERFACES.md report)."""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import pytest

from formation_core.metrics import compute_report, detected, json_ready
from formation_core.plan import I1, I2, I4, S1, S2, S3, S5
from formation_core.record import RunRecord, Transition
from formation_core.scenario import Scenario, parse_scenario

BASE: dict[str, Any] = {
    "scenario": {"name": "metrics", "duration_s": 10.0, "dt_s": 1.0},
    "origin": {"lat_deg": 47.0, "lon_deg": 8.0, "alt_m": 500.0},
    "limits": {"v_min_mps": 100.0, "v_max_mps": 200.0, "dv_max_mps2": 20.0,
               "dheading_max_dps": 5.0, "alpha_v": 2.0, "alpha_heading": 2.0},
    "formation": {"d_safe_m": 500.0, "d_com_m": 2000.0, "comm": "connected",
                  "slots": [{"right_m": float(r), "forward_m": 0.0} for r in range(0, 4000, 1000)]},
    "reference": {"east_m": 0.0, "north_m": 0.0, "heading_deg": 90.0,
                  "segments": [{"until_s": 10.0, "speed_mps": 150.0, "turn_rate_dps": 0.0}]},
    "vehicles": [{"id": i, "east_m": 0.0, "north_m": 1000.0 * i, "speed_mps": 150.0,
                  "heading_deg": 90.0} for i in (1, 2, 3)],
}


def scenario(comm: str = "connected", threats: dict[str, Any] | None = None,
             n_vehicles: int = 3) -> Scenario:
    d = copy.deepcopy(BASE)
    d["formation"]["comm"] = comm
    d["vehicles"] = [{"id": i, "east_m": 0.0, "north_m": 1000.0 * i, "speed_mps": 150.0,
                      "heading_deg": 90.0} for i in range(1, n_vehicles + 1)]
    if threats:
        d["threats"] = threats
    return parse_scenario(d, "metrics.toml")


def record(north: list[list[float]], east: list[list[float]] | None = None, *,
           jammer: list[list[int]] | None = None, alive: np.ndarray | None = None,
           desired: np.ndarray | None = None, timeline: list[Transition] | None = None,
           fsm_state: list[list[int]] | None = None,
           transitions: list[Transition] | None = None) -> RunRecord:
    nn = np.asarray(north, float)
    T, n = nn.shape
    ee = np.zeros_like(nn) if east is None else np.asarray(east, float)
    states = np.zeros((T, n, 4))
    states[..., 0], states[..., 1], states[..., 2] = nn, ee, 150.0
    states[..., 3] = math.pi / 2
    return RunRecord(
        t_s=np.arange(T, dtype=float),
        ids=np.arange(1, n + 1, dtype=np.int64),
        states=states,
        commands=np.full((T, n, 2), np.nan),
        desired=np.full((T, n, 4), np.nan) if desired is None else desired,
        fsm_state=np.full((T, n), S3, dtype=np.int64) if fsm_state is None
        else np.asarray(fsm_state, np.int64),
        jammer=np.zeros((T, 0), dtype=np.int64) if jammer is None
        else np.asarray(jammer, np.int64),
        agree=np.ones(T, dtype=bool),
        alive=np.ones((T, n), dtype=bool) if alive is None else alive,
        solve_ms=[1.0, 2.0, 3.0, 4.0],
        solve_cost=[0.5, 1.5],
        transitions=transitions or [],
        timeline=timeline if timeline is not None else [],
    )


# positions on the north axis (east 0) at t = 0, 1, 2, 3:
#   k0: 0, 400, 3000  -> pairs 400*, 3000, 2600; links only 0-1 -> disconnected
#   k1: 0, 1000, 2000 -> pairs 1000, 2000, 1000; links all (2000 <= d_com) -> connected
#   k2: 0, 300, 600   -> pairs 300*, 600, 300*; connected
#   k3: 0, 2500, 5000 -> pairs 2500, 5000, 2500; no links -> disconnected
# (* below d_safe = 500)
PAIRS = [[0.0, 400.0, 3000.0], [0.0, 1000.0, 2000.0], [0.0, 300.0, 600.0],
         [0.0, 2500.0, 5000.0]]
TIMELINE = [Transition(0.0, 0, S1, S2, I1), Transition(2.0, 0, S2, S3, I2)]  # first S3 at 2 s


def test_report_keys_and_basics() -> None:
    rep = compute_report(record(PAIRS, timeline=TIMELINE), scenario(), "rqpso")
    for key in ("scenario", "vehicles", "duration_s", "optimizer", "min_separation_m",
                "separation_violations", "max_pair_distance_m", "comm_violations",
                "disconnected_steps", "nfz_incursions", "radar_detections",
                "tracking_error_m", "solve_ms", "fsm_timeline"):
        assert key in rep
    assert rep["scenario"] == "metrics" and rep["vehicles"] == 3
    assert rep["duration_s"] == 3.0 and rep["optimizer"] == "rqpso"
    assert set(rep["tracking_error_m"]) == {"p50", "p95", "max"}
    assert set(rep["solve_ms"]) == {"p50", "p95", "max"}
    # solve_ms [1, 2, 3, 4]: median 2.5, max 4, p95 = 3 + 0.85 * 1 = 3.85 (linear)
    assert rep["solve_ms"] == pytest.approx({"p50": 2.5, "p95": 3.85, "max": 4.0})


def test_separation_and_pair_distance() -> None:
    rep = compute_report(record(PAIRS, timeline=TIMELINE), scenario(), "pso")
    # pair-steps below 500: k0 one (400), k2 two (300, 300) -> 3
    assert rep["separation_violations"] == 3
    assert rep["min_separation_m"] == pytest.approx(300.0)
    assert rep["max_pair_distance_m"] == pytest.approx(5000.0)


def test_comm_connected_counts_from_first_s3() -> None:
    rep = compute_report(record(PAIRS, timeline=TIMELINE), scenario("connected"), "pso")
    # disconnected over the whole run: k0 and k3 -> 2
    assert rep["disconnected_steps"] == 2
    # from the first S3 (t = 2) on: k2 connected, k3 disconnected -> 1 (k0 not counted)
    assert rep["comm_violations"] == 1


def test_comm_all_pairs_counts_pair_steps_from_first_s3() -> None:
    rep = compute_report(record(PAIRS, timeline=TIMELINE), scenario("all_pairs"), "pso")
    # pairs beyond 2000 from t = 2 on: k2 none, k3 three (2500, 5000, 2500) -> 3
    # (k0's 3000 and 2600 are before the first S3; k1's 2000 is not beyond d_com)
    assert rep["comm_violations"] == 3
    assert rep["disconnected_steps"] == 2  # whatever the comm mode


def test_comm_without_any_s3_is_zero() -> None:
    rep = compute_report(record(PAIRS, timeline=[Transition(0.0, 0, S1, S2, I1)]),
                         scenario("all_pairs"), "pso")
    assert rep["comm_violations"] == 0
    assert rep["disconnected_steps"] == 2


def test_dead_vehicles_are_excluded() -> None:
    alive = np.ones((4, 3), dtype=bool)
    alive[3, 2] = False  # at k3 only 0 and 2500 remain: one pair, 2500 > 2000, disconnected
    alive[2, 1] = False  # at k2 only 0 and 600 remain: no separation violation
    rep = compute_report(record(PAIRS, alive=alive, timeline=TIMELINE), scenario("all_pairs"),
                         "pso")
    assert rep["separation_violations"] == 1  # only k0's 400
    assert rep["max_pair_distance_m"] == pytest.approx(3000.0)  # k0; k3's 5000 is gone
    assert rep["comm_violations"] == 1  # k3: one pair beyond
    assert rep["disconnected_steps"] == 2  # k0 and k3


def test_nfz_incursions_vehicle_steps() -> None:
    sc = scenario(threats={"nfz": [{"east_m": 10000.0, "north_m": 0.0, "radius_m": 1000.0}]},
                  n_vehicles=2)
    # distances to the centre (north 0, east 10000):
    #   k0: (0, 9500) 500 inside; (5000, 11500) hypot(5000, 1500) outside   -> 1
    #   k1: (0, 10000) 0 inside; (500, 10500) 707.1 inside                   -> 2
    #   k2: (1000, 10000) 1000: on the edge, not inside (strict); (0, 8000)   -> 0
    north = [[0.0, 5000.0], [0.0, 500.0], [1000.0, 0.0]]
    east = [[9500.0, 11500.0], [10000.0, 10500.0], [10000.0, 8000.0]]
    rep = compute_report(record(north, east, timeline=TIMELINE), sc, "pso")
    assert rep["nfz_incursions"] == 3


EWR = {"ewr": [{"east_m": 0.0, "north_m": 0.0, "range_m": 10000.0, "jam_m": 1000.0,
                "sense_range_m": 12000.0}]}


def test_ewr_detections_with_and_without_jammer() -> None:
    sc = scenario(threats=EWR)
    # UAVs east of the radar at 5000 (id1), 9000 (id2), 7000 (id3); R_max 10000, R_jam 1000
    east = [[5000.0, 9000.0, 7000.0]] * 3
    north = [[0.0, 0.0, 0.0]] * 3
    # k0 no jammer: all three inside 10000 -> 3
    # k1 jammer id3 at 7000: R_eff = min(10000, 7000 - 1000) = 6000 -> id1 (5000) only -> 1
    # k2 jammer id2 at 9000: R_eff = 8000 -> id1 (5000), id3 (7000); id2 exempt -> 2
    rep = compute_report(record(north, east, jammer=[[0], [3], [2]], timeline=TIMELINE), sc,
                         "pso")
    assert rep["radar_detections"] == 6


ADR = {"adr": [{"east_m": 0.0, "north_m": 0.0, "range_m": 12000.0, "beam_deg": 10.0,
                "jam_m": 500.0, "sense_range_m": 15000.0}]}
# ADR at the origin; id1 (jammer) east 8000; id2 east 9000 (behind by 1000 > 500, angle 0:
# hidden); id3 east 8300 (8300 - 8000 - 500 < 0: seen); id4 at (north 2000, east 9000):
# rho 9219.5 < 12000, angle atan(2000/9000) = 12.5 deg > 5 deg: seen
ADR_N = [0.0, 0.0, 0.0, 2000.0]
ADR_E = [8000.0, 9000.0, 8300.0, 9000.0]


def test_adr_detections_with_and_without_jammer() -> None:
    sc = scenario(threats=ADR, n_vehicles=4)
    # k0 no jammer: all four within 12000 -> 4; k1 jammer id1: id3 and id4 -> 2
    rep = compute_report(record([ADR_N] * 2, [ADR_E] * 2, jammer=[[0], [1]],
                                timeline=TIMELINE), sc, "pso")
    assert rep["radar_detections"] == 6


def test_detected_radar_order_ewr_then_adr() -> None:
    far_ewr = {"ewr": [{"east_m": 1e6, "north_m": 0.0, "range_m": 1000.0, "jam_m": 0.0,
                        "sense_range_m": 1000.0}]}
    sc = scenario(threats={**far_ewr, **ADR}, n_vehicles=4)
    pos = np.stack([ADR_N, ADR_E], axis=1)
    ids = np.array([1, 2, 3, 4])
    # column 0 is the (far) EWR, column 1 the ADR: the jammer id1 is on the ADR
    assert detected(sc, pos, ids, np.array([0, 1])).tolist() == [False, False, True, True]
    # jammer given for the EWR only: the ADR is unjammed -> all four seen
    assert detected(sc, pos, ids, np.array([1, 0])).tolist() == [True, True, True, True]
    # a jammer id that is not among the UAVs given (e.g. it left) jams nothing
    assert detected(sc, pos, ids, np.array([0, 9])).tolist() == [True, True, True, True]


def test_detected_ewr_direct() -> None:
    sc = scenario(threats=EWR)
    pos = np.array([[0.0, 5000.0], [0.0, 9000.0], [0.0, 7000.0]])
    ids = np.array([1, 2, 3])
    assert detected(sc, pos, ids, np.array([0])).tolist() == [True, True, True]
    assert detected(sc, pos, ids, np.array([3])).tolist() == [True, False, False]
    # edge: a UAV exactly at R_eff is not detected (|p - p_i| < R_eff)
    pos2 = np.array([[0.0, 6000.0], [0.0, 9000.0], [0.0, 7000.0]])
    assert detected(sc, pos2, ids, np.array([3])).tolist() == [False, False, False]


def test_tracking_error_stats() -> None:
    # T = 2, n = 2; errors: k0 UAV1 (3, 4) -> 5, UAV2 10 east -> 10;
    # k1 UAV1 not in formation (NaN desired), UAV2 20 north -> 20
    north = [[0.0, 1000.0], [0.0, 1000.0]]
    des = np.full((2, 2, 4), np.nan)
    des[0, 0, :2] = (3.0, 4.0)
    des[0, 1, :2] = (1000.0, -10.0)
    des[1, 1, :2] = (1020.0, 0.0)
    rep = compute_report(record(north, desired=des, timeline=TIMELINE), scenario(n_vehicles=2),
                         "pso")
    # values [5, 10, 20]: median 10; p95 = 10 + 0.9 * 10 = 19 (linear); max 20
    assert rep["tracking_error_m"] == pytest.approx({"p50": 10.0, "p95": 19.0, "max": 20.0})


def test_tracking_error_skips_dead_vehicles() -> None:
    north = [[0.0, 1000.0]]
    des = np.zeros((1, 2, 4))
    des[0, 0, :2] = (0.0, 30.0)
    des[0, 1, :2] = (1000.0, 5.0)
    alive = np.array([[True, False]])
    rep = compute_report(record(north, desired=des, alive=alive, timeline=TIMELINE),
                         scenario(n_vehicles=2), "pso")
    assert rep["tracking_error_m"]["max"] == pytest.approx(30.0)
    assert rep["tracking_error_m"]["p50"] == pytest.approx(30.0)


def test_fsm_timeline_names_from_record_timeline() -> None:
    rep = compute_report(record(PAIRS, timeline=TIMELINE), scenario(), "pso")
    assert rep["fsm_timeline"] == [
        {"t_s": 0.0, "from": "S1", "to": "S2", "event": "I1"},
        {"t_s": 2.0, "from": "S2", "to": "S3", "event": "I2"},
    ]


def test_fsm_timeline_derived_from_agents() -> None:
    # majority state per step: k0 S1, k1 S2, k2 S3 (2 of 3), k3 S3
    fsm_state = [[S1, S1, S1], [S2, S2, S2], [S2, S3, S3], [S3, S3, S3]]
    trs = [Transition(1.0, u, S1, S2, I1) for u in (1, 2, 3)]
    trs += [Transition(2.0, u, S2, S3, I2) for u in (2, 3)]
    trs += [Transition(3.0, 1, S2, S3, I2)]
    rec = record(PAIRS, fsm_state=fsm_state, transitions=trs, timeline=[])
    rep = compute_report(rec, scenario("all_pairs"), "pso")
    assert rep["fsm_timeline"] == [
        {"t_s": 1.0, "from": "S1", "to": "S2", "event": "I1"},
        {"t_s": 2.0, "from": "S2", "to": "S3", "event": "I2"},
    ]
    # the derived first S3 (t = 2) starts the comm count: k3's 3 pairs
    assert rep["comm_violations"] == 3


def test_fsm_timeline_two_step_chain() -> None:
    # S5 -I4-> S2 -I2-> S3 made by every agent in the same step (paper Table 5 at 73 s)
    fsm_state = [[S5, S5], [S3, S3]]
    trs = [t for u in (1, 2) for t in (Transition(1.0, u, S5, S2, I4),
                                       Transition(1.0, u, S2, S3, I2))]
    rec = record([[0.0, 1000.0], [0.0, 1000.0]], fsm_state=fsm_state, transitions=trs,
                 timeline=[])
    rep = compute_report(rec, scenario(n_vehicles=2), "pso")
    # the initial S1 -> S5 at k0 has no recorded transition: a "merge" entry
    assert rep["fsm_timeline"] == [
        {"t_s": 0.0, "from": "S1", "to": "S5", "event": "merge"},
        {"t_s": 1.0, "from": "S5", "to": "S2", "event": "I4"},
        {"t_s": 1.0, "from": "S2", "to": "S3", "event": "I2"},
    ]


def test_json_ready_turns_non_finite_into_null_and_keeps_the_rest() -> None:
    import json

    rep = {"a": math.nan, "b": [1.5, math.inf, {"c": -math.inf}], "d": (np.float64("nan"), 2),
           "e": "x", "f": 3, "g": None, "h": True}
    out = json_ready(rep)
    assert out == {"a": None, "b": [1.5, None, {"c": None}], "d": [None, 2], "e": "x", "f": 3,
                   "g": None, "h": True}
    json.dumps(out, allow_nan=False)  # strict JSON now
    assert math.isnan(rep["a"])  # the input is left as it was
