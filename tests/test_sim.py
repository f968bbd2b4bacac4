"""`formation-sitl sim` and `bench`: the paper's bars, reproducibility, other scenarios."""

from __future__ import annotations

import dataclasses
import functools
import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from engine.shards import run_sim
from formation_core.scenario import load_scenario, parse_scenario
from gcs.figures import phase_spans
from wire.runfile import load_record

REPO = Path(__file__).resolve().parents[1]
SCENARIOS = REPO / "scenarios"
REPORT_KEYS = {
    "scenario", "vehicles", "duration_s", "optimizer", "min_separation_m",
    "separation_violations", "max_pair_distance_m", "comm_violations", "disconnected_steps",
    "nfz_incursions", "radar_detections", "tracking_error_m", "solve_ms", "fsm_timeline",
    "solve_cost", "jamming", "command_change", "formation_cost",
}
FIGURES = ("map.png", "speed_cmd.png", "heading_cmd.png", "tracking.png", "distances.png",
           "convergence.png")


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "formation_sitl_cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=300, check=False)


@pytest.fixture(scope="module")
def paper_run(sim_paper_out: Path) -> Path:
    return sim_paper_out  # `sim paper` with figures (conftest.py: also the e2e tests')


def test_paper_safety_and_fsm_timeline(paper_run: Path) -> None:
    def no_constant(name: str) -> None:
        raise AssertionError(f"report.json holds {name}: not strict JSON")

    report = json.loads((paper_run / "report.json").read_text(), parse_constant=no_constant)
    assert set(report) >= REPORT_KEYS
    for key in ("separation_violations", "nfz_incursions", "radar_detections",
                "disconnected_steps", "comm_violations"):
        assert report[key] == 0, (key, report[key])
    assert report["min_separation_m"] >= 500.0
    steps = [(t["from"], t["to"], t["event"]) for t in report["fsm_timeline"]]
    for needed in (("S1", "S2", "I1"), ("S2", "S3", "I2"), ("S5", "S2", "I4")):
        assert needed in steps, (needed, steps)
    assert any(to == "S5" and ev == "I3" for _, to, ev in steps), steps
    assert any(to == "S4" and ev == "I7" for _, to, ev in steps), steps
    # Table 5's order: the EWR's S4 (>= 15 s, ended by I2 as Table 5's 58 s), then the S5
    # detour, S5 -> S2 -> S3, then the ADR's S4; each task reshapes the formation
    tl = report["fsm_timeline"]
    jam = {j["radar"]: j for j in report["jamming"]}
    ewr, adr = jam["ewr0"], jam["adr0"]
    for task in (ewr, adr):
        assert task["s4_end_s"] - task["s4_start_s"] >= 15.0, task
        assert task["detections"] == 0 and task["max_offset_change_m"] >= 500.0, task
    assert ewr["detections_unreshaped"] > 0, ewr  # the reshape bought the shadow
    assert any(t["from"] == "S4" and t["to"] == "S3" and t["event"] == "I2"
               and t["t_s"] == ewr["s4_end_s"] for t in tl), tl
    s5_in = next(t for t in tl if t["to"] == "S5")
    assert ewr["s4_end_s"] <= s5_in["t_s"] < adr["s4_start_s"], tl
    s5_out = next(t for t in tl if t["from"] == "S5")
    assert s5_out["to"] == "S2" and s5_out["t_s"] < adr["s4_start_s"], tl
    assert any(t["from"] == "S2" and t["to"] == "S3" and t["t_s"] > s5_out["t_s"] for t in tl)
    assert abs(adr["s4_start_s"] - 112.0) <= 15.0, tl
    # smooth commands (Figs. 10-11): UAV1 in S3/S4, against the reference
    change = report["command_change"]["UAV1"]
    assert change["speed_mps"] <= 3.0 and change["heading_deg"] <= 1.0, change
    assert report["formation_cost"]["mean"] > 0.0
    record = load_record(paper_run / "trajectories.npz")
    assert record.formation_cost is not None and np.isfinite(record.formation_cost).sum() > 500
    assert report["agreement"]["max_disagreement_steps"] <= 2


def test_without_jammer_stations_every_jammer_keeps_its_slot(tmp_path: Path) -> None:
    """`[fsm] jammer_stations = false` keeps every place on its slot (offsets never move):
    the DMPC's radar constraints alone keep the UAVs out of the EWR's sight, by flying off
    their slots (measured: 0 detections, but the formation never re-forms after the detour,
    docs/MODEL-CHOICES.md), where the default's reshape moves the places themselves."""
    text = (SCENARIOS / "paper.toml").read_text()
    assert text.count("jammer_stations = true") == 1
    text = text.replace("jammer_stations = true", "jammer_stations = false", 1)
    scenario = parse_scenario(tomllib.loads(text))
    assert not scenario.fsm.jammer_stations and scenario.ewr[0].jam_m == 300.0
    report = run_sim(scenario, threads=2).report
    ewr = next(j for j in report["jamming"] if j["radar"] == "ewr0")
    assert ewr["max_offset_change_m"] == 0.0 and ewr["detections_unreshaped"] > 0, ewr
    for key in ("separation_violations", "nfz_incursions"):
        assert report[key] == 0, (key, report[key])


def test_paper_outputs(paper_run: Path) -> None:
    for name in FIGURES:
        assert (paper_run / name).stat().st_size > 10_000, name
    record = load_record(paper_run / "trajectories.npz")
    assert record.states.shape == (201, 5, 4)
    assert np.isfinite(record.states).all()
    assert set(record.traces) == {"rqpso", "pso"}
    # the figures' S4/S5 phases are the formation timeline's
    report = json.loads((paper_run / "report.json").read_text())
    spans = phase_spans(record)
    ewr = next(j for j in report["jamming"] if j["radar"] == "ewr0")
    assert (4, ewr["s4_start_s"], ewr["s4_end_s"]) in spans, spans
    s5 = next(t for t in report["fsm_timeline"] if t["to"] == "S5")
    assert any(st == 5 and t0 == s5["t_s"] for st, t0, _ in spans), spans


