"""formation_core.scenario: the shipped paper scenario, and every validation error.

Every error must be ONE line "FILE: dotted.key: what is wrong" (INTERFACES.md, CONTRIBUTING.md).
The validation cases mutate a small, valid scenario written out here (independent of the
shipped files, which other engineers edit), and assert on the dotted key of the message.
"""

from __future__ import annotations

import copy
import math
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from formation_core.errors import ScenarioError
from formation_core.scenario import Scenario, load_scenario, parse_scenario

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "scenarios" / "paper.toml"
SRC = "bad.toml"

# A small valid scenario: two UAVs, three slots, one threat of each kind, an event, and every
# optional table, so that each table and each array-of-tables can be broken in turn.
BASE: dict[str, Any] = {
    "scenario": {"name": "t", "duration_s": 20.0, "dt_s": 1.0, "seed": 3},
    "origin": {"lat_deg": 47.0, "lon_deg": 8.0, "alt_m": 500.0},
    "limits": {
        "v_min_mps": 100.0, "v_max_mps": 200.0, "dv_max_mps2": 20.0,
        "dheading_max_dps": 5.0, "alpha_v": 2.0, "alpha_heading": 2.0,
        "heading_min_deg": 80.0, "heading_max_deg": 110.0,
    },
    "formation": {
        "d_safe_m": 500.0, "d_com_m": 2000.0, "comm": "connected",
        "slots": [
            {"right_m": 0.0, "forward_m": 1000.0},
            {"right_m": 500.0, "forward_m": 0.0},
            {"right_m": -500.0, "forward_m": 0.0},
        ],
    },
    "reference": {
        "east_m": 0.0, "north_m": 0.0, "heading_deg": 90.0,
        "segments": [
            {"until_s": 10.0, "speed_mps": 150.0, "turn_rate_dps": 0.0},
            {"until_s": 20.0, "speed_mps": 150.0, "turn_rate_dps": 1.0},
        ],
    },
    "vehicles": [
        {"id": 1, "east_m": 0.0, "north_m": 0.0, "speed_mps": 150.0, "heading_deg": 90.0},
        {"id": 2, "east_m": 0.0, "north_m": 800.0, "speed_mps": 150.0, "heading_deg": 90.0},
    ],
    "threats": {
        "ewr": [{"east_m": 1e4, "north_m": 0.0, "range_m": 2000.0, "jam_m": 100.0,
                 "sense_range_m": 2500.0}],
        "adr": [{"east_m": 2e4, "north_m": 0.0, "range_m": 2000.0, "beam_deg": 10.0,
                 "jam_m": 100.0, "sense_range_m": 2500.0}],
        "nfz": [
            {"east_m": 5000.0, "north_m": 3000.0, "radius_m": 400.0},
            {"polygon_m": [[0.0, 5000.0], [100.0, 5000.0], [100.0, 5100.0]]},
        ],
    },
    "events": [{"t_s": 0.0, "event": "form"}, {"t_s": 5.0, "event": "leave", "id": 2}],
    "dmpc": {"horizon": 6, "optimizer": "pso", "particles": 10, "iterations": 20},
    "fsm": {"position_tolerance_m": 100.0},
    "network": {"latency_ms": 5.0, "loss": 0.1,
                "blackouts": [{"start_s": 1.0, "end_s": 2.0, "id": 1, "peer": 2}]},
}


def mutated(change: Callable[[dict[str, Any]], Any]) -> dict[str, Any]:
    d = copy.deepcopy(BASE)
    change(d)
    return d


def error_of(change: Callable[[dict[str, Any]], Any]) -> str:
    """The one-line message parse_scenario raises for the mutated base scenario."""
    with pytest.raises(ScenarioError) as info:
        parse_scenario(mutated(change), SRC)
    msg = str(info.value)
    assert "\n" not in msg, msg
    assert msg.startswith(f"{SRC}: "), msg
    return msg


