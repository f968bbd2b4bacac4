"""The browser map without a SITL: the plan telemetry as bytes, the frames, the server.

The live page in a browser during `up`, the stalled stream and the replay against
trajectories.npz are in tests/test_sitl_e2e.py (they need a run).
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from formation_core.geometry import ned_to_geodetic
from formation_core.record import RunRecord, Transition
from formation_core.scenario import load_scenario
from gcs.link import Codec
from gcs.livemap import live_frame, record_frames, scene_of
from gcs.model import GcsModel
from gcs.web import MapServer, parse_http_address
from wire.telemetry import ARRAY_FLOATS, ArrayAssembler, array_chunks

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"


def wire(msg: mavlink2.MAVLink_message, sysid: int, compid: int) -> mavlink2.MAVLink_message:
    (out,) = Codec().decode(Codec(sysid, compid).encode(msg))
    return out


def arrays(sysid: int, name: str, values: list[float], t_s: float
           ) -> list[mavlink2.MAVLink_message]:
    return [wire(mavlink2.MAVLink_debug_float_array_message(
        round(t_s * 1e6), name.encode(), aid, data), sysid, 191)
        for aid, data in array_chunks(values)]


def gpi(sysid: int, scen, north: float, east: float) -> mavlink2.MAVLink_message:
    lat, lon = ned_to_geodetic(scen.origin.lat_deg, scen.origin.lon_deg, north, east)
    return wire(mavlink2.MAVLink_global_position_int_message(
        1000, round(float(lat) * 1e7), round(float(lon) * 1e7), 0, 0, 15000, 0, 0, 0), sysid, 1)


# --------------------------------------------------------------------------- the wire


@pytest.mark.parametrize("n", [0, 1, 18, 58, 59, 122])
def test_float_arrays_round_trip_in_chunks(n: int) -> None:
    values = [float(k) * 1.5 - 7.0 for k in range(n)]
    chunks = array_chunks(values)
    assert len(chunks) == max(1, math.ceil(n / ARRAY_FLOATS))
    assert all(len(d) == ARRAY_FLOATS for _, d in chunks)
    asm = ArrayAssembler()
    got = [asm.add(5_000_000, aid, d) for aid, d in reversed(chunks)]  # any order
    assert got[:-1] == [None] * (len(chunks) - 1) and got[-1] == values
    assert asm.dropped == 0


def test_a_lost_chunk_or_a_bad_array_id_is_dropped_and_counted() -> None:
    chunks = array_chunks([1.0] * 100)  # two chunks
    asm = ArrayAssembler()
    assert asm.add(1, *chunks[0]) is None
    assert asm.add(2, *chunks[1]) is None  # another time: the first array is incomplete
    assert asm.dropped == 1
    assert asm.add(3, 8 * 10 + 5, [0.0] * ARRAY_FLOATS) is None  # chunk 5 of a 1-chunk array
    assert asm.add(3, 8, [0.0] * 3) is None  # short data
    assert asm.dropped == 3
    with pytest.raises(ValueError, match="more than 8"):
        array_chunks([0.0] * (ARRAY_FLOATS * 8 + 1))


# --------------------------------------------------------------------------- frames


def test_the_live_frame_carries_plans_slots_and_which_links_the_radio_dropped() -> None:
    sc = load_scenario(PAPER)
    model = GcsModel(sc)
    plan = [[1000.0 + 100 * k, 2000.0 + 10 * k] for k in range(sc.dmpc.horizon + 1)]
    for sysid, (n, e) in {1: (1000.0, 2000.0), 2: (1500.0, 2000.0), 3: (9000.0, 2000.0)}.items():
        model.feed(wire(mavlink2.MAVLink_heartbeat_message(1, 8, 0, 3, 4, 3), sysid, 1), 0.0)
        model.feed(wire(mavlink2.MAVLink_heartbeat_message(18, 8, 0, 3, 4, 3), sysid, 191), 0.0)
        model.feed(gpi(sysid, sc, n, e), 0.0)
    for m in arrays(1, "PLAN", [x for p in plan for x in p], 12.0):
        model.feed(m, 0.1)
    for m in arrays(1, "HEARD", [], 12.0) + arrays(2, "HEARD", [], 12.0):
        model.feed(m, 0.1)
    model.feed(wire(mavlink2.MAVLink_named_value_float_message(12000, b"DES_N", 1010.0), 1, 191),
               0.1)
    model.feed(wire(mavlink2.MAVLink_named_value_float_message(12000, b"DES_E", 1990.0), 1, 191),
               0.1)
    f = live_frame(model, 0.2)
    json.dumps(f, allow_nan=False)  # plain JSON
    u1 = next(u for u in f["uavs"] if u["id"] == 1)
    assert u1["plan"] == plan and u1["desired"] == [1010.0, 1990.0] and u1["fsm"] == "S3"
    assert abs(u1["north_m"] - 1000.0) < 0.1 and abs(u1["east_m"] - 2000.0) < 0.1
    # 1-2 are 500 m apart (within d_com) and neither held the other's plan: dropped;
    # 3 is beyond d_com of both: no link drawn
    assert f["links"] == [[1, 2, "dropped"]]
    for m in arrays(2, "HEARD", [1.0], 13.0):
        model.feed(m, 0.3)
    assert live_frame(model, 0.4)["links"] == [[1, 2, "up"]]
    # a plan from the vehicle's component id is not the agent's: ignored
    for m in [wire(mavlink2.MAVLink_debug_float_array_message(
            1, b"PLAN", aid, d), 3, 1) for aid, d in array_chunks([1.0, 2.0])]:
        model.feed(m, 0.5)
    assert next(u for u in live_frame(model, 0.5)["uavs"] if u["id"] == 3)["plan"] == []


def test_the_scene_has_every_zone_and_radar_and_the_reference_path() -> None:
    sc = load_scenario(PAPER)
    scene = scene_of(sc)
    json.dumps(scene, allow_nan=False)
    assert scene["ids"] == list(sc.ids) and scene["d_com_m"] == sc.formation.d_com_m
    assert len(scene["nfz"]) == len(sc.nfz)
    assert [r["key"] for r in scene["radars"]] == ["ewr0", "adr0"]
    assert {r["kind"] for r in scene["radars"]} <= {"ewr", "adr"}
    ref = np.array(scene["reference"])
    assert 50 <= len(ref) <= 402 and np.allclose(ref[0], [sc.reference.north_m,
                                                         sc.reference.east_m])


def test_replay_frames_hold_the_records_positions_and_timeline() -> None:
    sc = load_scenario(PAPER)
    t = np.arange(4.0)
    states = np.zeros((4, 2, 4))
    states[:, 0, 0] = 100.0 * t
    states[:, 1, 1] = -50.0 * t + 0.004
    states[:, :, 2] = 150.0
    states[3, 1] = np.nan  # UAV2 gone at 3 s
    rec = RunRecord(
        t_s=t, ids=np.array([1, 2]), states=states, commands=np.full((4, 2, 2), np.nan),
        desired=np.full((4, 2, 4), np.nan), fsm_state=np.array([[2, 2], [3, 3], [3, 3], [4, 3]]),
        jammer=np.array([[0, 0], [0, 0], [1, 0], [1, 0]]), agree=np.ones(4, bool),
        alive=np.array([[1, 1], [1, 1], [1, 1], [1, 0]], bool),
        transitions=[Transition(1.0, 1, 2, 3, 2), Transition(1.0, 2, 2, 3, 2),
                     Transition(3.0, 1, 3, 4, 7)])
    frames = record_frames(rec, sc)
    assert [f["t_s"] for f in frames] == [0.0, 1.0, 2.0, 3.0]
    for k, f in enumerate(frames):
        for j, u in enumerate(f["uavs"]):
            if k == 3 and j == 1:
                assert u["north_m"] is None and u["link"] == "LOST" and u["fsm"] == "-"
                continue
            assert math.hypot(u["north_m"] - states[k, j, 0], u["east_m"] - states[k, j, 1]) < 0.01
    assert frames[2]["jammers"] == [["ewr0", 1]] and frames[2]["uavs"][0]["role"] == "jam ewr0"
    # the report's timeline: the record starts in S2 with no transition there (a merge), and
    # at 3 s the one member left (UAV 1) is the majority
    assert [x["to"] for x in frames[3]["timeline"]] == ["S2", "S3", "S4"]
    assert frames[0]["timeline"] == [{"t_s": 0.0, "from": "S1", "to": "S2", "event": "merge"}]


# --------------------------------------------------------------------------- the server


def _get(url: str) -> tuple[int, bytes, str]:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.status, r.read(), r.headers.get("Content-Type", "")
    except urllib.error.HTTPError as exc:
        return exc.code, b"", ""


def _events(url: str, n: int, timeout_s: float = 10.0) -> list[dict]:
    """The first `n` frames of the event stream, read as a browser's EventSource would."""
    out = []
    with urllib.request.urlopen(url + "events", timeout=timeout_s) as r:
        assert r.headers["Content-Type"] == "text/event-stream"
        while len(out) < n:
            line = r.readline()
            if line.startswith(b"data: "):
                out.append(json.loads(line[6:]))
    return out


