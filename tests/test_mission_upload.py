"""Missions uploaded to a member during a run steer the formation (issue 29).

Bytes in, bytes out first: the vehicle's check of a completed upload (MISSION_ACK with the
protocol's result; a refusal changes nothing), the progress its agent reports (AUTO,
MISSION_CURRENT, MISSION_ITEM_REACHED), the orders in the plan payload and the lockstep
messages, two agents agreeing on an upload one of them adopted. Then lockstep `up` of a
threat-free scenario (tests/data/upload.toml): MAVProxy's `wp load` of a three-waypoint WPL
file to UAV 2 at 40 s after two refused uploads, equal bit for bit to `sim` with the upload
as a scenario event at the step it landed; the same upload through MAVSDK's mission_raw; a
fence polygon across the path ahead, flown round as a no-fly zone.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_sitl_e2e import (
    RUN_TIMEOUT_S,
    assert_same_record,
    run_sim,
    same_run,
    start_up,
)
from test_vehicle_mavproxy import MAVPROXY, Console

from formation_core import mission as ms
from formation_core.agent import FormationAgent
from formation_core.geometry import geodetic_to_ned, ned_to_geodetic
from formation_core.orders import FENCE, MISSION, Route, fence_nfz, fenced, scenario_under
from formation_core.plan import FormationView
from formation_core.reference import mission_reference
from formation_core.scenario import load_scenario
from gcs.tlog import iter_tlog
from vehicle_sim.autopilot import Autopilot, AutopilotConfig
from vehicle_sim.messages import AUTO, GUIDED, heartbeat, mavlink
from vehicle_sim.mission import CMD_FORMATION_MISSION
from wire.lockstep import Tick, VehicleStep, decode_tick, decode_vehicle_step, encode
from wire.plan_codec import decode_plan, encode_plan
from wire.runfile import load_record

M = mavlink
ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"
SCENARIO = DATA / "upload.toml"
WPL = DATA / "upload_three.waypoints"
SC = load_scenario(SCENARIO)
UPLOAD_TO, UPLOAD_AT_S = 2, 40.0
GCS = (255, 190)


# --------------------------------------------------------------------------- helpers


def expect_after(mp: Console, n: int, text: str, timeout_s: float = 30.0) -> str:
    """The first line after the first `n` MAVProxy printed that holds `text`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        hit = next((ln for ln in mp.lines[n:] if text in ln), None)
        if hit is not None:
            return hit
        with contextlib.suppress(AssertionError):  # it takes in what MAVProxy printed
            mp.expect("\x00never\x00", timeout_s=0.3)
    raise AssertionError(f"MAVProxy never printed {text!r}: {mp.lines[-30:]}")


def wp_load(mp: Console, path: Path, tries: int = 4) -> str:
    """`wp load PATH` as a user would: typed again when no MISSION_ACK comes within 15 s
    (MAVProxy sends MISSION_COUNT once; on a host loaded past its cores a datagram can be
    lost); MAVProxy's line of the ACK."""
    for _ in range(tries):
        n = len(mp.lines)
        mp.type(f"wp load {path}")
        with contextlib.suppress(AssertionError):
            return expect_after(mp, n, "Got MISSION_ACK", timeout_s=15.0)
    raise AssertionError(f"no MISSION_ACK for {path} in {tries} tries: {mp.lines[-30:]}")


def wpl_rows(path: Path = WPL) -> tuple[tuple, ...]:
    return ms.wpl_rows(path.read_text())


def upload(ap: Autopilot, rows: tuple[tuple, ...], mtype: int = MISSION, t_s: float = 40.0,
           ) -> list[Any]:
    """The mission protocol's upload, message by message, as MAVSDK does it (MISSION_COUNT,
    then each MISSION_ITEM_INT asked for); the vehicle's answers."""
    src = GCS

    def msg(m: Any) -> Any:
        m._header = M.MAVLink_header(m.id, srcSystem=src[0], srcComponent=src[1])
        return m

    out = ap.handle(msg(M.MAVLink_mission_count_message(ap.sysid, 1, len(rows), mtype)), 0, t_s)
    replies = list(out)
    while out and out[-1].get_type() == "MISSION_REQUEST_INT":
        seq = out[-1].seq
        f, c, p1, p2, p3, p4, x, y, z = rows[seq]
        out = ap.handle(msg(M.MAVLink_mission_item_int_message(
            ap.sysid, 1, seq, f, c, 0, 1, p1, p2, p3, p4, x, y, z, mtype)), 0, t_s)
        replies += out
    return replies