def assert_key(msg: str, key: str) -> None:
    """The message names exactly this dotted key in the "FILE: key: what" position."""
    assert msg.startswith(f"{SRC}: {key}: "), msg
    assert len(msg) > len(f"{SRC}: {key}: "), msg  # and says what is wrong


def setp(path: str, value: Any) -> Callable[[dict[str, Any]], None]:
    """Setter for a dotted path with [i] indices, e.g. "threats.nfz[1].polygon_m"."""

    def change(d: dict[str, Any]) -> None:
        node: Any = d
        parts = path.replace("]", "").replace("[", ".").split(".")
        for p in parts[:-1]:
            node = node[int(p)] if p.isdigit() else node[p]
        last = parts[-1]
        if last.isdigit():
            node[int(last)] = value
        else:
            node[last] = value

    return change


def delp(path: str) -> Callable[[dict[str, Any]], None]:
    def change(d: dict[str, Any]) -> None:
        node: Any = d
        parts = path.replace("]", "").replace("[", ".").split(".")
        for p in parts[:-1]:
            node = node[int(p)] if p.isdigit() else node[p]
        del node[parts[-1]]

    return change


# --------------------------------------------------------------------------- valid input


def test_base_scenario_is_valid() -> None:
    sc = parse_scenario(copy.deepcopy(BASE), SRC)
    assert isinstance(sc, Scenario)
    assert sc.source == SRC
    assert sc.ids == (1, 2)
    assert sc.steps == 20  # 20 s / 1 s
    assert sc.limits.heading_min_deg == 80.0 and sc.limits.heading_max_deg == 110.0
    assert sc.formation.comm == "connected"
    assert len(sc.formation.slots) == 3
    # radius: largest slot distance = max(1000, 500, 500) = 1000
    assert sc.formation.radius_m == pytest.approx(1000.0)
    assert sc.nfz[0].radius_m == 400.0 and sc.nfz[0].polygon_m is None
    # right triangle (0,5000) (100,5000) (100,5100): the enclosing circle is on the hypotenuse,
    # centre (50, 5050), radius sqrt(50^2 + 50^2) = 70.7107
    assert sc.nfz[1].east_m == pytest.approx(50.0)
    assert sc.nfz[1].north_m == pytest.approx(5050.0)
    assert sc.nfz[1].radius_m == pytest.approx(math.sqrt(5000.0))
    assert sc.events[1].event == "leave" and sc.events[1].id == 2
    assert sc.dmpc.optimizer == "pso" and sc.dmpc.horizon == 6
    assert sc.network.blackouts[0].peer == 2
    assert sc.fsm.position_tolerance_m == 100.0


def test_optional_tables_and_keys_may_be_absent() -> None:
    def strip(d: dict[str, Any]) -> None:
        for k in ("threats", "events", "dmpc", "fsm", "network"):
            del d[k]
        del d["limits"]["heading_min_deg"], d["limits"]["heading_max_deg"]
        del d["scenario"]["seed"]

    sc = parse_scenario(mutated(strip), SRC)
    assert sc.ewr == () and sc.adr == () and sc.nfz == () and sc.events == ()
    assert sc.limits.heading_min_deg is None and sc.limits.heading_max_deg is None
    assert sc.dmpc.optimizer == "rqpso"  # the paper's settings by default
    assert sc.dmpc.particles == 20 and sc.dmpc.iterations == 400
    assert sc.dmpc.d_low == 0.0004 and sc.dmpc.mutation_l == 0.000012


def test_integer_is_accepted_for_a_number() -> None:
    sc = parse_scenario(mutated(setp("limits.v_max_mps", 200)), SRC)
    assert sc.limits.v_max_mps == 200.0 and isinstance(sc.limits.v_max_mps, float)


# --------------------------------------------------------------------------- the paper


@pytest.fixture(scope="module")
def paper() -> Scenario:
    return load_scenario(PAPER)


