"""`formation-sitl mc`: the draws, the failure bound against analytic values, and studies of a
short scenario end to end - the certificate, replay, resume after SIGINT, failures that are
reported as failures, and a Dask cluster (scheduler and two workers as processes) giving the
local pool's reports.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sqlite3
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from formation_core.montecarlo import clopper_pearson_upper, perturb_document, run_seed
from formation_core.scenario import load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
HOST_KEYS = {"solve_ms", "wall_s", "host"}  # what measures the host, not the run
CERT_HOST_KEYS = {"solve_ms_p50"}


def short_scenario(tmp: Path, extra: str = "", seconds: float = 6.0) -> Path:
    text = PAPER.read_text().replace("duration_s = 200.0", f"duration_s = {seconds:g}", 1)
    path = tmp / "short.toml"
    path.write_text(text + extra)
    return path


def mc(*args: str, timeout: float = 300.0, env: dict | None = None
       ) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "formation_sitl_cli", "mc", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout, env=env)


def stored_reports(out: Path) -> dict[int, dict]:
    with sqlite3.connect(out / "mc.sqlite") as db:
        rows = db.execute("SELECT run, report FROM runs ORDER BY run").fetchall()
    return {run: {k: v for k, v in json.loads(rep).items() if k not in HOST_KEYS}
            for run, rep in rows}


def cert_without_host(out: Path) -> dict:
    cert = json.loads((out / "certificate.json").read_text())
    cert["per_run"] = [{k: v for k, v in r.items() if k not in CERT_HOST_KEYS}
                       for r in cert["per_run"]]
    cert["distributions"].pop("solve_ms_p50")
    return cert


# --------------------------------------------------------------------------- pure


def test_clopper_pearson_against_analytic_values() -> None:
    # none failed: 1 - alpha^(1/n); 300 clean runs bound the failure probability by 1 %
    for n in (1, 10, 300):
        assert clopper_pearson_upper(0, n) == pytest.approx(1 - 0.05 ** (1 / n), rel=1e-9)
    assert clopper_pearson_upper(0, 300) < 0.01
    # one of ten: the root of P(X <= 1 | p) = 0.05
    p = clopper_pearson_upper(1, 10)
    assert (1 - p) ** 10 + 10 * p * (1 - p) ** 9 == pytest.approx(0.05, abs=1e-9)
    assert clopper_pearson_upper(10, 10) == 1.0 and clopper_pearson_upper(0, 0) == 1.0
    assert clopper_pearson_upper(2, 50) > clopper_pearson_upper(1, 50)


def test_each_run_has_its_own_reproducible_draws() -> None:
    sc = load_scenario(PAPER)
    doc = tomllib.loads(PAPER.read_text())
    assert run_seed(1, 0) == run_seed(1, 0) != run_seed(1, 1) != run_seed(2, 1)
    a, b = (perturb_document(doc, sc, run_seed(1, k)) for k in (0, 1))
    assert perturb_document(doc, sc, run_seed(1, 0)) == a and a != b
    assert a["scenario"]["seed"] == run_seed(1, 0) and "montecarlo" not in a
    moved = [math.hypot(v["north_m"] - w["north_m"], v["east_m"] - w["east_m"])
             for v, w in zip(a["vehicles"], doc["vehicles"], strict=True)]
    assert 0 < max(moved) < 1000.0  # 100 m per axis by default
    assert 0.0 <= a["network"]["loss"] <= 0.2 and 0.0 <= a["network"]["latency_ms"] <= 200.0
    parse_scenario(a)  # a run's document is a valid scenario
    # a moved start keeps each vehicle's failsafe sense (the default follows the start side)
    assert [v["loiter"] for v in a["vehicles"]] == ["cw", "cw", "ccw", "cw", "ccw"]
    # wide heading spreads stay inside the parser's range
    wide = tomllib.loads(PAPER.read_text())
    wide["montecarlo"] = {"heading_sigma_deg": 180.0}
    sc_wide = parse_scenario(wide)
    for k in range(30):
        parse_scenario(perturb_document(wide, sc_wide, run_seed(3, k)))
    # more draws when the table asks: a crash, a blackout, moved zones
    doc["montecarlo"] = {"agent_crash_probability": 1.0, "blackout_probability": 1.0,
                         "nfz_position_sigma_m": 500.0, "agent_crash_window_s": [50.0, 60.0]}
    sc2 = parse_scenario(doc)
    c = perturb_document(doc, sc2, run_seed(1, 0))
    crash = [e for e in c["events"] if e["event"] == "agent_crash"]
    assert len(crash) == 1 and 50.0 <= crash[0]["t_s"] <= 60.0
    assert len(c["network"]["blackouts"]) == 1
    assert c["threats"]["nfz"][0]["polygon_m"] != doc["threats"]["nfz"][0]["polygon_m"]
    assert parse_scenario(c).events[-1].event in ("agent_crash", "form")


def test_a_start_closer_than_d_safe_is_redrawn(monkeypatch: pytest.MonkeyPatch) -> None:
    import formation_core.montecarlo as mcmod

    turns = PAPER.parent / "turns.toml"
    sc, doc = load_scenario(turns), tomllib.loads(turns.read_text())

    def min_start_gap(d: dict) -> float:
        ne = [(v["north_m"], v["east_m"]) for v in d["vehicles"]]
        return min(math.dist(p, q) for i, p in enumerate(ne) for q in ne[i + 1:])

    seed = run_seed(sc.seed, 262)  # its first draw starts UAV3 and UAV4 368 m apart
    redrawn, kept = perturb_document(doc, sc, seed), perturb_document(doc, sc, run_seed(sc.seed, 0))
    monkeypatch.setattr(mcmod, "_separate_starts", lambda *a: None)
    first, plain = perturb_document(doc, sc, seed), perturb_document(doc, sc, run_seed(sc.seed, 0))
    assert min_start_gap(first) < sc.formation.d_safe_m <= min_start_gap(redrawn)
    assert plain == kept  # a separated first draw is left as it was
    assert {k: v for k, v in first.items() if k != "vehicles"} == {
        k: v for k, v in redrawn.items() if k != "vehicles"}  # only the positions moved


def test_bad_montecarlo_table_exits_2_naming_the_key(tmp_path: Path) -> None:
    path = short_scenario(tmp_path, "\n[montecarlo]\nloss_range = [0.5, 0.1]\n")
    p = mc(str(path), "--runs", "2", "--out", str(tmp_path / "out"))
    assert p.returncode == 2
    assert "montecarlo.loss_range" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    p = mc(str(PAPER), "--runs", "0", "--out", str(tmp_path / "out"))
    assert p.returncode == 2 and "--runs" in p.stderr


# --------------------------------------------------------------------------- studies


def test_study_certificate_replay_and_resume_after_sigint(tmp_path: Path) -> None:
    scenario = short_scenario(tmp_path)
    whole = tmp_path / "whole"
    p = mc(str(scenario), "--runs", "6", "--out", str(whole), "--workers", "2", "--seed", "7")
    assert p.returncode == 0, p.stderr
    cert = json.loads((whole / "certificate.json").read_text())
    assert cert["runs"] == 6 and cert["failed_runs"] == 0
    assert cert["failure_upper_95"] == pytest.approx(1 - 0.05 ** (1 / 6))
    assert [r["run"] for r in cert["per_run"]] == list(range(6))
    assert set(cert["per_run"][0]) >= {"run", "seed", "min_separation_m",
                                       "separation_violations", "nfz_incursions",
                                       "radar_detections", "comm_violations",
                                       "disconnected_steps"}
    assert (whole / "certificate.md").exists() and (whole / "certificate.png").exists()
    # the worst run's replay file reproduces its report with `sim`
    worst = cert["worst"][0]
    out = tmp_path / "replay"
    s = subprocess.run([sys.executable, "-m", "formation_sitl_cli", "sim",
                        str(whole / worst["replay"]), "--out", str(out), "--no-figures"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert s.returncode == 0, s.stderr
    replayed = {k: v for k, v in json.loads((out / "report.json").read_text()).items()
                if k not in HOST_KEYS}
    assert replayed == stored_reports(whole)[worst["run"]]

    # interrupted at about half, then the same command again
    part = tmp_path / "part"
    proc = subprocess.Popen([sys.executable, "-m", "formation_sitl_cli", "mc", str(scenario),
                             "--runs", "6", "--out", str(part), "--workers", "1", "--seed", "7",
                             "--no-figures"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None:
            if (part / "mc.sqlite").exists():
                with sqlite3.connect(part / "mc.sqlite") as db:
                    if db.execute("SELECT COUNT(*) FROM runs").fetchone()[0] >= 3:
                        break
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    kept = stored_reports(part)
    assert 3 <= len(kept) < 6, err
    again = mc(str(scenario), "--runs", "6", "--out", str(part), "--workers", "1",
               "--seed", "7", "--no-figures")
    assert again.returncode == 0, again.stderr
    assert f"({len(kept)} already done)" in again.stderr
    after = stored_reports(part)
    assert sorted(after) == list(range(6))
    assert all(after[k] == kept[k] for k in kept), "a kept run was not run again"
    assert after == stored_reports(whole)
    assert cert_without_host(part) | {"worst": None} == cert_without_host(whole) | {"worst": None}


def test_a_spread_that_breaks_the_formation_fails_the_certificate(tmp_path: Path) -> None:
    # start the UAVs kilometres off their places: collisions and broken links follow
    scenario = short_scenario(tmp_path, "\n[montecarlo]\nposition_sigma_m = 2500.0\n", 12.0)
    out = tmp_path / "out"
    p = mc(str(scenario), "--runs", "3", "--out", str(out), "--workers", "2", "--no-figures")
    cert = json.loads((out / "certificate.json").read_text())
    print("spread 2.5 km:", {k: cert[k] for k in ("runs", "failed_runs", "failure_upper_95",
                                                  "violations_by_kind")})
    assert cert["failed_runs"] > 0 and p.returncode == 4, p.stderr
    assert cert["failure_upper_95"] > 0.5
    assert cert["worst"][0]["failed"] and "[SAFETY VIOLATIONS]" in p.stdout


def test_a_dask_cluster_gives_the_local_pools_reports(tmp_path: Path) -> None:
    scenario = short_scenario(tmp_path, seconds=4.0)
    sched_file = tmp_path / "scheduler.json"
    dask = str(Path(sys.executable).with_name("dask"))
    env = dict(os.environ, DASK_DISTRIBUTED__WORKER__DAEMON="False")
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--scheduler-file", str(sched_file)],
                              cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              env=env)]
    try:
        deadline = time.monotonic() + 60
        while not sched_file.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        for _ in range(2):
            procs.append(subprocess.Popen(
                [dask, "worker", address, "--nworkers", "1", "--nthreads", "1",
                 "--no-dashboard", "--host", "127.0.0.1"], cwd=ROOT,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env))
        remote = tmp_path / "dask"
        p = mc(str(scenario), "--runs", "8", "--out", str(remote), "--scheduler", address,
               "--no-figures", timeout=400)
        assert p.returncode == 0, p.stderr
        assert "Dask cluster" in p.stderr
    finally:
        for proc in reversed(procs):
            proc.send_signal(signal.SIGTERM)
        for proc in procs:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    local = tmp_path / "local"
    q = mc(str(scenario), "--runs", "8", "--out", str(local), "--workers", "2", "--no-figures")
    assert q.returncode == 0, q.stderr
    assert stored_reports(remote) == stored_reports(local)
    assert len(stored_reports(local)) == 8


def test_paired_statistics_of_the_benchmark() -> None:
    """bench.json["paired"]: wins by the solver's own rule, and scipy's signed-rank test."""
    from scipy.stats import wilcoxon

    from launcher.bench import paired_stats

    a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]
    b = [1.5, 2.5, 2.9, 4.5, 6.0, 6.5, 9.0, 8.5]
    va, vb = [0.0] * 8, [0.0] * 7 + [3.0]  # B's last plan is infeasible: A wins it
    p = paired_stats(a, va, b, vb)
    assert p["pairs"] == 8 and p["win_rate"] == pytest.approx(7 / 8)
    assert p["both_feasible"] == 7
    assert p["median_cost_ratio"] == pytest.approx(sorted(x / y for x, y in zip(a[:7], b[:7],
                                                                            strict=True))[3])
    assert p["wilcoxon_p"] == pytest.approx(wilcoxon(a[:7], b[:7]).pvalue)
    assert p["wilcoxon_p_less"] < p["wilcoxon_p"]
    with pytest.raises(ValueError):
        paired_stats(a, va, b[:3], vb)
