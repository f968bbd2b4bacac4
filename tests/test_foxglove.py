"""Issue 28, Foxglove: `run.mcap` of `sim` and `plot` read back with the `mcap` package, the
shipped layout, and the live server (the SDK's) against a client written to the protocol's
spec, a stalled one beside it. Lockstep `up`'s file and its live stream are in
test_sitl_e2e.py (its paper run)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
import pytest
from foxglove.websocket import Capability
from foxglove_client import FoxgloveClient, read_mcap

from formation_core.jamming import radar_keys
from formation_core.scenario import load_scenario
from gcs.foxglove_layout import LAYOUT_FILE, layout_json
from wire.foxglove_topics import (
    FORMATION_TOPICS,
    WALL_CLOCK_TOPICS,
    Publisher,
    Scene,
    topics_of,
    uav_topics,
)
from wire.runfile import load_record
from wire.runmcap import record_samples, write_mcap

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
SCENARIO = load_scenario(PAPER)
IDS = list(SCENARIO.ids)
JSON_TOPICS = re.compile(r"^/(uav\d+/(status|solve)|formation/status)$")


def wall_clock(topic: str) -> bool:
    return any(re.fullmatch(t.replace("{id}", r"\d+"), topic) for t in WALL_CLOCK_TOPICS)


def without_wall_clock(messages: list[tuple[str, int, bytes]]) -> list[tuple[str, int, bytes]]:
    """The messages a same run must repeat exactly: a solve time keeps its topic and time."""
    return [(t, ns, b"" if wall_clock(t) else data) for t, ns, data in messages]


def assert_run_mcap(path: Path, record: Any) -> list[tuple[str, int, bytes]]:
    """Every documented topic, the schemas, one position per UAV per sample, log times =
    the record's simulated times. The messages, for comparisons."""
    channels, messages = read_mcap(path)
    assert set(channels) == set(topics_of(IDS)), set(channels) ^ set(topics_of(IDS))
    for topic, (schema, schema_encoding, encoding) in channels.items():
        if JSON_TOPICS.match(topic):
            assert schema.startswith("formation_sitl.") and schema_encoding == "jsonschema"
            assert encoding == "json", topic
        else:
            assert schema.startswith("foxglove.") and encoding == "protobuf", (topic, schema)
    times = [round(t * 1e9) for t in record.t_s.tolist()]
    by_topic: dict[str, list[int]] = {}
    for topic, ns, _ in messages:
        by_topic.setdefault(topic, []).append(ns)
    for uid in IDS:
        for topic in uav_topics(uid):
            assert by_topic[topic] == times, topic  # one per sample, at its simulated time
    for topic in FORMATION_TOPICS:
        assert set(by_topic[topic]) <= set(times), topic
    assert len(by_topic["/formation/map"]) == len(times)
    return messages


@pytest.fixture(scope="module")
def sim_mcap(sim_paper_out: Path) -> dict[str, Any]:
    record = load_record(sim_paper_out / "trajectories.npz")
    return {"record": record, "messages": assert_run_mcap(sim_paper_out / "run.mcap", record)}


def test_sim_writes_run_mcap_with_every_topic_at_simulated_times(sim_mcap) -> None:
    record, messages = sim_mcap["record"], sim_mcap["messages"]
    status = [json.loads(d) for t, _, d in messages if t == "/uav3/status"]
    assert len(status) == len(record.t_s)
    col = IDS.index(3)
    for k, s in enumerate(status):  # the flown and the commanded speed of the record
        assert s["t_s"] == record.t_s[k]
        assert s["north_m"] == pytest.approx(record.states[k, col, 0], abs=1e-3)
        assert s["speed_mps"] == pytest.approx(record.states[k, col, 2], abs=1e-6)
        if k < len(record.t_s) - 1:
            assert s["speed_cmd_mps"] == pytest.approx(record.commands[k, col, 0], abs=1e-6)
    assert {s["fsm"] for s in status} >= {"S2", "S3", "S4"}
    logs = [d for t, _, d in messages if t == "/log"]
    assert len(logs) >= len(record.transitions)
    assert any(b"FSM S3>S4" in d for d in logs)  # an agent's transition, as its STATUSTEXT
    # every agent's plan is drawn at every step it acted (a line strip of N + 1 points)
    plans = [d for t, _, d in messages if t == "/uav1/plan"]
    assert all(b"plan" in d for d in plans[:-1]) and record.plans is not None
    assert record.plans.shape[2] == SCENARIO.dmpc.horizon + 1
    assert np.isfinite(record.plans[:-1, :, :, 0]).all()
    assert record.heard is not None and record.heard[5:-1].any(axis=2).all()