def test_paper_reference_and_limits(paper: Scenario) -> None:
    # MODEL.md §8 / Table 2: from (east 2.8 km, north 8.2 km), heading 90 deg, 152 m/s, 200 s
    r = paper.reference
    assert (r.east_m, r.north_m, r.heading_deg) == (2800.0, 8200.0, 90.0)
    assert paper.duration_s == 200.0
    assert all(s.speed_mps == 152.0 and s.turn_rate_dps == 0.0 for s in r.segments)
    assert r.segments[-1].until_s >= 200.0
    lim = paper.limits  # Table 1
    assert (lim.v_min_mps, lim.v_max_mps) == (100.0, 200.0)
    assert (lim.heading_min_deg, lim.heading_max_deg) == (80.0, 110.0)
    assert lim.dv_max_mps2 == 20.0 and lim.dheading_max_dps == 5.0
    f = paper.formation
    assert (f.d_safe_m, f.d_com_m, f.comm) == (500.0, 2000.0, "connected")


def test_paper_vehicles_table3(paper: Scenario) -> None:
    # Table 3 in km, (x, y) = (east, north): UAV1 (3.8, 8.2), UAV2 (2.8, 7.7), UAV3 (2.8, 8.7),
    # UAV4 (1.8, 7.2), UAV5 (1.8, 9.2), all at 152 m/s heading 90 deg
    expected = {1: (3800.0, 8200.0), 2: (2800.0, 7700.0), 3: (2800.0, 8700.0),
                4: (1800.0, 7200.0), 5: (1800.0, 9200.0)}
    assert paper.ids == (1, 2, 3, 4, 5)
    for v in paper.vehicles:
        assert (v.east_m, v.north_m) == pytest.approx(expected[v.id])
        assert v.speed_mps == 152.0 and v.heading_deg == 90.0


def test_paper_slots_table4(paper: Scenario) -> None:
    # Table 4 (x_dr, y_dr) = (right, forward) in km:
    # (0, 1/sin 60) = (0, 1.1547); (0.5, 0.5/sin 30) = (0.5, 1.0); (-0.5, 1.0);
    # (1, -0.5/cos 30) = (1, -0.57735); (-1, -0.57735)
    expected = [(0.0, 1154.7005), (500.0, 1000.0), (-500.0, 1000.0),
                (1000.0, -577.3503), (-1000.0, -577.3503)]
    got = [(s.right_m, s.forward_m) for s in paper.formation.slots]
    assert got == [pytest.approx(e, abs=0.01) for e in expected]
    # formation radius = UAV1's slot distance 1154.7 m (MODEL.md §8: 1.155 km);
    # the others: hypot(500, 1000) = 1118.03, hypot(1000, 577.35) = 1154.70
    assert paper.formation.radius_m == pytest.approx(1154.70, abs=0.01)


def test_paper_threats_table1(paper: Scenario) -> None:
    (ewr,) = paper.ewr
    assert (ewr.east_m, ewr.north_m, ewr.range_m) == (30000.0, 20000.0, 20000.0)
    (adr,) = paper.adr
    assert (adr.east_m, adr.north_m, adr.range_m, adr.beam_deg) == (32000.0, 18000.0,
                                                                      12000.0, 10.0)
    # sense ranges >= R_max (MODEL.md §4/§8)
    assert ewr.sense_range_m >= ewr.range_m and adr.sense_range_m >= adr.range_m
    z1, z2 = paper.nfz
    # NFZ 1: the square (12..18, 12..18) km: centre (15, 15) km, radius = half the diagonal
    # = sqrt(3^2 + 3^2) km = 4.2426 km
    assert (z1.east_m, z1.north_m) == pytest.approx((15000.0, 15000.0), abs=1e-6)
    assert z1.radius_m == pytest.approx(4242.6407, abs=1e-3)
    assert z1.radius_m == pytest.approx(4243.0, abs=0.5)
    # NFZ 2: rectangle east 25..35, north 5..25 km: centre (30, 15) km, radius
    # sqrt(5^2 + 10^2) km = 11.1803 km
    assert (z2.east_m, z2.north_m) == pytest.approx((30000.0, 15000.0), abs=1e-6)
    assert z2.radius_m == pytest.approx(11180.3399, abs=1e-3)
    assert z1.polygon_m is not None and len(z1.polygon_m) == 4


