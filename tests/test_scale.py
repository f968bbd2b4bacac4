"""Scale (issue 12): `sim` on several cores (threads, shard processes) gives the same run,
the memory bus decodes a payload once for every receiver, range links found without the
all-pairs matrix agree."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import multiprocessing
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from proc_support import alive, children_of

from engine import shards, stepping
from engine.shards import run_sim
from formation_core import constraints
from formation_core.constraints import COMM_ALL_PAIRS, COMM_CONNECTED, COMM_NONE
from formation_core.dmpc import JAM_SELF, DmpcProblem, DmpcWeights, dmpc_cost_kernel
from formation_core.geometry import pairwise_distances
from formation_core.plan import FormationView, Plan
from formation_core.radio import RadioModel
from formation_core.scenario import ScenarioEvent, load_scenario
from onboard.mesh import MeshConfig
from onboard.mesh_memory import MemoryBus, MemoryMesh
from wire.keys import plan_key
from wire.plan_codec import encode_plan

ROOT = Path(__file__).resolve().parents[1]


def _per_step(points: np.ndarray, d_com_m: float) -> np.ndarray:
    return np.stack([constraints.components(pairwise_distances(points[:, s, 0], points[:, s, 1])
                                            <= d_com_m) for s in range(points.shape[1])], axis=1)


@pytest.mark.parametrize("k", [1, 7, constraints.KD_TREE_FROM - 1, constraints.KD_TREE_FROM,
                               150])
def test_link_components_are_each_steps_components(k: int) -> None:
    rng = np.random.default_rng(k)
    for trial in range(20):
        n = int(rng.integers(1, 9))
        pts = rng.random((k, n, 2)) * rng.uniform(2000.0, 40000.0)
        if trial % 2:  # on a 1 km lattice: pairs exactly d_com apart must link as before
            pts = np.round(pts / 1000.0) * 1000.0
        got = constraints.link_components(pts, 2000.0)
        assert got.shape == (k, n) and got.dtype == np.int64
        assert np.array_equal(got, _per_step(pts, 2000.0)), (k, trial)


def test_link_components_of_nothing() -> None:
    assert constraints.link_components(np.zeros((0, 8, 2)), 1.0).shape == (0, 8)


def _run_key(result) -> tuple:  # type: ignore[no-untyped-def]
    rec = result.record
    arrays = tuple(
        (f.name, getattr(rec, f.name).tobytes() if isinstance(getattr(rec, f.name), np.ndarray)
         else repr(getattr(rec, f.name)))
        # the solve times are wall clock, the rest the run's
        for f in dataclasses.fields(rec) if f.name not in ("solve_ms", "step_solve_ms"))
    report = {k: v for k, v in result.report.items() if k not in ("solve_ms", "wall_s")}
    return arrays, repr(report)


def test_sim_on_three_threads_is_the_serial_run_bit_for_bit() -> None:
    """20 agents, a loss model and a turn: the agents' solves of each step run side by side
    and the run (every recorded array, the report but its timings) is unchanged."""
    sc = dataclasses.replace(load_scenario(ROOT / "scenarios" / "grid20.toml"), duration_s=12.0)
    sc = dataclasses.replace(sc, network=dataclasses.replace(sc.network, loss=0.1))
    serial = run_sim(sc, threads=1)
    threaded = run_sim(sc, threads=3)
    assert serial.record.states.shape[1] == 20  # (steps, UAVs, 4)
    assert any(t["to"] == "S2" for t in serial.report["fsm_timeline"])  # it did solve
    assert _run_key(threaded) == _run_key(serial)


@pytest.mark.parametrize("flag", ["threads", "jobs"])
def test_threads_or_jobs_below_one_are_refused(flag: str) -> None:
    sc = load_scenario(ROOT / "scenarios" / "paper.toml")
    with pytest.raises(ValueError, match=flag):
        run_sim(sc, **{flag: 0})
    proc = subprocess.run([sys.executable, "-m", "formation_sitl_cli", "sim", "paper",
                           f"--{flag}", "0", "--out", "/nonexistent/never"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [f"formation-sitl sim: --{flag}: must be >= 1"]


# --------------------------------------------------------------------------- shards


def test_sim_in_shard_processes_is_the_serial_run_bit_for_bit() -> None:
    """20 agents with loss in 3 uneven shards (7, 7, 6 UAVs), and in 2 shards solving on 2
    threads each: every recorded array and the report but its timings are the serial run's."""
    sc = dataclasses.replace(load_scenario(ROOT / "scenarios" / "grid20.toml"), duration_s=12.0)
    sc = dataclasses.replace(sc, network=dataclasses.replace(sc.network, loss=0.1))
    serial = run_sim(sc, jobs=1)
    assert any(t["to"] == "S2" for t in serial.report["fsm_timeline"])
    assert serial.report["radio"]["loss"] > 0  # the loss model drew
    before = set(multiprocessing.active_children())
    assert _run_key(run_sim(sc, jobs=3)) == _run_key(serial)
    assert _run_key(run_sim(sc, jobs=2, threads=2)) == _run_key(serial)
    assert set(multiprocessing.active_children()) == before  # every shard process stopped


