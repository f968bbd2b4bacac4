"""End to end, issue 26: `up` survives its own parts failing, or says loudly what was lost.

The paper run with its router SIGKILLed at 20, 100 (from outside, not asked for) and 180 s
simulated, with its clock SIGKILLed at 60 and 150 s, and with its ground station SIGKILLed:
each completes, equals `sim` bit for bit, lists the restarts in report.json["recovered"],
exits 0 and leaves no process behind. A SIGSTOPped agent not asked for is a death seen by
its lease (exit 1); asked for with --stop-agent it is reported as asked. A run whose every
vehicle is killed ends early: INCOMPLETE with the simulated time reached, and its record
holds every step flown.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
from pathlib import Path

import pytest
from proc_support import proc_cmdline
from test_sitl_e2e import (
    DT,
    IDS,
    RUN_TIMEOUT_S,
    WALL_CLOCK_KEYS,
    SitlRun,
    assert_same_record,
    paper_until,
    run_to_end,
    start_up,
)

from gcs.tlog import iter_tlog
from wire.runfile import load_record

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"
pytestmark = pytest.mark.timeout(2 * RUN_TIMEOUT_S)


def same_as_sim(run: SitlRun, sim: Path) -> None:
    a = json.loads((sim / "report.json").read_text())
    b = run.report
    differ = sorted(k for k in (set(a) | set(b)) - WALL_CLOCK_KEYS if a.get(k) != b.get(k))
    assert differ == [], {k: (a.get(k), b.get(k)) for k in differ}
    assert_same_record(sim / "trajectories.npz", load_record(run.out / "trajectories.npz"))


def clean_end(run: SitlRun) -> None:
    assert run.returncode == 0, run.stderr()[-3000:]
    assert run.leftovers == [] and run.busy_ports == [], (run.leftovers, run.busy_ports)


def pid_of(run: SitlRun, role: str, marker: str = "") -> int:
    for pid in sorted(run.children):
        cmd = f" {proc_cmdline(pid)} "
        if f" formation_sitl_cli {role} " in cmd and marker in cmd:
            return pid
    raise AssertionError(f"no {role} {marker} among up's children")


def when_agent_reached(run: SitlRun, vid: int, t_s: float) -> None:
    def reached() -> bool:
        rows = run.jsonl(vid)
        return bool(rows) and rows[-1]["t_s"] >= t_s
    run.wait_for(reached, RUN_TIMEOUT_S, f"agent {vid} at {t_s:g} s")


# --------------------------------------------------------------------------- the router


@pytest.mark.parametrize("at_s", [20.0, 100.0, 180.0])
def test_a_killed_router_is_restarted_and_the_run_is_sims(at_s, tmp_path, sim_paper_out):
    if at_s == 100.0:  # from outside, not asked for: the same recovery
        run = start_up(PAPER, tmp_path / "run")
        try:
            when_agent_reached(run, 1, at_s)
            os.kill(pid_of(run, "router"), signal.SIGKILL)
            seen_s = run.jsonl(1)[-1]["t_s"]  # a loaded host runs on meanwhile
            run.finish(timeout_s=RUN_TIMEOUT_S)
        finally:
            run.kill()
        cause = "died unasked"
    else:
        run = run_to_end(PAPER, tmp_path / "run", "--kill-router", f"{at_s:g}")
        cause, seen_s = f"--kill-router {at_s:g}", at_s
    clean_end(run)
    same_as_sim(run, sim_paper_out)
    rep = run.report
    assert rep["deaths"] == []
    [entry] = rep["recovered"]
    assert entry["process"] == "router" and entry["cause"] == cause, entry
    assert at_s <= entry["at_sim_s"] <= seen_s + 5 and entry["returncode"] == -signal.SIGKILL
    assert entry["wall_s"] >= 0 and entry["steps_redone"] == 0
    assert (run.out / entry["log"]).exists()
    assert rep["clock"]["outages"], rep["clock"]  # the clock saw its router go and come back
    assert "RECOVERED 1 restart(s) (router)" in run.stderr()  # on the summary line


# --------------------------------------------------------------------------- the clock


def test_a_clock_killed_twice_resumes_from_its_journal_and_the_run_is_sims(
        tmp_path, sim_paper_out):
    run = run_to_end(PAPER, tmp_path / "run", "--kill-clock", "60", "--kill-clock", "150")
    clean_end(run)
    same_as_sim(run, sim_paper_out)
    rep = run.report
    assert [e["process"] for e in rep["recovered"]] == ["clock", "clock"]
    for e, at in zip(rep["recovered"], (60, 150), strict=True):
        assert e["cause"] == f"--kill-clock {at}" and e["returncode"] == -signal.SIGKILL
        # the journal kept every step before the one in flight: none done again
        assert at <= e["resumed_at_step"] <= at + 5 and e["steps_redone"] == 0, e
    lines = (run.out / "journal.jsonl").read_text().splitlines()
    assert sum('"resume"' in line for line in lines) == 2
    assert sum(line.startswith('{"k":') for line in lines) == round(200 / 1.0) + 1
    assert rep["clock"]["restart"] == 2


# --------------------------------------------------------------------------- the ground station


def telemetry(tlog: Path) -> set[tuple[int, int, int]]:
    return {(m.get_srcSystem(), m.get_msgId(), m.time_boot_ms) for _, m in iter_tlog(tlog)
            if hasattr(m, "time_boot_ms")}


def test_a_killed_ground_station_is_restarted_and_its_tlog_misses_only_the_gap(
        tmp_path, sim_paper_out):
    run = run_to_end(PAPER, tmp_path / "run", "--kill-gcs", "100")
    clean_end(run)
    same_as_sim(run, sim_paper_out)
    [entry] = run.report["recovered"]
    assert entry["process"] == "gcs" and entry["tlog_offset"] > 0
    lo, hi = entry["gap_sim_s"]
    assert lo <= 100.0 <= hi, entry
    # an unfaulted run's telemetry is the same (lockstep): outside the gap, all of it is here
    ref = run_to_end(PAPER, tmp_path / "ref")
    assert ref.returncode == 0

    def outside(samples: set[tuple[int, int, int]]) -> set[tuple[int, int, int]]:
        return {s for s in samples if not lo * 1000 <= s[2] <= hi * 1000}

    got, want = outside(telemetry(run.out / "run.tlog")), outside(telemetry(ref.out / "run.tlog"))
    assert len(want) > 5000 and got == want, (len(got), len(want), sorted(want - got)[:5])


# --------------------------------------------------------------------------- hangs


HANG_ID, HANG_AT_S, HANG_DURATION_S = 3, 60.0, 90.0


def test_an_agent_stopped_unasked_is_a_hang_seen_by_its_lease(tmp_path):
    run = start_up(paper_until(tmp_path / "paper90.toml", HANG_DURATION_S), tmp_path / "run")
    try:
        when_agent_reached(run, HANG_ID, HANG_AT_S)
        os.kill(pid_of(run, "agent", f"--id {HANG_ID} "), signal.SIGSTOP)
        stopped_after = run.jsonl(HANG_ID)[-1]["t_s"]  # a loaded host runs on meanwhile
        run.finish(timeout_s=RUN_TIMEOUT_S)
    finally:
        run.kill()
    assert run.returncode == 1, run.stderr()[-2000:]
    rep = run.report
    [death] = [d for d in rep["deaths"] if d.get("uav") == HANG_ID]
    assert death["process"] == f"agent{HANG_ID}" and "killed_by" not in death
    assert death["seen_by_clock"] == "lease", death
    assert HANG_AT_S <= death["at_sim_s"] <= stopped_after + 2 * DT
    assert f"agent{HANG_ID}" in rep["error"]
    assert run.leftovers == [], run.leftovers  # a stopped child is stopped too


def test_an_agent_stopped_on_purpose_is_reported_as_asked_and_the_others_keep_apart(tmp_path):
    scen = paper_until(tmp_path / "paper90.toml", HANG_DURATION_S)
    run = run_to_end(scen, tmp_path / "run", "--stop-agent", f"{HANG_ID}@{HANG_AT_S:g}")
    rep = run.report
    [death] = rep["deaths"]
    assert death == {**death, "process": f"agent{HANG_ID}", "uav": HANG_ID, "signal": "SIGSTOP",
                     "killed_by": "--stop-agent", "seen_by_clock": "lease"}
    assert "error" not in rep
    # asked for: the exit status is the safety counts' (its loitering vehicle leaves the
    # others' communication range, as after --kill-agent), never 1
    assert run.returncode in (0, 4), run.stderr()[-2000:]
    assert rep["separation_violations"] == 0 and rep["nfz_incursions"] == 0
    assert all(rep["agents"][str(i)]["steps"] == round(HANG_DURATION_S) for i in IDS
               if i != HANG_ID)
    assert run.leftovers == [], run.leftovers


# --------------------------------------------------------------------------- an early end


def test_a_run_that_loses_every_vehicle_ends_incomplete_and_keeps_what_was_flown(tmp_path):
    run = start_up(paper_until(tmp_path / "paper100.toml", 100.0), tmp_path / "run")
    try:
        when_agent_reached(run, 1, 50.0)
        for vid in IDS:
            os.kill(pid_of(run, "vehicle", f"--id {vid} "), signal.SIGKILL)
        killed_after = run.jsonl(1)[-1]["t_s"]  # a loaded host runs on meanwhile
        run.finish(timeout_s=RUN_TIMEOUT_S)
    finally:
        run.kill()
    assert run.returncode == 1
    rep = run.report
    assert rep["incomplete"] is True and rep["scenario_duration_s"] == 100.0
    reached = rep["sim_time_reached_s"]
    assert 50.0 <= reached <= killed_after + 2 * DT, (reached, killed_after)
    assert f"INCOMPLETE: {reached:.0f} of 100 s flown" in run.stderr()
    assert "incomplete" in rep["error"] or "death" in rep["error"]
    rec = load_record(run.out / "trajectories.npz")
    assert rec.t_s[-1] == reached and rec.alive[: int(reached) - 1].all()
    assert {d["process"] for d in rep["deaths"]} >= {f"vehicle{i}" for i in IDS}
    assert run.leftovers == [], run.leftovers


def test_a_clock_dead_for_good_leaves_its_journal_and_up_keeps_every_step_flown(tmp_path):
    """Killed once more than up restarts it (MAX_RESTARTS): the run ends at the step in
    flight, and its record is the journal's."""
    from engine.recovery import MAX_RESTARTS

    kills = [f"{10 + i}" for i in range(MAX_RESTARTS + 1)]
    run = run_to_end(paper_until(tmp_path / "paper40.toml", 40.0), tmp_path / "run",
                     *[a for t in kills for a in ("--kill-clock", t)])
    assert run.returncode == 1, run.stderr()[-2000:]
    rep = run.report
    assert len(rep["recovered"]) == MAX_RESTARTS
    assert rep["incomplete"] is True and rep["sim_time_reached_s"] < 40.0
    assert "clock" in rep["error"]
    reached = rep["sim_time_reached_s"]
    assert f"INCOMPLETE: {reached:.0f} of 40 s flown" in run.stderr()
    rec = load_record(run.out / "trajectories.npz")  # rebuilt from the journal
    assert rec.t_s[-1] == reached and rec.alive.all() and len(rec.t_s) == reached + 1
    assert not (run.out / "clock.json").exists()
    assert run.leftovers == [], run.leftovers