def test_paper_form_event(paper: Scenario) -> None:
    assert any(e.event == "form" and e.t_s == 0.0 for e in paper.events)


def test_every_shipped_scenario_loads() -> None:
    files = sorted((REPO / "scenarios").glob("*.toml"))
    assert PAPER in files
    for f in files:
        assert load_scenario(f).source == str(f)  # as given, as in read errors


# --------------------------------------------------------------------------- unknown keys

TABLES = ("scenario", "origin", "limits", "formation", "reference", "threats", "dmpc", "fsm",
          "network")
ENTRIES = ("formation.slots[1]", "reference.segments[0]", "vehicles[1]", "threats.ewr[0]",
           "threats.adr[0]", "threats.nfz[0]", "threats.nfz[1]", "events[1]",
           "network.blackouts[0]")


def test_unknown_top_level_key() -> None:
    assert_key(error_of(setp("scenaro", {"name": "typo"})), "scenaro")


@pytest.mark.parametrize("table", TABLES)
def test_unknown_key_in_table(table: str) -> None:
    msg = error_of(setp(f"{table}.colour_typo", 1.0))
    assert_key(msg, f"{table}.colour_typo")
    assert "unknown" in msg


@pytest.mark.parametrize("entry", ENTRIES)
def test_unknown_key_in_array_of_tables_entry(entry: str) -> None:
    msg = error_of(setp(f"{entry}.colour_typo", 1.0))
    assert_key(msg, f"{entry}.colour_typo")
    assert "unknown" in msg


# --------------------------------------------------------------------------- missing


@pytest.mark.parametrize("table", ["scenario", "origin", "limits", "formation", "reference"])
def test_missing_required_table(table: str) -> None:
    msg = error_of(delp(table))
    assert_key(msg, table)
    assert "missing" in msg


@pytest.mark.parametrize(
    "key",
    [
        "scenario.name", "scenario.duration_s", "scenario.dt_s",
        "origin.lat_deg", "origin.lon_deg", "origin.alt_m",
        "limits.v_min_mps", "limits.v_max_mps", "limits.dv_max_mps2",
        "limits.dheading_max_dps", "limits.alpha_v", "limits.alpha_heading",
        "formation.d_safe_m", "formation.d_com_m", "formation.comm",
        "formation.slots[0].right_m", "formation.slots[2].forward_m",
        "reference.east_m", "reference.north_m", "reference.heading_deg",
        "reference.segments[1].until_s", "reference.segments[0].speed_mps",
        "reference.segments[0].turn_rate_dps",
        "vehicles[0].id", "vehicles[1].east_m", "vehicles[0].north_m",
        "vehicles[0].speed_mps", "vehicles[0].heading_deg",
        "threats.ewr[0].range_m", "threats.ewr[0].jam_m", "threats.ewr[0].sense_range_m",
        "threats.ewr[0].east_m", "threats.adr[0].beam_deg", "threats.adr[0].north_m",
        "threats.nfz[0].radius_m", "threats.nfz[0].east_m",
        "events[0].t_s", "events[1].event",
        "network.blackouts[0].start_s", "network.blackouts[0].end_s",
    ],
)
def test_missing_required_key(key: str) -> None:
    msg = error_of(delp(key))
    assert_key(msg, key)
    assert "missing" in msg


@pytest.mark.parametrize("key", ["formation.slots", "reference.segments"])
def test_missing_required_array(key: str) -> None:
    assert_key(error_of(delp(key)), key)