def test_no_progress_bar_when_not_a_tty(paper_run: Path, tmp_path: Path) -> None:
    short = tmp_path / "short.toml"
    text = (SCENARIOS / "turns.toml").read_text().replace("duration_s = 200.0", "duration_s = 20.0")
    short.write_text(text)
    proc = _cli("sim", str(short), "--out", str(tmp_path / "o"), "--no-figures")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1 and "report.json" in lines[0]
    assert "\r" not in proc.stdout and "━" not in proc.stdout


def test_same_seed_same_report_and_trajectories_bit_for_bit(tmp_path: Path) -> None:
    short = tmp_path / "short.toml"
    short.write_text((SCENARIOS / "paper.toml").read_text()
                     .replace("duration_s = 200.0", "duration_s = 60.0"))
    outs = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        proc = _cli("sim", str(short), "--out", str(out), "--no-figures", "--seed", "5")
        assert proc.returncode == 0, proc.stderr
        outs.append(out)
    first, second = ((o / "trajectories.npz").read_bytes() for o in outs)
    assert first == second
    ra, rb = (json.loads((o / "report.json").read_text()) for o in outs)
    for r in (ra, rb):  # timings are the only thing allowed to differ
        for key in ("solve_ms", "wall_s"):
            r.pop(key)
    ra_rec, rb_rec = (load_record(o / "trajectories.npz") for o in outs)
    assert np.array_equal(ra_rec.states, rb_rec.states)
    assert np.array_equal(ra_rec.commands, rb_rec.commands, equal_nan=True)
    assert ra_rec.solve_cost == rb_rec.solve_cost
    assert ra == rb


def test_another_seed_gives_another_run() -> None:
    scenario = load_scenario(SCENARIOS / "turns.toml")
    short = dataclasses.replace(scenario, duration_s=20.0)
    r1 = run_sim(short, seed=1).record
    r2 = run_sim(short, seed=2).record
    assert not np.array_equal(r1.states, r2.states)


@functools.cache
def _whole_run(name: str) -> Any:  # run_sim's SimResult
    """A shipped scenario's whole run (threads=2), made once for every test that reads it."""
    return run_sim(load_scenario(SCENARIOS / name), threads=2)


@pytest.mark.parametrize("name", ["turns.toml", "swarm.toml"])
def test_safety_holds_on_other_scenarios(name: str) -> None:
    report = _whole_run(name).report
    for key in ("separation_violations", "nfz_incursions", "radar_detections"):
        assert report[key] == 0, (name, key, report[key])
    states = [t["to"] for t in report["fsm_timeline"]]
    assert "S3" in states
    if name == "turns.toml":  # smooth commands, free of the reference's own turns
        change = report["command_change"]["UAV1"]
        assert change["speed_mps"] <= 3.0 and change["heading_deg"] <= 1.0, change


def test_turn_through_north_tracks_the_short_way() -> None:
    """turns.toml's reference turns 330 -> 50 deg through north: the UAVs' headings must
    change by +80 deg, never spin the long way (-280 deg). Its first 100 s: a run is the
    same step for step whatever its duration (the whole run's first 101 states)."""
    scenario = load_scenario(SCENARIOS / "turns.toml")
    rec = _whole_run("turns.toml").record
    hdg = np.unwrap(rec.states[:round(100.0 / scenario.dt_s) + 1, :, 3], axis=0)
    total = np.degrees(hdg[-1] - hdg[0])
    assert np.all((total > 60) & (total < 100)), total
    rate = np.degrees(np.abs(np.diff(hdg, axis=0)))
    assert rate.max() <= scenario.limits.dheading_max_dps * scenario.dt_s + 1e-6


def test_bench_writes_the_documented_shape(tmp_path: Path) -> None:
    short = tmp_path / "paper40.toml"  # the shape needs instances, not the whole mission
    short.write_text(re.sub(r"(?m)^duration_s = .*$", "duration_s = 40.0",
                            (SCENARIOS / "paper.toml").read_text()))
    proc = _cli("bench", str(short), "--out", str(tmp_path), "--instances",
                "4", "--seeds", "2", "--baseline-instances", "2")
    assert proc.returncode == 0, proc.stderr
    bench = json.loads((tmp_path / "bench.json").read_text())
    for opt in ("rqpso", "qpso", "pso"):
        b = bench[opt]
        assert set(b["solve_ms"]) == {"p50", "p95"}
        assert set(b["final_cost"]) == {"median", "mean"}
        assert 0.0 <= b["violation_rate"] <= 1.0
        assert len(b["trace_median"]) == bench["iterations"] == 400
    assert set(bench["numpy_baseline"]["solve_ms"]) == {"p50", "p95"}
    assert bench["instances"] == 4 and bench["seeds"] == 2
    for key in ("rqpso_vs_pso", "rqpso_vs_qpso"):  # paired by (instance, seed)
        paired = bench["paired"][key]
        assert paired["pairs"] == 8 and 0.0 <= paired["win_rate"] <= 1.0
        assert {"median_cost_ratio", "wilcoxon_p"} <= set(paired)
    assert (tmp_path / "bench.png").stat().st_size > 10_000
    assert "speed-up" in proc.stdout


def test_bad_optimizer_flag_exits_2() -> None:
    proc = _cli("sim", str(SCENARIOS / "paper.toml"), "--optimizer", "ga")
    assert proc.returncode == 2
