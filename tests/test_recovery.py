"""Issue 26 without a SITL: the clock's journal and its resume, the lockstep resend, a
restarted ground station's tlog, the fault flags, and how deaths and an early end read.

A journaled clock replayed into a fresh one must be the same clock (its record, its deaths,
the tick it was at); a journal `sim` wrote must hold `sim`'s record bit for bit.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_lockstep_core import IDS, SCENARIO, agent_step, vehicle_step

import engine.shards as shards
from clock.core import LockstepClock
from clock.journal import (
    JournalError,
    JournalWriter,
    read_journal,
    record_from_journal,
    resume,
    scenario_hash,
)
from engine.faults import Fault, parse_fault
from engine.outcome import _merge_clock_deaths
from formation_core.errors import ConfigError
from formation_core.scenario import load_scenario
from gcs.link import TlogWriter, whole_records
from gcs.tlog import tlog_gap
from vehicle_sim.lockstep import LockstepFleet
from wire.lockstep import Tick, TickBox, decode_tick, encode
from wire.rundir import summary_line

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"


def journaled_clock(path: Path, steps: int, die: tuple[int, int] | None = None
                    ) -> tuple[LockstepClock, list[Tick]]:
    """A clock fed `steps` complete steps (agent `die[0]` dying in step `die[1]`),
    journaling to `path`; the ticks it released."""
    clock = LockstepClock(SCENARIO)
    journal = JournalWriter(path, SCENARIO, scenario_hash(PAPER))
    clock.on_step, clock.on_death = journal.step, journal.death
    ticks = [clock.tick()]
    for k in range(steps):
        if die is not None and k == die[1]:
            clock.mark_dead(die[0], "agent", "liveliness")
        for i in IDS:
            clock.on_vehicle(vehicle_step(i, k))
            if i not in clock.dead_agents:
                clock.on_agent(agent_step(i, k))
        assert clock.complete()
        ticks.append(clock.advance())
    journal.close()
    return clock, ticks


def test_a_clock_resumed_from_its_journal_is_the_same_clock(tmp_path: Path) -> None:
    path = tmp_path / "journal.jsonl"
    clock, ticks = journaled_clock(path, 12, die=(4, 7))
    again = resume(LockstepClock(SCENARIO), read_journal(path, SCENARIO, scenario_hash(PAPER)))
    assert again.k == clock.k == 12 and again.tick() == ticks[-1] == clock.tick()
    assert again.deaths == clock.deaths and again.dead_agents == {4}
    a, b = clock.record.build(), again.record.build()
    for name in ("states", "commands", "desired", "fsm_state", "alive", "acting", "reference"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
    assert a.solve_ms == b.solve_ms and a.transitions == b.transitions
    # what a resumed clock asks for again differs from anything its predecessor put
    assert decode_tick(encode(Tick(k=3, t_s=3.0, alive=(1,), resend=1000))).resend == 1000


def test_a_journal_cut_in_its_last_line_resumes_at_the_step_before(tmp_path: Path) -> None:
    path = tmp_path / "journal.jsonl"
    _, ticks = journaled_clock(path, 9)
    text = path.read_text()
    path.write_text(text[: text.rstrip("\n").rfind("\n") + 25])  # step 8 half written
    again = resume(LockstepClock(SCENARIO), read_journal(path, SCENARIO))
    assert again.k == 8 and again.tick() == ticks[8]


@pytest.mark.parametrize("damage, match", [
    (lambda t: t.replace('{"k":3', '{"k":x', 1), "line 5 is not JSON"),
    (lambda t: "\n".join(t.splitlines()[1:]) + "\n", "no version-1 journal header"),
    (lambda t: t.replace('"scenario":"paper"', '"scenario":"other"'), "of scenario 'other'"),
    (lambda t: t.replace('{"k":3,', '{"k":4,', 1), "line 5 is step 4, expected 3"),
])
def test_a_damaged_or_foreign_journal_is_refused_with_one_line(tmp_path, damage, match):
    path = tmp_path / "journal.jsonl"
    journaled_clock(path, 6)
    path.write_text(damage(path.read_text()))
    with pytest.raises(JournalError, match=match):
        resume(LockstepClock(SCENARIO), read_journal(path, SCENARIO))


def test_clock_resume_without_a_usable_journal_exits_2_naming_it(tmp_path: Path) -> None:
    def clock(*flags: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "formation_sitl_cli", "clock",
                               "--scenario", str(PAPER), *flags], cwd=ROOT, text=True,
                              capture_output=True, timeout=60)
    p = clock("--resume")
    assert p.returncode == 2 and "--resume: needs --journal FILE or --out DIR" in p.stderr
    bad = tmp_path / "j.jsonl"
    bad.write_text('{"journal": 1, "scenario": "paper", "sha256": "0", "steps": 200}\n')
    p = clock("--resume", "--journal", str(bad))
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "sha256 differs" in p.stderr


def test_sims_run_journaled_is_sims_record_bit_for_bit(tmp_path, monkeypatch) -> None:
    """The clock `sim` steps with, journaling: the journal's record is the run's."""
    path = tmp_path / "journal.jsonl"
    short = tmp_path / "paper12.toml"
    short.write_text(PAPER.read_text().replace("duration_s = 200.0", "duration_s = 12.0"))
    sc = load_scenario(short)

    class Journaled(LockstepClock):
        def __init__(self, scenario):
            super().__init__(scenario)
            w = JournalWriter(path, scenario, scenario_hash(short))
            self.on_step, self.on_death = w.step, w.death

    monkeypatch.setattr(shards, "LockstepClock", Journaled)
    result = shards.run_sim(sc)
    rec = record_from_journal(path, sc)
    for name in ("t_s", "states", "commands", "desired", "fsm_state", "jammer", "alive"):
        assert np.array_equal(getattr(rec, name), getattr(result.record, name),
                              equal_nan=True), name
    assert rec.solve_cost == result.record.solve_cost
    # and `plot` reads it: a directory with only the journal and its scenario
    (tmp_path / "scenario.toml").write_text(short.read_text())
    p = subprocess.run([sys.executable, "-m", "formation_sitl_cli", "plot", str(tmp_path),
                        "--out", str(tmp_path / "figs")], cwd=ROOT, text=True,
                       capture_output=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "journal.jsonl" in (tmp_path / "figs" / "summary.md").read_text()


# --------------------------------------------------------------------------- resend


def test_vehicles_say_their_last_two_steps_again_once_per_request() -> None:
    said = []
    fleet = LockstepFleet([], said.append)
    fleet._said = {1: {4: vehicle_step(1, 4), 5: vehicle_step(1, 5)}}
    assert fleet.say_again(0) == 0 and said == []  # no request yet
    assert fleet.say_again(7) == 2 and [s.k for s in said] == [4, 5]
    assert fleet.say_again(7) == 0 and len(said) == 2  # the same request: once
    box = TickBox()
    box.add(Tick(k=5, t_s=5.0, alive=(1,), resend=7))
    assert box.resend == 7


# --------------------------------------------------------------------------- the tlog


def test_a_restarted_station_appends_after_its_predecessors_last_whole_record(tmp_path):
    from pymavlink.dialects.v20 import common as mavlink2

    path = tmp_path / "run.tlog"
    mav = mavlink2.MAVLink(None, srcSystem=1)

    def frame(t_ms: int) -> bytes:
        return mav.system_time_encode(0, t_ms).pack(mav)

    with TlogWriter(path) as w:
        for t in (100, 200, 300):
            w.write(frame(t), 1.0)
    whole = path.stat().st_size
    with path.open("ab") as f:  # its predecessor died half-way through a record
        f.write(b"\x00" * 8 + frame(400)[:7])
    assert whole_records(path.read_bytes()) == whole
    with TlogWriter(path, append=True) as w:
        assert w.start_offset == whole
        for t in (900, 1000):
            w.write(frame(t), 2.0)
    assert tlog_gap(path, whole) == [0.3, 0.9]


# --------------------------------------------------------------------------- flags


@pytest.mark.parametrize("kind, text, match", [
    ("kill-router", "x", "expected SIM_SECONDS"),
    ("stop-agent", "3", "expected ID@SIM_SECONDS"),
    ("stop-agent", "9@10", "9 is not a vehicle"),
    ("kill-clock", "200", "not before the scenario's end"),
    ("kill-clock", "-1", "expected SIM_SECONDS"),
])
def test_a_bad_fault_flag_is_one_error_naming_it(kind, text, match) -> None:
    with pytest.raises(ConfigError, match=match) as err:
        parse_fault(kind, text, tuple(IDS), SCENARIO.duration_s)
    assert str(err.value).startswith(f"--{kind} ")
    assert parse_fault("stop-agent", "3@60", tuple(IDS), 200.0) == Fault("stop-agent", 60.0, 3)


@pytest.mark.parametrize("flags, match", [
    (["--kill-router", "10", "--zenoh-connect", "tls/127.0.0.1:7447"], "not up's"),
    (["--kill-gcs", "10", "--no-gcs"], "no ground station"),
    (["--kill-clock", "10", "--realtime"], "lockstep only"),
    (["--stop-agent", "3@10", "--kill-agent", "3@20"], "killed by --kill-agent too"),
])
def test_up_refuses_faults_it_cannot_inject(flags, match) -> None:
    p = subprocess.run([sys.executable, "-m", "formation_sitl_cli", "up", str(PAPER),
                        "--out", "/nonexistent/x", *flags], cwd=ROOT, text=True,
                       capture_output=True, timeout=60)
    assert p.returncode == 2 and match in p.stderr, p.stderr


# --------------------------------------------------------------------------- how it reads


def test_a_token_lost_while_its_process_ran_is_a_lease_death() -> None:
    deaths = [{"process": "agent2", "uav": 2, "returncode": -9},
              {"process": "agent3", "uav": 3, "signal": "SIGSTOP", "killed_by": "--stop-agent"}]
    seen = [{"process": "agent2", "uav": 2, "at_sim_s": 8.0, "reason": "liveliness"},
            {"process": "agent3", "uav": 3, "at_sim_s": 9.0, "reason": "liveliness"},
            {"process": "agent4", "uav": 4, "at_sim_s": 10.0, "reason": "liveliness"},
            {"process": "agent5", "uav": 5, "at_sim_s": 11.0, "reason": "hang"},
            {"process": "vehicle1", "uav": 1, "at_sim_s": 12.0, "reason": "liveliness"},
            {"process": "agent1", "uav": 1, "at_sim_s": 12.0, "reason": "liveliness"}]
    _merge_clock_deaths(deaths, seen, {("agent", 4): "agents4-5", ("agent", 5): "agents4-5"})
    by = {d["process"]: d for d in deaths}
    assert by["agent2"]["seen_by_clock"] == "liveliness"  # it exited: up saw its status
    assert by["agent3"]["seen_by_clock"] == "lease"  # stopped, asked for
    assert by["agents4-5"] == {"process": "agents4-5", "uav": 4, "at_sim_s": 10.0,
                               "seen_by_clock": "lease"}  # not asked for; its host named
    assert by["vehicle1"]["seen_by_clock"] == "liveliness"
    assert "agent1" not in by  # its vehicle's death took it


def test_the_summary_line_of_an_early_end_says_how_far_it_got() -> None:
    r = {"vehicles": 5, "duration_s": 48.0, "optimizer": "rqpso", "min_separation_m": 560.0,
         "separation_violations": 0, "nfz_incursions": 0, "radar_detections": 0,
         "comm_violations": 0, "disconnected_steps": 0, "solve_ms": {"p50": 3.0},
         "incomplete": True, "sim_time_reached_s": 48.0, "scenario_duration_s": 200.0,
         "recovered": [{"process": "router"}]}
    line = summary_line("paper", r, Path("out"))
    assert "5 UAVs, INCOMPLETE: 48 of 200 s flown, the counts cover those" in line
    assert "RECOVERED 1 restart(s) (router)" in line
    assert "INCOMPLETE" not in summary_line("paper", {**r, "incomplete": False}, Path("o"))
    json.dumps(r)


def test_a_resume_after_a_cut_line_leaves_a_journal_that_resumes_again(tmp_path) -> None:
    path = tmp_path / "journal.jsonl"
    journaled_clock(path, 6)
    with path.open("a") as f:
        f.write('{"k":6,"vehicles":[{"v":1,')  # the clock died writing it
    first = resume(LockstepClock(SCENARIO), read_journal(path, SCENARIO))
    w = JournalWriter(path, SCENARIO, scenario_hash(PAPER))
    w.resumed(first.k, 1)
    w.close()
    again = resume(LockstepClock(SCENARIO), read_journal(path, SCENARIO))
    assert again.k == first.k == 6 and read_journal(path).restarts == 1


def test_a_vehicle_that_reported_and_then_died_in_a_step_keeps_its_state_on_replay(tmp_path):
    path = tmp_path / "journal.jsonl"
    clock = LockstepClock(SCENARIO)
    journal = JournalWriter(path, SCENARIO, scenario_hash(PAPER))
    clock.on_step, clock.on_death = journal.step, journal.death
    for k in range(4):
        for i in IDS:
            clock.on_vehicle(vehicle_step(i, k))
            if k == 2 and i == 3:
                clock.mark_dead(3, "vehicle", "liveliness")  # after its report of step 2
            if i not in clock.dead_agents:
                clock.on_agent(agent_step(i, k))
        clock.advance()
    journal.close()
    again = resume(LockstepClock(SCENARIO), read_journal(path, SCENARIO))
    a, b = clock.record.build(), again.record.build()
    assert a.alive[2, IDS.index(3)] and not a.alive[3, IDS.index(3)]
    assert np.array_equal(a.states, b.states, equal_nan=True)
    assert np.array_equal(a.alive, b.alive) and again.deaths == clock.deaths


class _Info:
    def __init__(self) -> None:
        self.routers: list[int] = [1]

    def routers_zid(self) -> list[int]:
        return self.routers


class _Session:
    def __init__(self) -> None:
        self.info = _Info()


def test_the_clock_judges_a_lost_token_by_its_link_when_it_went() -> None:
    from clock import cli

    session = _Session()
    mesh = cli._Mesh(session)  # type: ignore[arg-type]
    inbox = cli._Inbox("paper", IDS)
    # lost while the router was away, read after it came back (a paced clock slept): no death
    mesh.lost("vehicle", 1, 10.0, linked=False)
    assert mesh.down_since == 10.0 and mesh.confirm(inbox, 20.0) == []
    assert mesh.settle(inbox, 10.5) is None  # back, but its token did not return yet
    # the router drops again within the grace: the grace starts afresh when it returns
    session.info.routers = []
    assert mesh.settle(inbox, 15.0) is None
    session.info.routers = [1]
    assert mesh.settle(inbox, 15.5) is None
    assert mesh.settle(inbox, 15.5 + cli.RECONNECT_GRACE_S - 1) is None
    assert mesh.settle(inbox, 15.5 + cli.RECONNECT_GRACE_S + 1) == [("vehicle", 1)]
    # lost while linked: a death once the clock stayed linked CONFIRM_S ...
    mesh.lost("agent", 2, 30.0, linked=True)
    assert mesh.confirm(inbox, 30.0 + cli.CONFIRM_S / 2) == []
    assert mesh.confirm(inbox, 30.0 + cli.CONFIRM_S) == [("agent", 2)]
    # ... but the outage's if the link goes meanwhile (a hung router's leases ran out)
    mesh.lost("agent", 3, 40.0, linked=True)
    session.info.routers = []
    assert mesh.confirm(inbox, 40.0 + 2 * cli.CONFIRM_S) == []
    assert mesh.down_since is not None and ("agent", 3) in mesh.gone


def test_a_done_tick_says_the_record_is_whole() -> None:
    clock = LockstepClock(SCENARIO)
    tick = clock.tick(done=True)
    assert tick.done and tick.end and decode_tick(encode(tick)).done
    assert not decode_tick(encode(clock.tick())).done
    box = TickBox()
    box.add(clock.tick())
    assert not box.done
    box.add(tick)
    assert box.done