@pytest.mark.parametrize("flag", ["--kill-clock", "--kill-router"])
def test_a_fault_in_the_last_step_loses_nothing(flag, tmp_path):
    """At the end the vehicles wait for the clock's word that the record is whole (a clock
    gone is not that word: it may be back), and a clock resumed after its last step ends."""
    from test_sitl_e2e import run_sim

    scen = paper_until(tmp_path / "paper40.toml", 40.0)
    sim = run_sim(scen, tmp_path / "sim")
    run = run_to_end(scen, tmp_path / "run", flag, "39.5")
    clean_end(run)
    same_as_sim(run, tmp_path / "sim")
    assert sim["returncode"] == 0
    assert [e["process"] for e in run.report["recovered"]] == [flag.rsplit("-", 1)[1]]
    assert run.report["deaths"] == []


def test_a_clock_resumed_under_a_pace_cap_does_not_wait_for_the_time_already_flown(tmp_path):
    scen = paper_until(tmp_path / "paper50.toml", 50.0)
    run = run_to_end(scen, tmp_path / "run", "--speedup", "2", "--kill-clock", "30")
    clean_end(run)
    [entry] = run.report["recovered"]
    # paced from its own start, the new clock would sleep 30 / 2 = 15 s before its first step
    assert entry["wall_s"] < 8.0, entry


def test_a_hung_router_is_killed_and_restarted_once_its_sessions_are_gone(tmp_path, request):
    """SIGSTOPped: every session's 30 s lease runs out, then up's own view has no router for
    ROUTER_HANG_S while the process lives: a hang, killed and restarted as a death is."""
    from test_sitl_e2e import run_sim

    from engine.supervision import ROUTER_HANG_S

    scen = paper_until(tmp_path / "paper40.toml", 40.0)
    run_sim(scen, tmp_path / "sim")
    run = start_up(scen, tmp_path / "run")
    try:
        when_agent_reached(run, 1, 20.0)
        router = pid_of(run, "router")
        os.kill(router, signal.SIGSTOP)
        run.finish(timeout_s=RUN_TIMEOUT_S)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(router, signal.SIGKILL)
        run.kill()
    clean_end(run)
    same_as_sim(run, tmp_path / "sim")
    [entry] = run.report["recovered"]
    assert entry["process"] == "router" and entry["cause"].startswith("hung"), entry
    assert f"no session for {ROUTER_HANG_S:g} s" in entry["cause"]
    assert run.report["deaths"] == []  # the leases that ran out were the router's doing