def vehicle(uid: int = UPLOAD_TO) -> Autopilot:
    return Autopilot(AutopilotConfig.from_scenario(SC, uid))


def item(n_m: float, e_m: float, cmd: int = ms.NAV_WAYPOINT, frame: int = 3,
         p: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)) -> tuple:
    lat, lon = ned_to_geodetic(SC.origin.lat_deg, SC.origin.lon_deg, n_m, e_m)
    return (frame, cmd, *p, int(float(lat) * 1e7), int(float(lon) * 1e7), 200.0)


HOME = item(0.0, 0.0, frame=0)


def ack_of(replies: list[Any]) -> int:
    acks = [m for m in replies if m.get_type() == "MISSION_ACK"]
    assert len(acks) == 1, replies
    return int(acks[0].type)


# --------------------------------------------------------------------------- bytes


def test_an_accepted_upload_waits_for_the_clock_and_is_stored() -> None:
    ap = vehicle()
    assert ack_of(upload(ap, wpl_rows())) == M.MAV_MISSION_ACCEPTED
    orders = ap.mission.take_orders()
    assert orders == [(MISSION, wpl_rows())] and ap.mission.count() == 4
    assert ap.mission.take_orders() == []  # each goes to the clock once


@pytest.mark.parametrize(("rows", "result"), [
    ((HOME, item(9000, 0, cmd=17)), M.MAV_MISSION_UNSUPPORTED),  # NAV_LOITER_UNLIM
    ((HOME, item(9000, 0, frame=1)), M.MAV_MISSION_UNSUPPORTED_FRAME),  # LOCAL_NED
    # a right angle 400 m on: the leader's turn (2.2 km radius) cannot reach it
    ((HOME, item(9000, 0), item(9000, 400)), M.MAV_MISSION_INVALID),
    ((HOME, item(9000, 0, cmd=ms.DO_CHANGE_SPEED, p=(0, 400.0, 0, 0)), item(9000, 0)),
     M.MAV_MISSION_INVALID),  # a speed beyond v_max
])
def test_a_mission_the_formation_cannot_fly_is_refused_and_changes_nothing(rows, result):
    ap = vehicle()
    assert ack_of(upload(ap, wpl_rows())) == M.MAV_MISSION_ACCEPTED
    ap.mission.take_orders()
    assert ack_of(upload(ap, rows)) == result
    assert ap.mission.take_orders() == [] and ap.mission.count() == 4  # the old one kept
    assert any("mission refused" in m.text for m in ap.take_announcements()
               if m.get_type() == "STATUSTEXT")


def test_more_items_than_the_store_holds_is_no_space() -> None:
    ap = vehicle()
    out = ap.handle(_from_gcs(M.MAVLink_mission_count_message(UPLOAD_TO, 1, 257, MISSION)),
                    0, 40.0)
    assert ack_of(out) == M.MAV_MISSION_NO_SPACE and ap.mission.take_orders() == []


def _from_gcs(m: Any) -> Any:
    m._header = M.MAVLink_header(m.id, srcSystem=GCS[0], srcComponent=GCS[1])
    return m


def fence_polygon(n_m: float, e_m: float, half_m: float, cmd: int = 5002) -> tuple:
    corners = [(n_m - half_m, e_m - half_m), (n_m - half_m, e_m + half_m),
               (n_m + half_m, e_m + half_m), (n_m + half_m, e_m - half_m)]
    return tuple(item(n, e, cmd=cmd, frame=0, p=(4.0, 0, 0, 0)) for n, e in corners)