def test_the_server_serves_the_page_and_streams_the_newest_frames() -> None:
    with MapServer("127.0.0.1", 0, scene_of(None)) as srv:
        for path, kind in (("", "text/html"), ("map.js", "javascript"), ("map.css", "css"),
                           ("scene.json", "json"), ("frame.json", "json")):
            status, body, ctype = _get(srv.url + path)
            assert status == 200 and kind in ctype and body, path
        assert b"/map.js" in _get(srv.url)[1] and b"http" not in _get(srv.url)[1].replace(
            b'xmlns="http://www.w3.org/2000/svg"', b"")  # no asset from elsewhere
        assert _get(srv.url + "nothing")[0] == 404
        assert _get(srv.url + "frames.json")[0] == 404  # live: no replay frames
        srv.publish({"t_s": 1.0})
        got = _events(srv.url, 1)
        assert got == [{"t_s": 1.0}]  # the newest frame at once


def test_a_stalled_stream_never_delays_the_publisher() -> None:
    frame = {"t_s": 0.0, "pad": "x" * 20_000}
    with MapServer("127.0.0.1", 0, scene_of(None)) as srv:
        port = int(srv.url.rsplit(":", 1)[1].strip("/"))
        stalled = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stalled.connect(("127.0.0.1", port))
        stalled.sendall(b"GET /events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        try:
            worst = 0.0
            for k in range(400):  # 8 MB offered to a socket that takes nothing
                t0 = time.perf_counter()
                srv.publish({**frame, "t_s": float(k)})
                worst = max(worst, time.perf_counter() - t0)
            print(f"publish: worst {worst * 1e3:.2f} ms with a stalled stream")
            assert worst < 0.5
            # another browser still gets the newest frame
            assert _events(srv.url, 1)[0]["t_s"] == 399.0
        finally:
            stalled.close()


def test_replay_mode_serves_every_frame_and_no_stream() -> None:
    frames = [{"t_s": float(k)} for k in range(3)]
    with MapServer("127.0.0.1", 0, scene_of(None, mode="replay"), frames=frames) as srv:
        assert json.loads(_get(srv.url + "frames.json")[1]) == frames
        assert json.loads(_get(srv.url + "scene.json")[1])["mode"] == "replay"
        assert _get(srv.url + "events")[0] == 404


@pytest.mark.parametrize("text", ["8765", "host:", ":80", "h:99999", "h:x"])
def test_a_bad_http_address_is_one_line_naming_the_flag(text: str) -> None:
    with pytest.raises(ValueError, match=r"^--http: must be HOST:PORT"):
        parse_http_address("--http", text)
    assert parse_http_address("--http", "0.0.0.0:0") == ("0.0.0.0", 0)


@pytest.mark.parametrize("argv", [
    ["gcs", "--http", "nope", "--check"],
    ["plot", str(PAPER.parent), "--http", "1.2.3.4"],
    ["up", "paper", "--http", "127.0.0.1:0", "--no-gcs"],
])
def test_bad_http_flags_exit_2_with_one_line(argv: list[str]) -> None:
    p = subprocess.run([sys.executable, "-m", "formation_sitl_cli", *argv], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stdout + p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "--http" in p.stderr, p.stderr
