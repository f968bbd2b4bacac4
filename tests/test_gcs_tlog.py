"""record_from_tlog: a RunRecord rebuilt from a tlog (bytes written here, no sockets)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from formation_core.errors import PayloadError
from formation_core.geometry import ned_to_geodetic
from formation_core.record import Transition
from formation_core.scenario import load_scenario
from gcs.link import Codec, TlogWriter
from gcs.livemap import live_timeline
from gcs.model import GcsModel
from gcs.tlog import iter_tlog, record_from_tlog
from wire.runfile import load_record, save_record
from wire.telemetry import format_fsm_text

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"
SPEEDUP = 10.0  # wall clock runs 10x slower than simulated time in this log


@pytest.fixture(scope="module")
def paper():
    return load_scenario(PAPER)


def truth(vid: int, t: float) -> tuple[float, float, float, float]:
    """north, east, speed, heading of UAV vid at simulated time t (a straight line)."""
    return 8000.0 + 500.0 * vid, 2000.0 + 150.0 * t, 150.0, math.radians(90.0 + vid)


def write_run(path: Path, paper, *, stop_uav3_at: float = 14.0, ref: bool = True) -> None:
    """20 s of 3 UAVs at 5 Hz; agents step at 1 Hz; UAV 3 falls silent at `stop_uav3_at`;
    with `ref`, agents 2 and 3 (not 1) report the virtual leader as REF_N/REF_E."""
    vehicles = {v: Codec(v, 1) for v in (1, 2, 3)}
    agents = {v: Codec(v, 191) for v in (1, 2, 3)}
    fsm = {1: 1, 2: 1, 3: 1}
    wall0 = 1.7e9
    with TlogWriter(path) as tlog:
        def put(codec: Codec, msg, t_sim: float) -> None:
            tlog.write(codec.encode(msg), wall0 + t_sim / SPEEDUP)

        tlog.write(b"\x00junk-before-a-record", wall0)  # garbage must be skipped, not fatal
        for step in range(0, 101):  # 0.0 .. 20.0 s every 0.2 s
            t = step * 0.2
            for vid in (1, 2, 3):
                if vid == 3 and t > stop_uav3_at:
                    continue
                n, e, v, h = truth(vid, t)
                lat, lon = ned_to_geodetic(paper.origin.lat_deg, paper.origin.lon_deg, n, e)
                put(vehicles[vid], mavlink2.MAVLink_global_position_int_message(
                    round(t * 1000), round(float(lat) * 1e7),
                    round(float(lon) * 1e7), 0, 0, int(v * math.cos(h) * 100),
                    int(v * math.sin(h) * 100), 0, round(math.degrees(h) * 100)), t)
                if step % 5:
                    continue
                if step % 5 == 0 and vid == 1:
                    put(vehicles[vid], mavlink2.MAVLink_heartbeat_message(1, 0, 137, 2, 4, 3), t)
                # agent step (1 Hz): FSM, role, commands, desired slot, solve time
                if t == 2.0:
                    put(agents[vid], mavlink2.MAVLink_statustext_message(
                        5, format_fsm_text(1, 2, 1, 2.0).encode()), t)
                    fsm[vid] = 2
                if t == 9.0:
                    put(agents[vid], mavlink2.MAVLink_statustext_message(
                        5, format_fsm_text(2, 3, 2, 9.0).encode()), t)
                    fsm[vid] = 3
                ms = round(t * 1000)
                put(agents[vid], mavlink2.MAVLink_heartbeat_message(18, 8, 0, fsm[vid], 4, 3), t)
                put(agents[vid], mavlink2.MAVLink_named_value_int_message(ms, b"FSM", fsm[vid]), t)
                role = 0b01 if (vid == 2 and t >= 12.0) else 0
                put(agents[vid], mavlink2.MAVLink_named_value_int_message(ms, b"ROLE", role), t)
                for name, value in (("VCMD", 160.0 + vid), ("HDGCMD", 95.0),
                                    ("SOLVE_MS", 10.0 + vid)):
                    put(agents[vid], mavlink2.MAVLink_named_value_float_message(
                        ms, name.encode(), value), t)
                if ref and vid >= 2:
                    for name, value in (("REF_N", 7000.0 + vid), ("REF_E", 2000.0 + 150.0 * t)):
                        put(agents[vid], mavlink2.MAVLink_named_value_float_message(
                            ms, name.encode(), value), t)
                if fsm[vid] >= 2:
                    for name, value in (("DES_N", n + 30.0), ("DES_E", e - 40.0)):
                        put(agents[vid], mavlink2.MAVLink_named_value_float_message(
                            ms, name.encode(), value), t)
        tlog.write(b"\xfd\x05", wall0 + 3.0)  # a truncated record at the end


def test_record_from_tlog_reconstructs_the_run(tmp_path, paper) -> None:
    path = tmp_path / "run.tlog"
    write_run(path, paper)
    rec = record_from_tlog(path, paper)
    assert rec.ids.tolist() == [1, 2, 3]
    np.testing.assert_allclose(rec.t_s, np.arange(21.0))  # simulated time, not wall clock
    for j, vid in enumerate((1, 2, 3)):
        for k in (0, 5, 14):
            n, e, v, h = truth(vid, float(k))
            np.testing.assert_allclose(rec.states[k, j], [n, e, v, h], atol=0.6)
    # UAV 3 went silent after 14 s: alive until the hold ages past 3.5 s
    assert rec.alive[:18, 2].all() and not rec.alive[18:, 2].any()
    assert np.isnan(rec.states[19, 2]).all()
    # commands from the agent's VCMD/HDGCMD
    np.testing.assert_allclose(rec.commands[5, :, 0], [161.0, 162.0, 163.0])
    np.testing.assert_allclose(rec.commands[5, :, 1], math.radians(95.0))
    # FSM states and desired slots
    assert rec.fsm_state[1].tolist() == [1, 1, 1]
    assert rec.fsm_state[2].tolist() == [2, 2, 2]
    assert rec.fsm_state[10].tolist() == [3, 3, 3]
    assert np.isnan(rec.desired[1, 0, 0])
    n, e, _, _ = truth(1, 6.0)
    np.testing.assert_allclose(rec.desired[6, 0, :2], [n + 30.0, e - 40.0], atol=1e-3)
    # jammer roles: UAV 2 jams radar 0 (the EWR) from 12 s
    assert rec.jammer.shape == (21, 2)
    assert rec.jammer[11].tolist() == [0, 0] and rec.jammer[12].tolist() == [2, 0]
    assert rec.agree[10]
    # transitions and the formation timeline
    assert len(rec.transitions) == 6
    assert rec.transitions[0] == Transition(2.0, 1, 1, 2, 1)
    assert [(tr.t_s, tr.uav, tr.from_state, tr.to_state, tr.event) for tr in rec.timeline] == [
        (2.0, 0, 1, 2, 1), (9.0, 0, 2, 3, 2)]
    assert len(rec.solve_ms) == 21 * 2 + 15 and set(rec.solve_ms) == {11.0, 12.0, 13.0}


def test_iter_tlog_skips_garbage(tmp_path, paper) -> None:
    path = tmp_path / "run.tlog"
    write_run(path, paper)
    from gcs.tlog import TlogStats

    stats = TlogStats()
    msgs = list(iter_tlog(path, stats))
    assert stats.bad > 0 and stats.records == len(msgs) > 500
    assert msgs[0][0] == pytest.approx(1.7e9)


def test_runfile_roundtrip(tmp_path, paper) -> None:
    path = tmp_path / "run.tlog"
    write_run(path, paper)
    rec = record_from_tlog(path, paper)
    rec.traces = {"rqpso": np.geomspace(100, 1, 50), "pso": np.geomspace(100, 5, 50)}
    rec.reference = np.zeros((len(rec.t_s), 4))
    out = save_record(rec, tmp_path / "trajectories.npz")
    back = load_record(out)
    for name in ("t_s", "ids", "states", "commands", "desired", "fsm_state", "jammer", "agree",
                 "alive", "reference"):
        np.testing.assert_array_equal(getattr(back, name), getattr(rec, name))
    assert back.transitions == rec.transitions and back.timeline == rec.timeline
    assert back.solve_ms == rec.solve_ms
    assert set(back.traces) == {"rqpso", "pso"}
    np.testing.assert_array_equal(back.traces["pso"], rec.traces["pso"])
    bad = tmp_path / "bad.npz"
    np.savez(bad, t_s=np.zeros(3))
    with pytest.raises(PayloadError, match="missing"):
        load_record(bad)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(PayloadError):
        load_record(tmp_path / "junk.npz")


def test_tlog_without_positions_is_an_error(tmp_path, paper) -> None:
    path = tmp_path / "empty.tlog"
    with TlogWriter(path) as tlog:
        tlog.write(Codec(1, 1).encode(mavlink2.MAVLink_heartbeat_message(1, 0, 0, 1, 4, 3)), 1.0)
    with pytest.raises(PayloadError, match="no vehicle position"):
        record_from_tlog(path, paper)


def test_live_map_timeline_is_the_replays(tmp_path, paper) -> None:
    """The live model fed the tlog gives the map the timeline the replay's record has."""
    path = tmp_path / "run.tlog"
    write_run(path, paper)
    model = GcsModel(paper)
    for t, msg in iter_tlog(path):
        model.feed(msg, t)
    assert live_timeline(model) == record_from_tlog(path, paper).timeline


def test_reference_from_the_lowest_agent_that_reports_it(tmp_path, paper) -> None:
    path = tmp_path / "run.tlog"
    write_run(path, paper)
    rec = record_from_tlog(path, paper)
    assert rec.reference is not None and rec.reference.shape == (21, 4)
    # agent 1 sends none, agent 2 does: its values, to the end (agent 2 never falls silent)
    np.testing.assert_allclose(rec.reference[:, 0], 7002.0)
    np.testing.assert_allclose(rec.reference[:, 1], 2000.0 + 150.0 * np.arange(21.0))
    assert np.isnan(rec.reference[:, 2:]).all()  # speed and heading are not reported
    # it survives the run file, and a tlog without REF_N/REF_E has no reference at all
    save_record(rec, tmp_path / "rec.npz")
    np.testing.assert_array_equal(load_record(tmp_path / "rec.npz").reference, rec.reference)
    write_run(tmp_path / "old.tlog", paper, ref=False)
    assert record_from_tlog(tmp_path / "old.tlog", paper).reference is None