def test_a_fence_is_no_fly_zones_and_an_inclusion_fence_is_refused() -> None:
    ap = vehicle()
    circle = item(20000, 3000, cmd=5004, frame=0, p=(500.0, 0, 0, 0))
    assert ack_of(upload(ap, (*fence_polygon(14000, 0, 600), circle), FENCE)) == \
        M.MAV_MISSION_ACCEPTED
    [(kind, rows)] = ap.mission.take_orders()
    sc = scenario_under(SC, None, FormationAgent(SC, 1).view.fence)
    assert kind == FENCE and sc.nfz == SC.nfz  # no fence in a fresh view
    zones = fence_nfz(SC, rows)
    assert len(zones) == 2 and zones[0].polygon_m is not None
    assert zones[0].north_m == pytest.approx(14000, abs=1) and zones[0].radius_m == \
        pytest.approx(600 * math.sqrt(2), abs=1)
    assert zones[1].radius_m == 500.0
    assert ack_of(upload(ap, fence_polygon(14000, 0, 600, cmd=5001), FENCE)) == \
        M.MAV_MISSION_UNSUPPORTED
    assert ap.mission.take_orders() == []


def test_the_agents_progress_makes_auto_and_the_uploaded_vehicle_reports_it() -> None:
    ap = vehicle()
    ap._set_mode(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
    ap.take_announcements()

    def progress(current: int, state: int, reached: int, mine: int, link: int = 1) -> Any:
        m = _from_gcs(M.MAVLink_command_long_message(UPLOAD_TO, 1, CMD_FORMATION_MISSION, 0,
                                                     current, 4, state, reached, mine, 0, 0))
        m._header = M.MAVLink_header(m.id, srcSystem=UPLOAD_TO, srcComponent=191)
        return ap.handle(m, link, 50.0)

    assert progress(2, M.MISSION_STATE_ACTIVE, 1, 1)[0].result == M.MAV_RESULT_ACCEPTED
    said = ap.take_announcements()
    assert [m.get_type() for m in said] == ["MISSION_ITEM_REACHED", "MISSION_CURRENT"]
    assert said[0].seq == 1 and said[1].seq == 2 and said[1].total == 4
    assert ap.snapshot().mode == AUTO
    hb = heartbeat(ap.snapshot().mode, True)
    assert hb.custom_mode == 10 and hb.base_mode & M.MAV_MODE_FLAG_AUTO_ENABLED
    progress(3, M.MISSION_STATE_COMPLETE, 3, 0)  # another member's agent: mode only
    assert ap.take_announcements() == [] and ap.snapshot().mode == GUIDED
    assert progress(3, M.MISSION_STATE_ACTIVE, -1, 1, link=0)[0].result == \
        M.MAV_RESULT_DENIED  # from a ground station: not the agent's word


def test_orders_travel_in_the_plan_and_the_lockstep_messages_bit_for_bit() -> None:
    agent = FormationAgent(SC, UPLOAD_TO)
    own = np.array([0.0, 600.0, 150.0, 0.0])
    agent.step(0.0, own, {}, commands=["form"])
    before = agent.step(40.0, own, {}).view
    out = agent.step(41.0, own, {}, orders=[(MISSION, wpl_rows())])
    route = out.view.route
    assert isinstance(route, Route) and route.t_start_s == 41.0 and route.author == 2
    assert len(route.waypoints) == 3 and out.view.epoch == before.epoch + 1
    data = encode_plan(out.plan)
    back = decode_plan(data)
    assert back.view.route == route and encode_plan(back) == data
    without = FormationView(state=3, epoch=2, author=1, members=frozenset({1, 2}))
    assert b"O" not in encode_plan(replace_view(out.plan, without))[-1:]
    tick = Tick(k=41, t_s=41.0, alive=(1, 2), orders=((2, MISSION, wpl_rows()),))
    assert decode_tick(encode(tick)) == tick
    vs = VehicleStep(uav=2, k=40, state=(1.0, 2.0, 3.0, 4.0), orders=tick.orders)
    assert decode_vehicle_step(encode(vs)) == vs


def replace_view(plan: Any, view: FormationView) -> Any:
    from dataclasses import replace
    return replace(plan, view=view)


def test_a_member_that_hears_the_upload_flies_the_same_reference() -> None:
    a, b = FormationAgent(SC, 1), FormationAgent(SC, 2)
    pa, pb = np.array([700.0, 0, 150, 0]), np.array([0.0, 600, 150, 0])
    oa = a.step(0.0, pa, {}, commands=["form"])
    ob = b.step(0.0, pb, {1: oa.plan})
    oa = a.step(1.0, pa, {2: ob.plan}, orders=[(MISSION, wpl_rows())])
    ob = b.step(2.0, pb, {1: oa.plan})
    assert ob.view.route == oa.view.route is not None
    assert ob.view.order_key() == oa.view.order_key()
    ref_a, ref_b = a.reference().states, b.reference().states
    assert np.array_equal(ref_a, ref_b)
    # the leader turns towards the first waypoint from the step the upload was adopted
    plain = mission_reference(SC, 0.0).states
    assert np.array_equal(ref_a[:2], plain[:2]) and not np.array_equal(ref_a[3], plain[3])


def test_a_refused_upload_at_the_agent_leaves_the_view_alone() -> None:
    agent = FormationAgent(SC, 2)
    own = np.array([0.0, 600.0, 150.0, 0.0])
    agent.step(0.0, own, {}, commands=["form"])
    before = agent.view
    agent.step(1.0, own, {}, orders=[(MISSION, (HOME, item(9000, 0), item(9000, 400)))])
    assert agent.refused_orders and agent.view.route is None
    assert agent.view.epoch == before.epoch


# --------------------------------------------------------------------------- up


def waypoints_ne() -> list[tuple[float, float]]:
    out = []
    for r in wpl_rows()[1:]:
        n, e = geodetic_to_ned(SC.origin.lat_deg, SC.origin.lon_deg, r[6] / 1e7, r[7] / 1e7)
        out.append((float(n), float(e)))
    return out


def closest_approach(reference: np.ndarray, t_from_s: float) -> list[tuple[float, float]]:
    """(closest distance, when) of the virtual leader to each waypoint, in order."""
    ref = reference[:-1]
    k = round(t_from_s / SC.dt_s)
    out = []
    for n, e in waypoints_ne():
        d = np.hypot(ref[k:, 0] - n, ref[k:, 1] - e)
        j = int(np.nanargmin(d))
        out.append((float(d[j]), float((k + j) * SC.dt_s)))
        k += j
    return out


def tlog_mission_messages(tlog: Path, uid: int) -> dict[str, list[Any]]:
    out: dict[str, list[Any]] = {"MISSION_ITEM_REACHED": [], "MISSION_CURRENT": [],
                                 "HEARTBEAT": []}
    for _, m in iter_tlog(tlog):
        if m.get_srcSystem() == uid and m.get_srcComponent() == 1 and m.get_type() in out:
            out[m.get_type()].append(m)
    return out


def latest_t(run: Any) -> float:
    return max((r[-1]["t_s"] for r in map(run.jsonl, SC.ids) if r), default=-1.0)


SAFETY = ("separation_violations", "nfz_incursions", "radar_detections", "comm_violations",
          "disconnected_steps")


def assert_safe(report: dict[str, Any]) -> None:
    assert {k: report.get(k, 0) for k in SAFETY} == {k: 0 for k in SAFETY}


def bad_wpl(path: Path, command: int = 16, frame: int = 3) -> Path:
    lines = WPL.read_text().splitlines()
    f = lines[2].split("\t")
    f[2], f[3] = str(frame), str(command)
    lines[2] = "\t".join(f)
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def run_mavproxy(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Lockstep `up` with MAVProxy on the ground station's relay: at 40 s an upload with an
    unsupported command and one with a local frame (refused), then `wp load` of the three
    waypoints. Capped at 2x: a user's pace, and the relay keeps up on a loaded host (at 4x
    under a load of 20 on 2 cores it answered 12 s late, past MAVProxy's 10 s window)."""
    base = tmp_path_factory.mktemp("upload_mavproxy")
    run = start_up(SCENARIO, base / "run", "--speedup", "2", n=len(SC.ids))
    mp = None
    try:
        mp = Console([sys.executable, str(MAVPROXY), f"--master=udpout:127.0.0.1:"
                      f"{run.ports.relay}", "--target-system", str(UPLOAD_TO),
                      "--state-basedir", str(base), "--logfile", str(base / "mp.tlog"),
                      "--cmd", "set heartbeat 1"], base)
        mp.expect(f"Detected vehicle {UPLOAD_TO}:1", timeout_s=120)
        run.wait_for(lambda: latest_t(run) >= UPLOAD_AT_S - 3.0, RUN_TIMEOUT_S, "t >= 37 s")
        results = [wp_load(mp, bad_wpl(base / "loiter.waypoints", command=17)),
                   wp_load(mp, bad_wpl(base / "local.waypoints", frame=1))]
        run.wait_for(lambda: latest_t(run) >= UPLOAD_AT_S, RUN_TIMEOUT_S, "t >= 40 s")
        sent_t = latest_t(run)
        ok = wp_load(mp, WPL)
        run.finish(timeout_s=RUN_TIMEOUT_S)
    finally:
        if mp is not None:
            mp.stop()
        run.kill()
    return {"run": run, "refused": results, "accepted": ok, "sent_t": sent_t}


def test_mavproxy_wp_load_flies_the_formation_through_the_waypoints(run_mavproxy) -> None:
    run = run_mavproxy["run"]
    assert run.returncode == 0, run.stderr()[-3000:]
    assert run_mavproxy["refused"][0].endswith("MISSION: UNSUPPORTED"), run_mavproxy
    assert run_mavproxy["refused"][1].endswith("MISSION: UNSUPPORTED_FRAME"), run_mavproxy
    assert run_mavproxy["accepted"].endswith("MISSION: ACCEPTED")
    report = run.report
    # the refused two never reached the run (the accepted one twice only if its ACK was lost)
    assert 1 <= len(report["missions"]) <= 2
    upload_ = report["missions"][-1]
    assert upload_["uav"] == UPLOAD_TO and upload_["type"] == MISSION
    assert run_mavproxy["sent_t"] < report["missions"][0]["t_s"] <= run_mavproxy["sent_t"] + 30
    assert_safe(report)
    record = load_record(run.out / "trajectories.npz")
    passes = closest_approach(record.reference, upload_["t_s"])
    run_mavproxy["passes"] = passes
    print("closest approach to each waypoint (m, s):", passes)
    assert all(d <= 200.0 for d, _ in passes), passes
    assert [t for _, t in passes] == sorted(t for _, t in passes)
    got = tlog_mission_messages(run.out / "run.tlog", UPLOAD_TO)
    assert [m.seq for m in got["MISSION_ITEM_REACHED"]] == [1, 2, 3]
    assert {m.seq for m in got["MISSION_CURRENT"]} >= {1, 2, 3}
    modes = [m.custom_mode for m in got["HEARTBEAT"]]
    assert AUTO in modes and modes[-1] == GUIDED  # AUTO while flown, GUIDED after


def test_the_uploaded_run_is_sims_with_the_upload_as_an_event(run_mavproxy, tmp_path):
    run = run_mavproxy["run"]
    replay = tmp_path / "replay.toml"
    replay.write_text(SCENARIO.read_text() + "".join(
        f'\n[[events]]\nt_s = {m["t_s"]}\nevent = "mission"\nid = {UPLOAD_TO}\n'
        f'plan = "{WPL}"\n' for m in run.report["missions"]))
    sim = run_sim(replay, tmp_path / "sim")
    diff = same_run(run.report, sim["report"])  # "missions" included: the same upload
    assert not diff, diff
    assert_same_record(run.out / "trajectories.npz", sim["record"])


def mavsdk_upload_at_40s(base: Path, rows: tuple[tuple, ...], mtype: int) -> dict[str, Any]:
    """Lockstep `up` at 2x with MAVSDK on the ground station's relay uploading `rows`
    (mission_raw: upload_mission, or upload_geofence for a fence) to UAV 2 at 40 s."""
    mavsdk = pytest.importorskip("mavsdk", reason="mavsdk (PyPI) is not installed")
    if not hasattr(mavsdk, "Mavsdk"):
        pytest.skip("needs the native mavsdk binding (mavsdk>=4)")
    from mavsdk.plugins.mission_raw import MissionItem, MissionRaw

    run = start_up(SCENARIO, base / "run", "--speedup", "2", n=len(SC.ids))
    sdk = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(
        mavsdk.ComponentType.GROUND_STATION))
    # MAVSDK waits 0.5 s for each answer of the mission protocol (5 tries): short on a
    # loaded 2-core host, where a vehicle process may wait that long for the CPU (seen once)
    with contextlib.suppress(AttributeError):
        set_timeout = sdk._lib.mavsdk_set_timeout_s
        set_timeout.argtypes, set_timeout.restype = [ctypes.c_void_p, ctypes.c_double], None
        set_timeout(sdk._handle, 3.0)
    try:
        assert sdk.add_any_connection(f"udpout://127.0.0.1:{run.ports.relay}") == \
            mavsdk.ConnectionResult.SUCCESS

        def vehicle_2() -> Any:
            return next((s for s in sdk.get_systems() if s.get_system_id() == UPLOAD_TO
                         and s.has_autopilot()), None)

        system = run.wait_for(vehicle_2, 120.0, "MAVSDK sees vehicle 2")
        items = [MissionItem(seq, f, c, 1 if seq == 0 and mtype == MISSION else 0, 1,
                             p1, p2, p3, p4, x, y, z, mtype)
                 for seq, (f, c, p1, p2, p3, p4, x, y, z) in enumerate(rows)]
        run.wait_for(lambda: latest_t(run) >= UPLOAD_AT_S, RUN_TIMEOUT_S, "t >= 40 s")
        sent_t = latest_t(run)
        plugin = MissionRaw(system)
        send = plugin.upload_mission if mtype == MISSION else plugin.upload_geofence
        for attempt in range(3):  # as a ground station does after a timeout
            try:
                send(items)  # raises MissionRawError on a refusal
                break
            except Exception as exc:
                if "TIMEOUT" not in str(exc) or attempt == 2:
                    raise
        run.finish(timeout_s=RUN_TIMEOUT_S)
    finally:
        sdk.destroy()
        run.kill()
    return {"run": run, "sent_t": sent_t}


@pytest.fixture(scope="module")
def run_mavsdk(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The same upload through MAVSDK's mission_raw plugin."""
    return mavsdk_upload_at_40s(tmp_path_factory.mktemp("upload_mavsdk"), wpl_rows(), MISSION)


def test_mavsdk_mission_raw_upload_flies_the_formation_the_same(run_mavsdk) -> None:
    run = run_mavsdk["run"]
    assert run.returncode == 0, run.stderr()[-3000:]
    report = run.report
    upload_ = report["missions"][-1]  # (two if an ACK was lost on the way back)
    assert upload_["uav"] == UPLOAD_TO and upload_["items"] == [list(r) for r in wpl_rows()]
    assert_safe(report)
    passes = closest_approach(load_record(run.out / "trajectories.npz").reference,
                              upload_["t_s"])
    print("closest approach to each waypoint (m, s):", passes)
    assert all(d <= 200.0 for d, _ in passes), passes
    got = tlog_mission_messages(run.out / "run.tlog", UPLOAD_TO)
    assert [m.seq for m in got["MISSION_ITEM_REACHED"]] == [1, 2, 3]


FENCE_ROWS = fence_polygon(15000.0, 0.0, 600.0)


@pytest.fixture(scope="module")
def run_fence(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A fence square across the path ahead (15 km north), uploaded with MAVSDK at 40 s."""
    return mavsdk_upload_at_40s(tmp_path_factory.mktemp("upload_fence"), FENCE_ROWS, FENCE)


def test_a_fence_across_the_path_is_flown_round_as_a_no_fly_zone(run_fence, tmp_path):
    run = run_fence["run"]
    assert run.returncode == 0, run.stderr()[-3000:]
    report = run.report
    upload_ = report["missions"][-1]
    assert upload_["type"] == FENCE and len(upload_["zones"]) == 1
    zone = upload_["zones"][0]
    assert zone["north_m"] == pytest.approx(15000.0, abs=1.0)
    assert_safe(report)  # 0 incursions, counted against its enclosing circle
    record = load_record(run.out / "trajectories.npz")
    d = np.hypot(record.states[..., 0] - zone["north_m"], record.states[..., 1] -
                 zone["east_m"])
    assert np.nanmin(d) > zone["radius_m"]
    straight = mission_reference(SC, 0.0).states[: len(record.reference)]
    assert np.nanmax(np.abs(record.reference[:-1, 1] - straight[:-1, 1])) > 1000.0  # a detour
    assert 5 in {int(s) for s in np.unique(record.fsm_state)}  # S5
    # the map shows it: `plot` draws the run's figures with the fence among the zones
    p = subprocess.run([sys.executable, "-m", "formation_sitl_cli", "plot", str(run.out),
                        "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    drawn = fenced(SC, report["missions"]).nfz
    assert len(drawn) == 1 and drawn[0].polygon_m is not None
    assert (tmp_path / "map.png").stat().st_size > 0


def test_a_flood_of_uploads_leaves_one_of_each_kind_for_the_step() -> None:
    ap = vehicle()
    for _ in range(20):
        assert ack_of(upload(ap, wpl_rows())) == M.MAV_MISSION_ACCEPTED
    assert ack_of(upload(ap, fence_polygon(15000, 0, 600), FENCE)) == M.MAV_MISSION_ACCEPTED
    assert [t for t, _ in ap.mission.take_orders()] == [MISSION, FENCE]


def test_a_tick_carries_what_fits_and_the_rest_follows_in_order() -> None:
    from clock.core import ORDERS_BUDGET, LockstepClock
    clock = LockstepClock(SC)
    big = tuple(item(9000.0, 0.0) for _ in range(256))
    clock._take_orders([(1, MISSION, big), (2, MISSION, big), (3, MISSION, big)])
    first = clock.tick()
    assert [o[0] for o in first.orders] == [1, 2] and len(encode(first)) < 2 * ORDERS_BUDGET
    clock._take_orders([])
    assert [o[0] for o in clock.tick().orders] == [3]
    assert [e["uav"] for e in clock.orders_log] == [1, 2, 3]


@pytest.mark.parametrize("orders", [
    [[2, 0, [[0, 16, 0, 0, 0, 0, 1, 2]]]],  # 8 numbers
    [[2, 7, []]],  # no such mission type
    [[2, 0, [[0, 16, 0, 0, 0, 0, 2**31, 2, 0]]]],  # x beyond int32
    [[0, 0, []]],  # no such uav
    "x",
])
def test_malformed_orders_in_a_step_report_are_refused(orders) -> None:
    from wire.lockstep import LockstepPayloadError
    good = json.loads(encode(VehicleStep(uav=2, k=3, state=(1.0, 2.0, 3.0, 4.0))))
    with pytest.raises(LockstepPayloadError):
        decode_vehicle_step(json.dumps({**good, "orders": orders}).encode())


def test_a_fence_polygon_with_a_bad_vertex_count_is_invalid_param1() -> None:
    bad = item(15000, 0, cmd=5002, frame=0, p=(math.nan, 0, 0, 0))
    assert ack_of(upload(vehicle(), (bad, bad, bad), FENCE)) == M.MAV_MISSION_INVALID_PARAM1


def test_a_home_position_alone_is_stored_and_not_flown() -> None:
    ap = vehicle()
    assert ack_of(upload(ap, (HOME,))) == M.MAV_MISSION_ACCEPTED
    assert ap.mission.count() == 1 and ap.mission.take_orders() == []
