"""Several agents in one process (issue 12): the grouping and the flags, without a run (the
run against `sim` is tests/test_sitl_e2e.py::test_agents_sharing_one_process_give_sims_run)."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from engine.up_plan import agent_groups
from onboard.cli import build_parser, config_from_args, configs_for_count

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"


def test_groups_are_runs_of_consecutive_ids_of_at_most_k() -> None:
    assert agent_groups([1, 2, 3, 5, 6, 7, 8], 3) == [[1, 2, 3], [5, 6, 7], [8]]
    assert agent_groups([3, 1, 2], 1) == [[1], [2], [3]]
    assert agent_groups(list(range(1, 13)), 5) == [[1, 2, 3, 4, 5], [6, 7, 8, 9, 10],
                                                   [11, 12]]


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
    (["up", "paper", "--agents-per-process", "5", "--kill-agent", "2@50"],
     "--kill-agent: needs --agents-per-process 1"),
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