def test_plot_writes_the_same_run_mcap_from_the_run_directory(sim_paper_out, sim_mcap,
                                                              tmp_path) -> None:
    p = subprocess.run([sys.executable, "-m", "formation_sitl_cli", "plot", str(sim_paper_out),
                        "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                       timeout=600, check=False)
    assert p.returncode == 0, p.stderr
    again = assert_run_mcap(tmp_path / "run.mcap", sim_mcap["record"])
    # trajectories.npz holds no solve time (wall clock): /uav<id>/solve is all null there
    assert without_wall_clock(again) == without_wall_clock(sim_mcap["messages"])
    solves = [json.loads(d)["solve_ms"] for t, _, d in sim_mcap["messages"] if wall_clock(t)]
    assert sum(x is not None and x > 0 for x in solves) > len(solves) // 2


def _layout_topics(node: Any) -> set[str]:
    """The topics a layout names: message paths (`/topic.field`) and topic keys."""
    out: set[str] = set()
    if isinstance(node, dict):
        for k, v in node.items():
            out |= _layout_topics(k) | _layout_topics(v)
    elif isinstance(node, list):
        for v in node:
            out |= _layout_topics(v)
    elif isinstance(node, str) and node.startswith("/"):
        out.add(node.split(".", 1)[0])
    return out


def test_the_shipped_layout_parses_and_names_only_topics_of_the_run(sim_mcap) -> None:
    text = LAYOUT_FILE.read_text(encoding="utf-8")
    assert text == layout_json(IDS)  # the generator's (python -m gcs.foxglove_layout)
    doc = json.loads(text)
    assert doc["version"] == 1 and doc["content"]["type"] == "split"
    panels = re.findall(r'"panelType":"(\w+)"', text)
    # the SDK's panel names (foxglove.layouts): map, 3D, plots, FSM states, log
    assert set(panels) == {"Map", "ThreeDee", "Plot", "StateTransitions", "Log"}, panels
    named = _layout_topics(doc)
    run = {t for t, _, _ in sim_mcap["messages"]}
    assert named and named <= run, named - run
    assert "/uav3/status" in named and "/formation/map" in named


def _served(record: Any, samples: int) -> tuple[Any, Any, list[Any]]:
    ctx = foxglove.Context()
    server = foxglove.start_server(host="127.0.0.1", port=0, capabilities=[Capability.Time],
                                   context=ctx)
    pub = Publisher(Scene.of(SCENARIO), ctx)
    return server, pub, list(record_samples(record, SCENARIO))[:samples]


def test_a_client_to_the_spec_gets_channels_positions_plans_and_simulated_time(sim_mcap,
                                                                                ) -> None:
    server, pub, samples = _served(sim_mcap["record"], 40)
    url = f"ws://127.0.0.1:{server.port}"
    client = FoxgloveClient(url, ["/uav2/fix", "/uav2/plan"]).start()
    try:
        assert client.subscribed.wait(30), client.got.error
        for s in samples:
            server.broadcast_time(round(s.t_s * 1e9))
            pub.log(s)
        want = {("/uav2/fix", round(s.t_s * 1e9)) for s in samples}
        client.wait_for(lambda got: want <= {(t, ns) for t, ns, _ in got.messages}, 60)
    finally:
        got = client.stop()
        server.stop()
    assert got.error is None, got.error
    assert "time" in got.server_info["capabilities"]
    assert set(got.channels) == set(topics_of(IDS))
    assert got.channels["/uav2/fix"]["schemaName"] == "foxglove.LocationFix"
    fixes = [ns for t, ns, _ in got.messages if t == "/uav2/fix"]
    assert fixes == sorted(fixes) and len(fixes) == len(samples)
    assert sum(t == "/uav2/plan" for t, _, _ in got.messages) == len(samples)
    assert got.times_ns and got.times_ns == sorted(got.times_ns)
    assert got.times_ns[-1] == round(samples[-1].t_s * 1e9)


def test_a_stalled_client_never_blocks_the_publisher_nor_the_others(sim_mcap) -> None:
    """A client that subscribes to everything and never reads again: the publisher goes on
    (the SDK queues per client and drops the oldest), another client gets the newest."""
    server, pub, samples = _served(sim_mcap["record"], 10_000)
    url = f"ws://127.0.0.1:{server.port}"
    stalled = FoxgloveClient(url, topics_of(IDS), stalled=True).start()
    reader = FoxgloveClient(url, ["/uav1/fix"]).start()
    try:
        assert stalled.subscribed.wait(30) and reader.subscribed.wait(30)
        rounds = 20  # about 11 MB offered to a client that takes nothing
        for _ in range(rounds):
            for s in samples:
                pub.log(s)
        last = round(samples[-1].t_s * 1e9)
        reader.wait_for(lambda got: sum(t == "/uav1/fix" and ns == last
                                        for t, ns, _ in got.messages) == rounds, 120)
    finally:
        got, jammed = reader.stop(), stalled.stop()
        server.stop()
    assert got.error is None and jammed.error is None, (got.error, jammed.error)
    assert len(jammed.messages) < len(samples) * len(topics_of(IDS))  # it read (almost) none


def test_a_uav_gone_from_the_record_has_no_position_after_it(tmp_path) -> None:
    record = load_record_like(alive_until=3)
    write_mcap(tmp_path / "run.mcap", record, SCENARIO)
    _, messages = read_mcap(tmp_path / "run.mcap")
    fixes = {uid: [ns for t, ns, _ in messages if t == f"/uav{uid}/fix"] for uid in IDS}
    assert fixes[IDS[0]] == [round(k * 1e9) for k in range(4)]  # samples 0..3 only
    assert all(len(fixes[uid]) == 6 for uid in IDS[1:])
    status = [json.loads(d) for t, _, d in messages if t == f"/uav{IDS[0]}/status"]
    assert [s["alive"] for s in status] == [True] * 4 + [False] * 2
    assert status[-1]["north_m"] is None and status[-1]["fsm"] == "-"


def load_record_like(alive_until: int) -> Any:
    """A tiny record of the paper's UAVs: UAV1 gone after sample `alive_until`."""
    from formation_core.record import RunRecord

    T, n = 6, len(IDS)
    states = np.zeros((T, n, 4))
    states[:, :, 1] = np.arange(n) * 1000.0
    alive = np.ones((T, n), bool)
    alive[alive_until + 1:, 0] = False
    states[alive_until + 1:, 0] = np.nan
    return RunRecord(t_s=np.arange(T) * 1.0, ids=np.array(IDS), states=states,
                     commands=np.full((T, n, 2), np.nan), desired=np.full((T, n, 4), np.nan),
                     fsm_state=np.ones((T, n), np.int64),
                     jammer=np.zeros((T, len(radar_keys(SCENARIO))), np.int64),
                     agree=np.ones(T, bool), alive=alive)


@pytest.mark.parametrize(("argv", "says"), [
    (["gcs", "--foxglove", "127.0.0.1:0", "--check"], "needs --scenario"),
    (["gcs", "--foxglove", "nope", "--scenario", str(PAPER), "--check"], "--foxglove"),
    (["up", "paper", "--foxglove", "127.0.0.1:0", "--no-gcs"], "--foxglove"),
])
def test_bad_foxglove_flags_exit_2_with_one_line(argv: list[str], says: str) -> None:
    p = subprocess.run([sys.executable, "-m", "formation_sitl_cli", *argv], cwd=ROOT,
                       capture_output=True, text=True, timeout=120, check=False)
    assert p.returncode == 2, p.stdout + p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and says in p.stderr, p.stderr