def test_spawned_shards_with_a_crashed_agent_are_the_serial_run() -> None:
    """With another thread running a fork is not safe: the shards are spawned (the scenario
    pickled), and an agent the clock takes out mid-run (agent_crash) is the serial run's."""
    sc = load_scenario(ROOT / "scenarios" / "paper.toml")
    crash = ScenarioEvent(t_s=20.0, event="agent_crash", id=2)
    sc = dataclasses.replace(sc, duration_s=40.0, events=(*sc.events, crash))
    serial = run_sim(sc, jobs=1)
    assert serial.report["deaths"] == [{"uav": 2, "process": "agent2", "k": 20,
                                        "at_sim_s": 20.0, "reason": "agent_crash"}]
    assert shards._context().get_start_method() == "fork"
    stop = threading.Event()
    other = threading.Thread(target=stop.wait, daemon=True)
    other.start()
    try:
        assert shards._context().get_start_method() == "spawn"
        sharded = run_sim(sc, jobs=2)
    finally:
        stop.set()
        other.join()
    assert _run_key(sharded) == _run_key(serial)


def test_a_failing_shard_fails_the_run_and_leaves_no_process(
        monkeypatch: pytest.MonkeyPatch) -> None:
    sc = dataclasses.replace(load_scenario(ROOT / "scenarios" / "paper.toml"), duration_s=10.0)
    step = stepping.Shard.step

    def failing(self: stepping.Shard, tick, heard):  # type: ignore[no-untyped-def]
        if tick.k == 3 and 5 in self.uavs:
            raise ValueError("shard test failure")
        return step(self, tick, heard)

    monkeypatch.setattr(stepping.Shard, "step", failing)  # a forked shard inherits it
    before = set(multiprocessing.active_children())
    with pytest.raises(RuntimeError, match=r"(?s)^shard 1 failed.*shard test failure"):
        run_sim(sc, jobs=2, threads=2)
    assert set(multiprocessing.active_children()) == before
    assert not [t for t in threading.enumerate() if t.name.startswith("solve")]


@pytest.mark.parametrize(("n", "jobs", "sizes"), [(20, 3, [7, 7, 6]), (5, 2, [3, 2]),
                                                  (3, 8, [1, 1, 1]), (4, 1, [4])])
def test_shards_are_contiguous_and_even(n: int, jobs: int, sizes: list[int]) -> None:
    ids = list(range(1, n + 1))
    groups = shards.shard_ids(ids, jobs)
    assert [len(g) for g in groups] == sizes
    assert [i for g in groups for i in g] == ids