def test_no_vehicles() -> None:
    assert_key(error_of(delp("vehicles")), "vehicles")
    assert_key(error_of(setp("vehicles", [])), "vehicles")


@pytest.mark.parametrize("key", ["formation.slots", "reference.segments"])
def test_empty_arrays(key: str) -> None:
    assert_key(error_of(setp(key, [])), key)


# --------------------------------------------------------------------------- wrong types


@pytest.mark.parametrize(
    "key",
    ["scenario.duration_s", "limits.v_max_mps", "formation.d_safe_m", "reference.east_m",
     "vehicles[0].north_m", "threats.ewr[0].range_m", "threats.nfz[0].radius_m",
     "formation.slots[1].right_m", "events[0].t_s", "fsm.nfz_lookahead_m",
     "network.latency_ms", "dmpc.q_pos"],
)
def test_string_for_number(key: str) -> None:
    msg = error_of(setp(key, "150"))
    assert_key(msg, key)
    assert "number" in msg


@pytest.mark.parametrize(
    "key",
    ["scenario.dt_s", "limits.v_min_mps", "formation.d_com_m", "vehicles[1].speed_mps",
     "threats.adr[0].beam_deg", "fsm.position_tolerance_m", "dmpc.margin_m"],
)
def test_bool_for_number(key: str) -> None:
    msg = error_of(setp(key, True))
    assert_key(msg, key)
    assert "number" in msg


@pytest.mark.parametrize(
    "key, value",
    [("scenario.seed", 1.5), ("scenario.seed", 1.0), ("vehicles[0].id", 1.0),
     ("dmpc.horizon", 8.0), ("dmpc.particles", 20.5), ("dmpc.iterations", "400"),
     ("events[1].id", 2.0), ("network.blackouts[0].id", 1.0), ("scenario.seed", True)],
)
def test_non_integer_for_integer(key: str, value: Any) -> None:
    msg = error_of(setp(key, value))
    assert_key(msg, key)
    assert "integer" in msg


@pytest.mark.parametrize(
    "key, value",
    [("scenario.name", 5), ("formation.comm", True), ("events[0].event", 1),
     ("dmpc.optimizer", 2), ("dmpc.warm_start", 1)],
)
def test_wrong_type_for_string_or_bool(key: str, value: Any) -> None:
    assert_key(error_of(setp(key, value)), key)


@pytest.mark.parametrize("table", ["limits", "scenario", "dmpc", "threats", "network"])
def test_scalar_for_table(table: str) -> None:
    msg = error_of(setp(table, 5))
    assert_key(msg, table)
    assert "table" in msg


@pytest.mark.parametrize("key", ["vehicles", "threats.ewr", "formation.slots",
                                 "reference.segments", "events", "network.blackouts"])
def test_table_for_array_of_tables(key: str) -> None:
    msg = error_of(setp(key, {"id": 1}))
    assert_key(msg, key)
    assert "array" in msg


@pytest.mark.parametrize("entry", ["vehicles[0]", "threats.nfz[0]", "formation.slots[0]"])
def test_scalar_for_array_entry(entry: str) -> None:
    assert_key(error_of(setp(entry, 5)), entry)


@pytest.mark.parametrize("key", ["limits.v_max_mps", "reference.north_m", "origin.alt_m"])
def test_non_finite_number(key: str) -> None:
    assert_key(error_of(setp(key, math.nan)), key)
    assert_key(error_of(setp(key, math.inf)), key)


# --------------------------------------------------------------------------- impossible values


def test_v_max_below_v_min() -> None:
    def change(d: dict[str, Any]) -> None:
        d["limits"]["v_min_mps"] = 180.0
        d["limits"]["v_max_mps"] = 170.0

    assert_key(error_of(change), "limits.v_max_mps")


