"""Several agents in one process (issue 12): the grouping and the flags, without a run (the
run against `sim` is tests/test_sitl_e2e.py::test_agents_sharing_one_process_give_sims_run)."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from engine.up_plan import (
    MAX_AGENTS_PER_PROCESS,
    SMALL_FLEET_UAVS,
    Layout,
    UpConfig,
    default_layout,
    layout_facts,
    plan,
    process_groups,
)
from formation_core.scenario import load_scenario
from onboard.cli import build_parser, config_from_args, configs_for_count

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"


def test_groups_are_runs_of_consecutive_ids_of_at_most_k() -> None:
    assert process_groups([1, 2, 3, 5, 6, 7, 8], 3) == [[1, 2, 3], [5, 6, 7], [8]]
    assert process_groups([3, 1, 2], 1) == [[1], [2], [3]]
    assert process_groups(list(range(1, 13)), 5) == [[1, 2, 3, 4, 5], [6, 7, 8, 9, 10],
                                                   [11, 12]]


def test_a_killed_agent_gets_a_process_of_its_own_the_runs_split_around_it() -> None:
    assert process_groups(range(1, 11), 4, alone=[3]) == [[1, 2], [3], [4, 5, 6, 7],
                                                          [8, 9, 10]]
    assert process_groups(range(1, 6), 5, alone=[1, 5]) == [[1], [2, 3, 4], [5]]
    assert process_groups(range(1, 4), 1, alone=[2]) == [[1], [2], [3]]


def test_small_formations_and_real_time_one_per_process_large_ones_grouped() -> None:
    one = Layout(1, 1, "one per process")
    assert default_layout(5, 2, realtime=False) == one  # the paper's layout
    assert default_layout(SMALL_FLEET_UAVS, 2, realtime=False) == one
    assert default_layout(250, 2, realtime=True) == one  # agents would share the GIL late
    # above: one agent process a core, at most 64 agents a process, 25 vehicles a process
    assert default_layout(20, 2, realtime=False) == Layout(10, 25, "grouped")
    assert default_layout(50, 2, realtime=False) == Layout(25, 25, "grouped")
    assert default_layout(250, 2, realtime=False) == Layout(MAX_AGENTS_PER_PROCESS, 25,
                                                            "grouped")
    assert len(process_groups(range(1, 251), MAX_AGENTS_PER_PROCESS)) == 4
    assert default_layout(20, 8, realtime=False) == Layout(3, 25, "grouped")
    for n in (11, 20, 40, 128):
        lay = default_layout(n, 2, realtime=False)
        assert len(process_groups(range(1, n + 1), lay.agents_per_process)) == 2


def test_the_plan_hosts_k_vehicles_per_process_each_on_its_own_api_port(tmp_path: Path
                                                                       ) -> None:
    sc = load_scenario(PAPER)
    cfg = UpConfig(scenario_path=PAPER, scenario=sc, out=tmp_path, agents_per_process=5,
                   vehicles_per_process=3, kill_agent=[(2, 30.0)], layout_rule="flags")
    p = plan(cfg, tmp_path)
    assert [a.uav_ids for a in p.agents] == [(1,), (2,), (3, 4, 5)]  # agent 2 alone
    assert [v.uav_ids for v in p.vehicles] == [(1, 2, 3), (4, 5)]
    assert [v.name for v in p.vehicles] == ["vehicles1-3", "vehicles4-5"]
    argv = p.vehicles[0].argv
    # no --api-url: each hosted vehicle takes its own default API port (wire.ports)
    assert "--api-url" not in argv and argv[argv.index("--count") + 1] == "3"
    assert layout_facts(cfg) == {"rule": "flags", "agents_per_process": 5, "agent_processes": 3,
                                 "vehicles_per_process": 3, "vehicle_processes": 2}
    based = plan(UpConfig(scenario_path=PAPER, scenario=sc, out=tmp_path,
                          vehicles_per_process=3, api_base_port=30000), tmp_path)
    argv = based.vehicles[1].argv  # a base: the first's port, +1 per hosted vehicle
    assert argv[argv.index("--api-url") + 1] == "udpout:127.0.0.1:30003"


def _args(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(["--scenario", str(PAPER), *argv])


def test_each_hosted_agent_gets_its_own_link_log_and_mesh_id(tmp_path: Path) -> None:
    args = _args("--id", "2", "--count", "3", "--log-jsonl", str(tmp_path / "a{id}.jsonl"))
    cfgs = configs_for_count(args, config_from_args(args))
    assert [c.uav_id for c in cfgs] == [2, 3, 4] == [c.mesh.uav_id for c in cfgs]
    assert [c.mavlink_url for c in cfgs] == [f"udpin:127.0.0.1:{p}" for p in (14541, 14542,
                                                                             14543)]
    assert [c.log_jsonl.name for c in cfgs] == ["a2.jsonl", "a3.jsonl", "a4.jsonl"]
    args = _args("--id", "1", "--count", "2", "--mavlink-url", "udpin:127.0.0.1:30000")
    assert [c.mavlink_url for c in configs_for_count(args, config_from_args(args))] == [
        "udpin:127.0.0.1:30000", "udpin:127.0.0.1:30001"]


@pytest.mark.parametrize(("argv", "what"), [
    (["agent", "--id", "4", "--count", "3", "--check"], "--count: ids 4..6: no vehicle 6"),
    (["agent", "--id", "1", "--count", "2", "--log-jsonl", "x.jsonl", "--check"],
     "--log-jsonl: with --count the path needs {id}"),
    (["agent", "--id", "1", "--count", "0", "--check"], "--count: must be >= 1"),
    (["up", "paper", "--vehicles-per-process", "0"],
     "--vehicles-per-process: must be in 1..250"),
    (["up", "paper", "--vehicles-per-process", "251"],
     "--vehicles-per-process: must be in 1..250"),
    (["up", "paper", "--vehicles-per-process", "x"],
     "--vehicles-per-process: invalid int value"),
    (["up", "paper", "--agents-per-process", "5", "--realtime"],
     "--agents-per-process: lockstep only"),
    (["up", "paper", "--agents-per-process", "0"], "--agents-per-process: must be in 1..250"),
])
def test_bad_grouping_flags_exit_2_with_one_line(argv: list[str], what: str) -> None:
    if argv[0] == "agent":
        argv = [*argv, "--scenario", str(PAPER)]
    p = subprocess.run([sys.executable, "-m", "formation_sitl_cli", *argv], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stdout + p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and what in lines[0], lines


LINES_AND_LOGS = r"""
import logging, sys, threading
from wire.cli import print_line
logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(threadName)s %(message)s")
def one(i):
    for k in range(300):
        print_line({"ready": "agent", "id": i, "k": k, "pad": "x" * 200})
        logging.info("agent %d: mesh open, waiting for vehicle (lockstep) %d", i, k)
ts = [threading.Thread(target=one, args=(i,)) for i in range(8)]
for t in ts: t.start()
for t in ts: t.join()
"""


def test_json_lines_stay_whole_beside_other_threads_logs(tmp_path: Path) -> None:
    """As `up` runs its children: unbuffered, stdout and stderr in one file. Eight threads
    print JSON lines while logging; every line `up` reads back must parse (print's separate
    newline write let a log record split a readiness line)."""
    import json
    import os

    log = tmp_path / "children.log"
    with log.open("wb") as fh:
        subprocess.run([sys.executable, "-c", LINES_AND_LOGS], cwd=ROOT, stdout=fh,
                       stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"},
                       timeout=120, check=True)
    lines = log.read_text().splitlines()
    readiness = [json.loads(x) for x in lines if x.startswith("{")]
    assert len(readiness) == 8 * 300
    assert all(x.startswith("{") or x.startswith("MainThread") or x.startswith("Thread-")
               for x in lines), [x for x in lines if "{" in x and not x.startswith("{")][:3]
