"""A ground station's mission as the formation's reference (formation_core/mission.py):
`[reference] plan = FILE` with a QGC WPL 110 or `.plan` file (tests/data), the leader's path
through its waypoints, what is refused (with the mission protocol's result), `check`'s legs,
and `sim` flying it (lockstep `up` bit for bit the same).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_sitl_e2e import run_sim

from formation_core import mission as ms
from formation_core.errors import ScenarioError
from formation_core.geometry import ned_to_geodetic
from formation_core.reference import mission_reference
from formation_core.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"
MISSION = DATA / "mission.toml"
WPL, PLAN = DATA / "three_waypoints.waypoints", DATA / "three_waypoints.plan"
LAT0, LON0 = 47.397742, 8.545594


def scenario_with(tmp_path: Path, **reference: str) -> Path:
    """mission.toml with its [reference]'s plan (and more keys) replaced."""
    text = MISSION.read_text().replace('plan = "three_waypoints.waypoints"',
                                       "\n".join(f"{k} = {v}" for k, v in reference.items()))
    path = tmp_path / "mission.toml"
    path.write_text(text)
    return path


def wpl(tmp_path: Path, rows: list[tuple[int, int, list[float], float, float]]) -> Path:
    """A WPL 110 file: home, then (frame, command, params, north_m, east_m) rows."""
    lines = ["QGC WPL 110", f"0\t1\t0\t16\t0\t0\t0\t0\t{LAT0}\t{LON0}\t800\t1"]
    for i, (frame, cmd, p, n, e) in enumerate(rows, 1):
        lat, lon = ned_to_geodetic(LAT0, LON0, n, e)
        lines.append("\t".join(map(str, [i, 0, frame, cmd, *p, float(lat), float(lon), 200, 1])))
    path = tmp_path / "m.waypoints"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_a_wpl_file_and_a_qgc_plan_of_the_same_waypoints_give_one_reference(tmp_path):
    a = load_scenario(MISSION).reference
    b = load_scenario(scenario_with(tmp_path, plan=json.dumps(str(PLAN)))).reference
    assert a.segments == b.segments and a.reached_s == b.reached_s
    assert [(round(w.north_m), round(w.east_m)) for w in a.waypoints] == [
        (9000, 1500), (15000, 7000), (15000, 16000)]
    assert a.reached_s[0] < a.reached_s[1] < a.reached_s[2] < 200.0


def test_the_leader_passes_each_waypoint_in_order_within_its_acceptance_radius() -> None:
    sc = load_scenario(MISSION)
    states = mission_reference(sc, 0.0).states
    when = []
    for w in sc.reference.waypoints:
        d = np.hypot(states[:, 0] - w.north_m, states[:, 1] - w.east_m)
        assert d.min() <= w.accept_m, (w, d.min())
        when.append(int(d.argmin()))
    assert when == sorted(when)
    # its turns stay within what the formation can follow
    lim = sc.limits
    top = ms.turn_rate_limit_rps(lim.v_min_mps, lim.v_max_mps, lim.dheading_max_dps,
                                 sc.formation.radius_m, 150.0)
    assert max(abs(s.turn_rate_dps) for s in sc.reference.segments) <= math.degrees(top) + 1e-9


@pytest.mark.parametrize("rows, result, match", [
    ([(3, 22, [0, 0, 0, 0], 5000.0, 0.0)], ms.MAV_MISSION_UNSUPPORTED, "command 22"),
    ([(1, 16, [0, 0, 0, 0], 5000.0, 0.0)], ms.MAV_MISSION_UNSUPPORTED_FRAME, "frame 1"),
    ([(3, 178, [0, 400, 0, 0], 0.0, 0.0), (3, 16, [0, 0, 0, 0], 5000.0, 0.0)],
     ms.MAV_MISSION_INVALID, "DO_CHANGE_SPEED 400"),
    # right behind the start within a tiny radius: the turn cannot get there
    ([(3, 16, [0, 5, 0, 0], -300.0, 100.0)], ms.MAV_MISSION_INVALID, "cannot be flown"),
])
def test_a_mission_the_formation_cannot_fly_is_refused_with_the_protocols_result(
        tmp_path, rows, result, match):
    path = wpl(tmp_path, rows)
    items = ms.parse_mission_text(path.read_text(), str(path))
    with pytest.raises(ms.MissionError, match=match) as err:
        wps = ms.waypoints(items, LAT0, LON0, 150.0, 90.0, 220.0)
        ms.compile_mission((0.0, 0.0, 0.0), wps, 1.0, 200.0, math.radians(3.9))
    assert err.value.result == result
    # in a scenario: exit 2 with one line naming the key
    scen = scenario_with(tmp_path, plan=json.dumps(path.name))
    p = subprocess.run([sys.executable, "-m", "formation_sitl_cli", "check", str(scen)],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "reference.plan" in p.stderr and match in p.stderr
    assert p.stderr.count("\n") == 1


def test_more_items_than_the_store_holds_is_no_space() -> None:
    items = [ms.MissionItem(i, 3, 16, (0.0, 0.0, 0.0, 0.0), LAT0 + 1e-3 * i, LON0, 0.0)
             for i in range(ms.MAX_ITEMS + 1)]
    with pytest.raises(ms.MissionError) as err:
        ms.waypoints(items, LAT0, LON0, 150.0, 90.0, 220.0)
    assert err.value.result == ms.MAV_MISSION_NO_SPACE


def test_a_course_outside_the_heading_bounds_is_refused() -> None:
    wps = [ms.Waypoint(0.0, -9000.0, 200.0, 150.0, 1)]  # due west
    with pytest.raises(ms.MissionError, match="outside the heading bounds"):
        ms.compile_mission((0.0, 0.0, math.pi / 2), wps, 1.0, 200.0, 0.05, (80.0, 110.0))


@pytest.mark.parametrize("keys, match", [
    ({"plan": '"three_waypoints.waypoints"', "segments":
      "[{ until_s = 200.0, speed_mps = 150.0, turn_rate_dps = 0.0 }]"}, "not both"),
    ({"plan": '"missing.plan"', "speed_mps": "150.0"}, "cannot read"),
    ({"plan": '"three_waypoints.waypoints"', "speed_mps": "500.0"}, "speed_mps"),
])
def test_bad_reference_keys_name_themselves(tmp_path, keys, match) -> None:
    for f in (WPL, PLAN):
        (tmp_path / f.name).write_text(f.read_text())
    text = MISSION.read_text().replace('plan = "three_waypoints.waypoints"\nspeed_mps = 150.0',
                                       "\n".join(f"{k} = {v}" for k, v in keys.items()))
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError, match=match) as err:
        load_scenario(path)
    assert "reference." in str(err.value)