@pytest.mark.parametrize("d_com", [500.0, 499.0])
def test_d_com_not_above_d_safe(d_com: float) -> None:
    assert_key(error_of(setp("formation.d_com_m", d_com)), "formation.d_com_m")


@pytest.mark.parametrize(
    "key, value",
    [
        ("scenario.duration_s", 0.0), ("scenario.dt_s", -1.0), ("scenario.seed", -1),
        ("origin.lat_deg", 91.0), ("origin.lon_deg", -181.0),
        ("limits.v_min_mps", -1.0), ("limits.dv_max_mps2", 0.0),
        ("limits.dheading_max_dps", -5.0), ("limits.alpha_v", 0.5),
        ("formation.d_safe_m", -500.0),
        ("formation.comm", "mesh"),
        ("reference.heading_deg", 400.0),
        ("reference.segments[0].speed_mps", 250.0),  # outside [v_min, v_max]
        ("reference.segments[1].until_s", 10.0),  # not after the previous segment
        ("vehicles[0].speed_mps", 90.0),  # below v_min
        ("vehicles[0].id", 0), ("vehicles[1].id", 255),
        ("threats.ewr[0].range_m", -2000.0), ("threats.ewr[0].range_m", 0.0),
        ("threats.ewr[0].jam_m", -1.0),
        ("threats.adr[0].range_m", -1.0), ("threats.adr[0].jam_m", -100.0),
        ("threats.adr[0].beam_deg", 0.0), ("threats.adr[0].beam_deg", 360.0),
        ("threats.nfz[0].radius_m", -400.0), ("threats.nfz[0].radius_m", 0.0),
        ("events[0].t_s", -1.0), ("events[0].event", "explode"),
        ("dmpc.horizon", 0), ("dmpc.horizon", 61), ("dmpc.particles", 1),
        ("dmpc.margin_m", -1.0), ("dmpc.optimizer", "ga"), ("dmpc.diversity", "z"),
        ("dmpc.physics_dt_s", 2.0),  # > dt_s
        ("fsm.position_tolerance_m", -1.0),
        ("network.loss", 1.5), ("network.latency_ms", -1.0),
        ("network.blackouts[0].id", 9), ("network.blackouts[0].peer", 9),
    ],
)
def test_impossible_value(key: str, value: Any) -> None:
    assert_key(error_of(setp(key, value)), key)


def test_unknown_optimizer_message() -> None:
    msg = error_of(setp("dmpc.optimizer", "genetic"))
    assert_key(msg, "dmpc.optimizer")
    assert "genetic" in msg and "rqpso" in msg


@pytest.mark.parametrize("key", ["threats.ewr[0].sense_range_m", "threats.adr[0].sense_range_m"])
def test_sense_range_below_range(key: str) -> None:
    assert_key(error_of(setp(key, 1999.0)), key)


def test_duplicate_vehicle_ids() -> None:
    msg = error_of(setp("vehicles[1].id", 1))
    assert_key(msg, "vehicles[1].id")
    assert "duplicate" in msg


def test_more_vehicles_than_slots() -> None:
    def change(d: dict[str, Any]) -> None:
        for vid in (3, 4):
            d["vehicles"].append({"id": vid, "east_m": 0.0, "north_m": 2000.0 * vid,
                                  "speed_mps": 150.0, "heading_deg": 90.0})

    msg = error_of(change)
    assert_key(msg, "vehicles")
    assert "4" in msg and "3" in msg


@pytest.mark.parametrize("event", ["leave", "join"])
def test_leave_join_without_id(event: str) -> None:
    msg = error_of(setp("events[1]", {"t_s": 5.0, "event": event}))
    assert_key(msg, "events[1].id")


def test_event_with_unknown_id() -> None:
    msg = error_of(setp("events[1].id", 7))
    assert_key(msg, "events[1].id")
    assert "7" in msg