def test_the_sim_command_on_two_jobs_writes_the_one_process_outputs(tmp_path: Path) -> None:
    text = (ROOT / "scenarios" / "turns.toml").read_text()
    path = tmp_path / "turns30.toml"
    path.write_text(re.sub(r"(?m)^duration_s = .*$", "duration_s = 30.0", text, count=1))
    outs = {}
    for jobs in (1, 2):
        out = tmp_path / f"jobs{jobs}"
        proc = subprocess.run([sys.executable, "-m", "formation_sitl_cli", "sim", str(path),
                               "--jobs", str(jobs), "--no-figures", "--out", str(out)],
                              cwd=ROOT, capture_output=True, text=True, timeout=300,
                              check=False)
        assert proc.returncode == 0, proc.stderr
        outs[jobs] = out
    assert (outs[1] / "trajectories.npz").read_bytes() == \
        (outs[2] / "trajectories.npz").read_bytes()
    reports = [{k: v for k, v in json.loads((o / "report.json").read_text()).items()
                if k not in ("solve_ms", "wall_s")} for o in outs.values()]
    assert reports[0] == reports[1]


def _plan(sender: int) -> Plan:
    x = np.array([0.0, 0.0, 150.0, 0.0])
    return Plan(sender=sender, seq=1, t0_s=1.0, dt_s=1.0, state0=x, states=np.tile(x, (8, 1)),
                view=FormationView())


def test_the_bus_decodes_a_put_once_and_receivers_cannot_change_it() -> None:
    bus = MemoryBus()
    meshes = [MemoryMesh(MeshConfig(formation_id="f", uav_id=i, lockstep=True), RadioModel(),
                         bus).open() for i in (1, 2, 3)]
    for m in meshes:
        m.set_alive([1, 2, 3])
    calls = []
    inner = bus.decode_plan
    bus.decode_plan = lambda data: calls.append(1) or inner(data)
    meshes[0].publish(_plan(1))
    assert len(calls) == 1
    got = [m.poll(2.0, (0.0, 0.0)).plans[1].plan for m in meshes[1:]]
    assert got[0] is got[1]
    with pytest.raises(ValueError, match="read-only"):
        got[0].states[0, 0] = 1.0
    bad = encode_plan(_plan(1))[:-3]  # truncated: every receiver counts its drop
    bus.put_plan(meshes[0], plan_key("f", 1), bad)
    assert len(calls) == 2
    for m in meshes[1:]:
        assert m.counters["dropped_malformed"] == 1
    for m in meshes:
        m.close()


# --------------------------------------------------------------------------- neighbourhood


def _line_problem(comm: int, *, jam: float = -1.0, ewr_jam: float = -1.0,
                  ewr_east_m: float = 30000.0,
                  adr: tuple[float, float, float] = (60000.0, 1000.0, 8000.0)) -> DmpcProblem:
    """UAV 50 of a 100-UAV line (1.5 km apart, eastbound at 150 m/s): 99 neighbours, of which
    a handful are within reach of the 8-step horizon."""
    n = 8
    times = np.arange(1, n + 1, dtype=float)
    north = (np.arange(100) - 50) * 1500.0
    others = np.delete(north, 50)
    nb = np.stack([np.repeat(others[:, None], n, axis=1),
                   np.repeat((150.0 * times)[None, :], 99, axis=0)], axis=-1)  # (99, N, 2)
    comp = constraints.link_components(nb, 2000.0)
    desired = np.stack([np.zeros(n), 150.0 * times, np.full(n, 150.0), np.full(n, math.pi / 2)],
                       axis=1)
    return DmpcProblem(
        x0=np.array([0.0, 0.0, 150.0, math.pi / 2]), desired=desired, vehicle=_vehicle(),
        weights=DmpcWeights(1e-4, 2e-3, 4.0, 2.0), neighbours=nb, neighbour_component=comp,
        d_safe_m=500.0, d_com_m=2000.0, margin_m=60.0, comm_mode=comm,
        ewr=np.array([[0.0, ewr_east_m, 12000.0, 1500.0, ewr_jam]]),
        adr=np.array([[*adr, 500.0, math.radians(5.0), jam]]),
        neighbour_clearance_m=np.where(np.arange(99) == 52, 3000.0, 0.0))