def test_speed_without_a_plan_is_refused(tmp_path) -> None:
    text = (ROOT / "scenarios" / "turns.toml").read_text().replace(
        "heading_deg = 330.0\nsegments", "heading_deg = 330.0\nspeed_mps = 150.0\nsegments", 1)
    path = tmp_path / "t.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError, match=r"reference\.speed_mps: only with plan"):
        load_scenario(path)


def test_check_shows_the_legs() -> None:
    p = subprocess.run([sys.executable, "-m", "formation_sitl_cli", "check", str(MISSION)],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "reference: mission three_waypoints.waypoints, 3 waypoint(s)" in p.stdout
    assert "item 3: north 15000 m, east 16000 m, within 200 m at" in p.stdout


def test_sim_flies_the_mission_and_its_run_directory_keeps_the_file(tmp_path) -> None:
    out = tmp_path / "sim"
    sim = run_sim(MISSION, out)
    assert sim["returncode"] == 0
    rep = sim["report"]
    assert rep["separation_violations"] == 0 and rep["comm_violations"] == 0
    assert (out / WPL.name).read_text() == WPL.read_text()  # the copy of the scenario loads
    from wire.runfile import load_record

    rec = load_record(out / "trajectories.npz")
    sc = load_scenario(out / "scenario.toml")
    for w in sc.reference.waypoints:  # the formation's reference passes each waypoint
        d = np.hypot(rec.reference[:, 0] - w.north_m, rec.reference[:, 1] - w.east_m)
        assert np.nanmin(d) <= w.accept_m


def test_lockstep_up_of_a_qgc_plan_mission_is_sims_run(tmp_path) -> None:
    from test_sitl_e2e import WALL_CLOCK_KEYS, assert_same_record, run_to_end

    from wire.runfile import load_record

    scen = scenario_with(tmp_path, plan=json.dumps(str(PLAN)))
    sim = tmp_path / "sim"
    assert run_sim(scen, sim)["returncode"] == 0
    run = run_to_end(scen, tmp_path / "up")
    assert run.returncode == 0, run.stderr()[-2000:]
    a, b = json.loads((sim / "report.json").read_text()), run.report
    assert {k for k in set(a) | set(b) if a.get(k) != b.get(k)} <= WALL_CLOCK_KEYS
    assert_same_record(sim / "trajectories.npz", load_record(run.out / "trajectories.npz"))
    assert run.leftovers == [], run.leftovers


def test_a_plans_exclusion_geofence_is_a_no_fly_zone_the_formation_avoids(tmp_path) -> None:
    fenced = DATA / "mission_fenced.toml"
    sc = load_scenario(fenced)
    [zone] = sc.nfz
    assert zone.polygon_m is not None and len(zone.polygon_m) == 4
    assert abs(zone.north_m - 4500.0) < 1 and abs(zone.east_m - 750.0) < 1
    out = tmp_path / "sim"
    sim = run_sim(fenced, out)
    assert sim["returncode"] == 0
    rep = sim["report"]
    assert rep["nfz_incursions"] == 0 and rep["separation_violations"] == 0
    assert any(t["event"] == "I3" for t in rep["fsm_timeline"])  # it detoured
    from wire.runfile import load_record

    rec = load_record(out / "trajectories.npz")
    d = np.hypot(rec.states[..., 0] - zone.north_m, rec.states[..., 1] - zone.east_m)
    assert np.nanmin(d) > zone.radius_m


def test_an_inclusion_fence_or_a_malformed_one_is_refused(tmp_path) -> None:
    plan = json.loads((DATA / "three_waypoints_fenced.plan").read_text())
    plan["geoFence"]["polygons"][0]["inclusion"] = True
    text = json.dumps(plan)
    with pytest.raises(ms.MissionError, match="inclusion fence") as err:
        ms.parse_plan_fences(text, LAT0, LON0)
    assert err.value.result == ms.MAV_MISSION_UNSUPPORTED
    plan["geoFence"]["polygons"] = [{"inclusion": False, "polygon": [[LAT0, LON0]]}]
    with pytest.raises(ms.MissionError, match="not QGC's form"):
        ms.parse_plan_fences(json.dumps(plan), LAT0, LON0)
    plan["geoFence"] = {"polygons": [], "circles": [
        {"inclusion": False, "circle": {"center": [LAT0, LON0], "radius": 500.0}}]}
    [z] = ms.parse_plan_fences(json.dumps(plan), LAT0, LON0)
    assert z.polygon_en is None and z.radius_m == 500.0 and abs(z.north_m) < 1e-6
    assert ms.parse_plan_fences(WPL.read_text(), LAT0, LON0) == []  # a WPL file has none