@pytest.mark.parametrize(
    "key, polygon",
    [
        ("threats.nfz[1].polygon_m", [[0.0, 0.0], [1.0, 1.0]]),  # fewer than 3 vertices
        ("threats.nfz[1].polygon_m", []),
        ("threats.nfz[1].polygon_m", "square"),  # not an array
        ("threats.nfz[1].polygon_m[1]", [[0.0, 0.0], [1.0], [2.0, 0.0]]),  # not a pair
        ("threats.nfz[1].polygon_m[2]", [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0, 1.0]]),
        ("threats.nfz[1].polygon_m[0]", [["a", 0.0], [1.0, 0.0], [1.0, 1.0]]),
        ("threats.nfz[1].polygon_m[1]", [[0.0, 0.0], [True, 0.0], [1.0, 1.0]]),
        ("threats.nfz[1].polygon_m[1]", [[0.0, 0.0], 5.0, [1.0, 1.0]]),
    ],
)
def test_bad_polygon(key: str, polygon: Any) -> None:
    assert_key(error_of(setp("threats.nfz[1].polygon_m", polygon)), key)


@pytest.mark.parametrize("bad", [math.inf, math.nan])
def test_polygon_vertex_must_be_finite(bad: float) -> None:
    poly = [[0.0, 0.0], [bad, 0.0], [1.0, 1.0]]
    assert_key(error_of(setp("threats.nfz[1].polygon_m", poly)), "threats.nfz[1].polygon_m[1]")


def test_degenerate_polygon_of_zero_radius() -> None:
    poly = [[10.0, 10.0], [10.0, 10.0], [10.0, 10.0]]
    msg = error_of(setp("threats.nfz[1].polygon_m", poly))
    assert msg.startswith(f"{SRC}: threats.nfz[1].polygon_m"), msg


@pytest.mark.parametrize("key", ["east_m", "north_m", "radius_m"])
def test_polygon_plus_circle_keys(key: str) -> None:
    msg = error_of(setp(f"threats.nfz[1].{key}", 100.0))
    assert_key(msg, f"threats.nfz[1].{key}")
    assert "polygon_m" in msg


@pytest.mark.parametrize("end", [1.0, 0.5])
def test_blackout_end_not_after_start(end: float) -> None:
    assert_key(error_of(setp("network.blackouts[0].end_s", end)), "network.blackouts[0].end_s")


def test_blackout_peer_without_id() -> None:
    assert_key(error_of(delp("network.blackouts[0].id")), "network.blackouts[0].peer")


@pytest.mark.parametrize("given, missing", [("heading_min_deg", "heading_max_deg"),
                                            ("heading_max_deg", "heading_min_deg")])
def test_heading_bounds_given_singly(given: str, missing: str) -> None:
    msg = error_of(delp(f"limits.{missing}"))
    # the message names one of the two keys of the pair
    assert msg.startswith((f"{SRC}: limits.{missing}: ", f"{SRC}: limits.{given}: ")), msg
    assert "heading_min_deg" in msg and "heading_max_deg" in msg


@pytest.mark.parametrize("lo, hi", [(110.0, 80.0), (80.0, 80.0), (-180.0, 180.0)])
def test_heading_bounds_empty_or_full(lo: float, hi: float) -> None:
    def change(d: dict[str, Any]) -> None:
        d["limits"]["heading_min_deg"] = lo
        d["limits"]["heading_max_deg"] = hi

    msg = error_of(change)
    assert msg.startswith((f"{SRC}: limits.heading_max_deg: ",
                           f"{SRC}: limits.heading_min_deg: ")), msg


# --------------------------------------------------------------------------- files


def write(tmp_path: Path, text: str | bytes, name: str = "s.toml") -> Path:
    p = tmp_path / name
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_text(text, encoding="utf-8")
    return p


def load_error(path: Path) -> str:
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    msg = str(info.value)
    assert "\n" not in msg, msg
    assert path.name in msg, msg
    return msg