def _vehicle():  # type: ignore[no-untyped-def]
    from formation_core.vehicle import VehicleParams
    return VehicleParams(dt_s=1.0, v_min_mps=100.0, v_max_mps=200.0, dv_max_mps2=20.0,
                         dheading_max_rps=math.radians(5.0), alpha_v=2.0, alpha_heading=2.0,
                         heading_min_rad=math.nan, heading_max_rad=math.nan)


def _particles(problem: DmpcProblem, m: int = 600) -> np.ndarray:
    lo, hi = problem.bounds()
    return np.random.default_rng(3).uniform(lo, hi, size=(m, lo.size))


@pytest.mark.parametrize("comm", [COMM_NONE, COMM_CONNECTED])
def test_the_interacting_neighbours_give_the_same_cost(comm: int) -> None:
    full = _line_problem(comm)
    small = full.interacting()
    kept = small.neighbours.shape[0]
    assert 2 <= kept <= 8, kept  # of 99: the two beside it, and the clear-of one (3 km)
    U = _particles(full)
    c_full, g_full = dmpc_cost_kernel(U, full.pack())
    c_small, g_small = dmpc_cost_kernel(U, small.pack())
    assert np.array_equal(c_full, c_small)
    if comm == COMM_NONE:  # collision and radars only: exactly the same violations
        assert np.array_equal(g_full, g_small)
    else:  # a link term can differ only for a plan that breaks its links by > margin
        ok = g_full < full.margin_m
        assert ok.sum() > 50 and np.allclose(g_full[ok], g_small[ok], rtol=0, atol=1e-9)


def test_a_far_jammer_is_kept_and_its_column_follows_it() -> None:
    # an ADR 12 km north, jammed by neighbour 53, 6 km north: out of reach, but its strobe
    # is what hides this UAV
    full = _line_problem(COMM_CONNECTED, jam=53.0, adr=(12000.0, 0.0, 12000.0))
    small = full.interacting()
    j = int(small.adr[0, 5])
    assert small.neighbours.shape[0] < 10
    assert np.array_equal(small.neighbours[j], full.neighbours[53])
    U = _particles(full)
    g_full = dmpc_cost_kernel(U, full.pack())[1]
    assert (g_full > 0).any() and (g_full == 0).any()  # the strobe matters to these plans
    assert np.array_equal(g_full, dmpc_cost_kernel(U, small.pack())[1])


def test_a_jammer_keeps_everyone_its_radar_can_see() -> None:
    # this UAV jams an EWR 9 km east of it (and sits inside its range: the jammer may)
    full = _line_problem(COMM_CONNECTED, ewr_jam=float(JAM_SELF), ewr_east_m=9000.0)
    small = full.interacting()
    near_radar = np.hypot(full.neighbours[..., 0] - 0.0, full.neighbours[..., 1] - 9000.0)
    need = int((near_radar <= 12000.0 + 60.0).any(axis=1).sum())
    assert need > 0 and small.neighbours.shape[0] >= need
    U = _particles(full)
    g_full = dmpc_cost_kernel(U, full.pack())[1]
    g_small = dmpc_cost_kernel(U, small.pack())[1]
    assert np.array_equal(g_full, g_small)  # its share of the shadow counts them all


def test_all_pairs_communication_keeps_every_neighbour() -> None:
    full = _line_problem(COMM_ALL_PAIRS)
    assert full.interacting() is full


# --------------------------------------------------------------------------- membership


def _line_scenario(count: int, spacing_m: float, duration_s: float):  # type: ignore[no-untyped-def]
    """grid20's sky with a generated line abreast: each UAV hears only the UAVs beside it
    (1.5 km apart, d_com 2 km), so news of the far end crosses count - 1 hops."""
    import tomllib

    from formation_core.scenario import parse_scenario

    doc = tomllib.loads((ROOT / "scenarios" / "grid20.toml").read_text())
    doc.pop("vehicles")
    doc["formation"] = {"d_safe_m": 400.0, "d_com_m": 2000.0, "comm": "connected",
                        "pattern": "line", "count": count, "spacing_m": spacing_m,
                        "start_scatter_m": 50.0}
    doc["threats"] = {}
    doc["scenario"]["duration_s"] = duration_s
    doc["reference"]["segments"] = [{"until_s": duration_s, "speed_mps": 150.0,
                                     "turn_rate_dps": 0.0}]
    return parse_scenario(doc)


