"""The formation's shape under cooperative jamming (formation_core.jamming), against
hand geometry: a straight eastbound reference, one early-warning radar."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from formation_core.jamming import jammer_stations, radar_keys, within_reach
from formation_core.metrics import radar_hits
from formation_core.scenario import EWR, load_scenario

SCENARIO = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml")


def _one_ewr(north_m: float, east_m: float, jam_m: float = 300.0):  # type: ignore[no-untyped-def]
    radar = EWR(east_m=east_m, north_m=north_m, range_m=20000.0, jam_m=jam_m,
                sense_range_m=25000.0)
    return dataclasses.replace(SCENARIO, ewr=(radar,), adr=())


def test_station_leads_the_most_radar_ward_other_by_the_lead() -> None:
    sc = _one_ewr(north_m=10000.0, east_m=0.0)  # due north of the reference point
    ref = np.array([[0.0, 0.0, 150.0, np.pi / 2]])  # at the origin, heading east
    others = {2: np.array([[300.0, 0.0]]), 4: np.array([[-500.0, 200.0]])}
    st = jammer_stations(sc, ref, others, (("ewr0", 1),), lead_m=800.0)
    # on the line towards the radar, 800 m beyond the front (300 m north)
    np.testing.assert_allclose(st[1], [[1100.0, 0.0]], atol=1e-9)


def test_station_stays_within_the_footprint_the_detours_keep_clear() -> None:
    sc = _one_ewr(north_m=10000.0, east_m=0.0)
    ref = np.array([[0.0, 0.0, 150.0, np.pi / 2]])
    others = {2: np.array([[1500.0, 0.0]])}
    reach = SCENARIO.formation.radius_m + SCENARIO.formation.d_safe_m
    st = jammer_stations(sc, ref, others, (("ewr0", 1),), lead_m=800.0)
    assert np.linalg.norm(st[1][0]) == pytest.approx(reach)
    np.testing.assert_allclose(within_reach(ref[:, :2], np.array([[0.0, 3.0 * reach]]), reach),
                               [[0.0, reach]])


def test_station_shadows_every_other_uav_by_formula_7() -> None:
    """With the jammer at its station, the radar sees nobody; with the jammer left behind
    the others (an unreshaped layout), it sees the one that leads it by more than R_jam."""
    sc = _one_ewr(north_m=15000.0, east_m=8000.0, jam_m=300.0)
    ref = np.array([[0.0, 0.0, 150.0, np.pi / 2]])
    slots = {2: np.array([[500.0, 1000.0]]), 3: np.array([[-500.0, 1000.0]]),
             4: np.array([[1000.0, -577.0]])}
    st = jammer_stations(sc, ref, slots, (("ewr0", 1),), lead_m=800.0)
    ids = np.array([1, 2, 3, 4])
    flown = np.vstack([st[1], slots[2], slots[3], slots[4]])
    assert not radar_hits(sc, "ewr0", flown, ids, 1).any()
    behind = np.vstack([[[-1000.0, -577.0]], slots[2], slots[3], slots[4]])
    assert radar_hits(sc, "ewr0", behind, ids, 1).any()


def test_an_adr_task_gets_no_station() -> None:
    sc = SCENARIO
    ref = np.array([[0.0, 0.0, 150.0, np.pi / 2]])
    st = jammer_stations(sc, ref, {2: np.array([[0.0, 0.0]])}, (("adr0", 1), ("ewr0", 3)),
                         lead_m=800.0)
    assert set(st) == {3}


def test_a_second_ewrs_jammer_falls_back_behind_the_first() -> None:
    a = EWR(east_m=0.0, north_m=10000.0, range_m=20000.0, jam_m=300.0, sense_range_m=2e4)
    b = EWR(east_m=500.0, north_m=10000.0, range_m=20000.0, jam_m=300.0, sense_range_m=2e4)
    sc = dataclasses.replace(SCENARIO, ewr=(a, b), adr=())
    assert radar_keys(sc) == ["ewr0", "ewr1"]
    ref = np.array([[0.0, 0.0, 150.0, np.pi / 2]])
    st = jammer_stations(sc, ref, {3: np.array([[900.0, 0.0]])}, (("ewr0", 1), ("ewr1", 2)),
                         lead_m=800.0)
    u = np.array([1.0, 0.0])
    room = SCENARIO.formation.d_safe_m + SCENARIO.dmpc.margin_m
    assert float(st[2][0] @ u) <= float(st[1][0] @ u) - room + 1e-6


def test_the_strobe_hides_everyone_behind_the_adrs_jammer_by_formula_8() -> None:
    """An ADR task puts the formation in the strobe behind its jammer: within the radar's
    range the radar sees nobody there, while the slots it left are seen; the places keep
    d_safe plus the margins apart, the formation's sides and its centroid."""
    from formation_core.jamming import strobe_places

    sc = SCENARIO
    adr = sc.adr[0]
    # the reference 9 km from the radar (inside its 12 km), flying east past it to the south
    ref = np.array([[adr.north_m - 9000.0, adr.east_m - 2000.0, 150.0, np.pi / 2]])
    ne = {i: body for i, body in zip((1, 2, 3, 4, 5), (
        [0.0, 1154.7], [500.0, 1000.0], [-500.0, 1000.0], [1000.0, -577.4], [-1000.0, -577.4]),
        strict=True)}
    chi = ref[0, 3]
    slots = {i: np.array([[ref[0, 0] + f * np.cos(chi) - r * np.sin(chi),
                           ref[0, 1] + f * np.sin(chi) + r * np.cos(chi)]])
             for i, (r, f) in ne.items()}
    ids = np.array(sorted(slots))
    for jammer in (1, 4):
        places = strobe_places(sc, ref, slots, "adr0", jammer)
        assert set(places) == set(slots)
        flown = np.vstack([places[i] for i in ids])
        assert not radar_hits(sc, "adr0", flown, ids, jammer).any()
        assert radar_hits(sc, "adr0", np.vstack([slots[i] for i in ids]), ids, jammer).any()
        d = np.hypot(*(flown[:, None, :] - flown[None, :, :]).transpose(2, 0, 1))
        assert d[np.triu_indices(len(ids), 1)].min() >= sc.formation.d_safe_m + \
            2 * sc.dmpc.margin_m - 1e-6
        np.testing.assert_allclose(flown.mean(axis=0), ref[0, :2], atol=1e-6)
        # the jammer nearest the radar; the leftmost half of the others by their slots
        # (across the line of sight) fly on its left
        rho = np.hypot(flown[:, 0] - adr.north_m, flown[:, 1] - adr.east_m)
        assert rho[list(ids).index(jammer)] == rho.min()
        def across(origin: np.ndarray, p: np.ndarray) -> float:
            w = np.array([adr.north_m, adr.east_m]) - origin
            return float((p - origin) @ np.array([w[1], -w[0]]) / np.linalg.norm(w))
        others = [int(i) for i in ids if i != jammer]
        by_slot = sorted(others, key=lambda i: -across(ref[0, :2], slots[i][0]))
        on_left = {i for i in others if across(places[jammer][0], places[i][0]) > 1.0}
        assert on_left == set(by_slot[:2]), (jammer, on_left, by_slot)