def test_load_validation_error_names_file_and_key(tmp_path: Path) -> None:
    text = PAPER.read_text(encoding="utf-8").replace("d_safe_m = 500.0", "d_safe_m = -500.0")
    assert "d_safe_m = -500.0" in text
    path = write(tmp_path, text, "broken.toml")
    msg = load_error(path)
    assert msg.startswith(f"{path}: formation.d_safe_m: "), msg  # the path as given


def test_bad_toml_syntax(tmp_path: Path) -> None:
    msg = load_error(write(tmp_path, "[scenario\nname = 1\n"))
    assert "TOML" in msg


def test_duplicate_toml_key_is_a_syntax_error(tmp_path: Path) -> None:
    load_error(write(tmp_path, '[scenario]\nname = "a"\nname = "b"\n'))


def test_missing_file(tmp_path: Path) -> None:
    load_error(tmp_path / "nope.toml")


def test_directory_is_unreadable(tmp_path: Path) -> None:
    d = tmp_path / "dir.toml"
    d.mkdir()
    load_error(d)


def test_non_utf8_file(tmp_path: Path) -> None:
    load_error(write(tmp_path, b'[scenario]\nname = "\xff\xfe"\n'))


def test_unknown_key_with_newline_still_one_line(tmp_path: Path) -> None:
    text = PAPER.read_text(encoding="utf-8").replace(
        "[limits]", '[limits]\n"typo\\nsecond" = 1', 1)
    path = write(tmp_path, text, "nl.toml")
    msg = load_error(path)
    assert msg.startswith(f"{path}: limits.")


def test_cli_sim_bad_file_exits_2_with_one_line(tmp_path: Path) -> None:
    text = PAPER.read_text(encoding="utf-8").replace("v_max_mps = 200.0", 'v_max_mps = "fast"')
    assert 'v_max_mps = "fast"' in text
    bad = write(tmp_path, text, "badcli.toml")
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "formation_sitl_cli", "sim", str(bad), "--out", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "badcli.toml" in lines[0] and "limits.v_max_mps" in lines[0], lines[0]
    assert not (out / "report.json").exists()


def _in_table(table: str, key: str, value: Any) -> Callable[[dict[str, Any]], None]:
    def change(d: dict[str, Any]) -> None:
        d.setdefault(table, {})[key] = value

    return change


@pytest.mark.parametrize(("table", "key", "value"), [
    ("scenario", "duration_s", 1e300),  # np.full of 1e300 steps: an error, not a traceback
    ("scenario", "duration_s", 0.3),  # under one step of dt_s = 1: a run of nothing
    ("scenario", "duration_s", 200.6),  # not a whole number of steps: not silently 201 s
    ("scenario", "dt_s", 1e-300),  # not blamed on dmpc.physics_dt_s
    ("dmpc", "particles", 100_000_000_000),
    ("dmpc", "particles", 9223372036854775807),
    ("dmpc", "iterations", 10_000_000_000_000),
    ("dmpc", "physics_dt_s", 1e-9),  # a billion plant steps per control step
    ("fsm", "plan_timeout_s", 0.0),  # everyone leaves every step
    ("fsm", "plan_timeout_s", 0.5),  # under one publication period (dt_s = 1)
])
def test_values_that_cannot_make_a_run_name_their_key(table: str, key: str,
                                                       value: Any) -> None:
    assert_key(error_of(_in_table(table, key, value)), f"{table}.{key}")


def test_bounds_admit_the_edges() -> None:
    edges = [("dmpc", "particles", 10_000), ("dmpc", "iterations", 100_000),
             ("dmpc", "physics_dt_s", 0.001), ("fsm", "plan_timeout_s", 1.0),
             ("scenario", "duration_s", 1.0)]
    for table, key, value in edges:
        sc = parse_scenario(mutated(_in_table(table, key, value)), SRC)
        assert getattr(sc if table == "scenario" else getattr(sc, table), key) == value