def test_a_long_line_keeps_its_members_across_many_hops(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """14 abreast, 13 hops end to end: a time stamp relayed to the far end is 13 s old, past
    the 5 s plan timeout, yet every agent counts all 14 as members to the end, because the
    news keeps advancing (judged by time stamps alone, UAV 1 kept only UAVs 1-7)."""
    from formation_core.agent import FormationAgent

    sc = _line_scenario(14, 1500.0, 40.0)
    assert sc.fsm.plan_timeout_s < 13
    members: dict[int, frozenset[int]] = {}
    finish = FormationAgent.finish_step

    def spy(self, pending, sol):  # type: ignore[no-untyped-def]
        out = finish(self, pending, sol)
        members[self.id] = out.view.members
        return out

    monkeypatch.setattr(FormationAgent, "finish_step", spy)
    result = run_sim(sc, threads=2)
    assert members == {i: frozenset(range(1, 15)) for i in range(1, 15)}, {
        i: sorted(m) for i, m in members.items() if len(m) < 14}
    events = [(t["t_s"], t["event"]) for t in result.report["fsm_timeline"]]
    assert not [e for e in events if e[1] in ("I5", "I6") and e[0] > 0], events
    assert any(t["to"] == "S3" for t in result.report["fsm_timeline"]), events
    assert result.report["comm_violations"] == 0
    assert result.report["separation_violations"] == 0


def test_news_counts_while_it_advances_and_only_when_too_old_for_its_stamp() -> None:
    from formation_core.agent import FormationAgent
    from formation_core.membership import KnownState, present_ids
    from formation_core.scenario import load_scenario

    known = {1: KnownState(100.0, 0.0, 0.0, 150.0, 0.0), 9: KnownState(90.0, 0.0, 0.0, 150.0, 0.0)}
    assert 9 not in present_ids(100.0, known, {}, 5.0)  # its stamp is 10 s old
    assert 9 in present_ids(100.0, known, {}, 5.0, {9: 96.0})  # but it moved on 4 s ago
    assert 9 not in present_ids(100.0, known, {}, 5.0, {9: 94.0})  # not for 6 s: gone

    agent = FormationAgent(load_scenario(ROOT / "scenarios" / "paper.toml"), 1)
    x = np.array([0.0, 0.0, 150.0, 0.0])

    def relay(t0_s: float, entries: tuple) -> Plan:
        return Plan(sender=2, seq=int(t0_s), t0_s=t0_s, dt_s=1.0, state0=x,
                    states=np.tile(x, (8, 1)), view=FormationView(known=entries))

    agent._merge(50.0, x, {2: relay(49.0, ((3, 47.0, 0.0, 0.0, 150.0, 0.0),))})
    assert agent.known[3].t_s == 47.0 and 3 not in agent.advanced  # 3 s old: its stamp says
    agent._merge(51.0, x, {2: relay(50.0, ((4, 40.0, 0.0, 0.0, 150.0, 0.0),))})
    assert agent.advanced == {4: 51.0}  # 11 s old news of 4, newer than any before
    agent._merge(52.0, x, {2: relay(51.0, ((4, 40.0, 0.0, 0.0, 150.0, 0.0),))})
    assert agent.advanced == {4: 51.0}  # the same news again: not an advance


def test_only_vehicles_that_may_come_near_get_a_track() -> None:
    from formation_core.agent import FormationAgent
    from formation_core.membership import KnownState

    sc = _line_scenario(100, 1500.0, 10.0)
    agent = FormationAgent(sc, 50)
    own = np.array([0.0, 0.0, 150.0, 0.0])
    for i in range(1, 101):  # abreast on the east axis, 1.5 km apart, news of now
        agent.known[i] = KnownState(10.0, 0.0, (i - 50) * 1500.0, 150.0, 0.0)
    # 40 s old news, 9 km off: may be here
    agent.known[90] = KnownState(-30.0, 0.0, 9000.0, 150.0, 0.0)
    others = [i for i in range(1, 101) if i != 50]
    kept = agent.problems.may_interact(10.0, own, agent.view, others)
    # 8 s at 210 m/s each, plus d_com + margin + 100 m: within 5.58 km, so 4.5 km in, 6 km out
    assert set(kept) == {47, 48, 49, 51, 52, 53, 90}, kept
    # a member heard within the plan timeout is a node of the link graph: kept however far
    agent.view = dataclasses.replace(agent.view, members=frozenset({50, 80}))
    assert 80 in agent.problems.may_interact(10.0, own, agent.view, others)
    agent.view = dataclasses.replace(agent.view, members=frozenset({50}),
                                     sensed=frozenset({"ewr0"}), jammers=(("ewr0", 7),))
    assert 7 in agent.problems.may_interact(10.0, own, agent.view, others)  # the jammer, 64 km off
    agent.view = dataclasses.replace(agent.view, jammers=(("ewr0", 50),))
    # it jams: all of them
    assert agent.problems.may_interact(10.0, own, agent.view, others) == others


@contextlib.contextmanager
def _sim_session(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[str], int]]:
    """`sim grid20 --jobs 2` in a session of its own, with SIGINT handled as at a terminal
    (a shell's background job would ignore it), well into its run: it and its shard
    process. Whatever is left of the session is killed afterwards."""
    code = ("import os, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler);"
            " sys.argv[0] = 'formation-sitl'; from formation_sitl_cli import main;"
            " sys.exit(main())")
    proc = subprocess.Popen([sys.executable, "-c", code, "sim", "grid20", "--jobs", "2",
                             "--no-figures", "--out", str(tmp_path / "out")], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 60.0
        while not children_of(proc.pid):
            assert proc.poll() is None and time.monotonic() < deadline, "no shard started"
            time.sleep(0.05)
        (shard,) = children_of(proc.pid)
        time.sleep(1.0)  # well into the run
        yield proc, shard
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()


def _wait_gone(pid: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while alive(pid):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def test_ctrl_c_stops_sim_and_its_shards(tmp_path: Path) -> None:
    with _sim_session(tmp_path) as (proc, shard):
        os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C reaches the whole foreground group
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 130
        assert err.strip().splitlines() == ["formation-sitl sim: interrupted; nothing written"]
        assert _wait_gone(shard, 10.0)
        assert not (tmp_path / "out" / "report.json").exists()


def test_a_second_ctrl_c_ends_sim_at_once_and_cleanly(tmp_path: Path) -> None:
    """Two SIGINTs a few ms apart: the second may land inside the compiled solver, or as
    sim exits, and still no traceback, exit 130, no shard left."""
    for trial in range(6):  # the first handler failed about half of such pairs
        with _sim_session(tmp_path / str(trial)) as (proc, shard):
            os.killpg(proc.pid, signal.SIGINT)
            time.sleep(0.003 * trial)
            os.killpg(proc.pid, signal.SIGINT)
            _, err = proc.communicate(timeout=30)
            assert proc.returncode == 130, err
            lines = err.strip().splitlines()
            assert lines and all(x.startswith("formation-sitl sim: interrupted") for x in lines)
            assert _wait_gone(shard, 10.0)


def test_a_shard_ends_when_sim_is_killed(tmp_path: Path) -> None:
    """SIGKILL leaves sim no say: its shard sees its pipe close and ends by itself."""
    with _sim_session(tmp_path) as (proc, shard):
        proc.kill()
        proc.communicate(timeout=30)
        assert _wait_gone(shard, 10.0), "the shard outlived sim"


def test_a_shard_that_dies_fails_sim_in_one_line(tmp_path: Path) -> None:
    with _sim_session(tmp_path) as (proc, shard):
        os.kill(shard, signal.SIGKILL)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 1
        assert err.strip().splitlines() == [
            "formation-sitl sim: shard 1 ended without an answer; nothing written"]
        assert not (tmp_path / "out" / "report.json").exists()
