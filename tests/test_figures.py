"""Figures and `plot`: a synthetic RunRecord renders every PNG; `plot` on a run dir and a tlog."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from test_gcs_tlog import write_run

from formation_core.record import RunRecord, Transition
from formation_core.scenario import load_scenario
from gcs import plot
from gcs.figures import follow_deg, render_figures, unwrap_deg
from gcs.summary import key_numbers, summary_markdown
from wire.runfile import save_record

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def paper():
    return load_scenario(PAPER)


def synthetic_record(paper, T: int = 60) -> RunRecord:
    ids = np.array([v.id for v in paper.vehicles])
    n = len(ids)
    t = np.arange(T, dtype=float) * paper.dt_s
    states = np.zeros((T, n, 4))
    for j, v in enumerate(paper.vehicles):
        states[:, j, 0] = v.north_m + 5.0 * np.sin(t / 10 + j)
        states[:, j, 1] = v.east_m + 152.0 * t
        states[:, j, 2] = 152.0 + 3 * np.sin(t / 5)
        states[:, j, 3] = math.radians(90.0) + 0.05 * np.sin(t / 7)
    commands = np.stack([states[..., 2] + 1.0, states[..., 3] + 0.01], axis=-1)
    desired = states.copy()
    desired[..., 0] += 40.0
    desired[:5] = np.nan
    ref = np.zeros((T, 4))
    ref[:, 0], ref[:, 1], ref[:, 2], ref[:, 3] = 8200.0, 2800.0 + 152 * t, 152.0, math.pi / 2
    fsm = np.ones((T, n), dtype=np.int64)
    fsm[5:], fsm[30:] = 2, 3
    timeline = [Transition(5.0, 0, 1, 2, 1), Transition(30.0, 0, 2, 3, 2)]
    return RunRecord(
        t_s=t, ids=ids, states=states, commands=commands, desired=desired, fsm_state=fsm,
        jammer=np.zeros((T, 2), dtype=np.int64), agree=np.ones(T, bool),
        alive=np.ones((T, n), bool), solve_ms=[10.0, 12.0, 30.0], transitions=timeline,
        timeline=timeline, reference=ref,
        traces={"rqpso": np.geomspace(1e3, 1.0, 400), "pso": np.geomspace(1e3, 20.0, 400)},
    )


def assert_pngs(paths: list[Path], names: set[str]) -> None:
    assert {p.name for p in paths} == names
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 5000, p


ALL = {"map.png", "speed_cmd.png", "heading_cmd.png", "tracking.png", "distances.png"}


def test_render_all_figures(tmp_path, paper) -> None:
    rec = synthetic_record(paper)
    paths = render_figures(rec, paper, tmp_path / "fig", uav_for_commands=3)
    assert_pngs(paths, ALL | {"convergence.png"})
    rec.traces = {}
    rec.reference = None
    paths = render_figures(rec, paper, tmp_path / "fig2")
    assert_pngs(paths, ALL)
    with pytest.raises(ValueError, match="UAV 9"):
        render_figures(rec, paper, tmp_path / "fig3", uav_for_commands=9)


def test_headings_unwrap_through_north() -> None:
    h = np.radians([350.0, 355.0, 0.0, 5.0, np.nan, 10.0])
    u = unwrap_deg(h)
    assert np.isnan(u[4])
    fin = u[np.isfinite(u)]
    assert np.all(np.abs(np.diff(fin)) <= 5.0 + 1e-9)  # no 360-degree jump
    c = follow_deg(u, np.radians([1.0, 1.0, 1.0, 1.0, 1.0, 1.0]))
    assert abs(c[0] - u[0]) < 20 and abs(c[5] - u[5]) < 20


def test_summary_numbers(paper) -> None:
    rec = synthetic_record(paper)
    k = key_numbers(rec, paper)
    # the paper's initial layout (Table 3): UAV2-UAV3 are the nearest pair, 1000 m apart
    assert k["min_separation_m"] == pytest.approx(1000.0, abs=10.0)
    assert k["min_separation_pair"] == [2, 3]
    assert k["max_pair_distance_m"] == pytest.approx(2236.0, abs=15.0)  # MODEL.md §4: 2.24 km
    assert k["max_pair"] in ([1, 4], [1, 5])
    assert k["separation_violations"] == 0
    assert k["first_s3_t_s"] == 30.0
    assert k["tracking_error_m"]["max"] == pytest.approx(40.0)
    md = summary_markdown(rec, paper, source="synthetic")
    assert "| 5.0 | S1 | S2 | I1 |" in md and "| 30.0 | S2 | S3 | I2 |" in md
    assert "min separation" in md and "d_safe 500 m" in md
    assert "disconnected link graph from first S3 (connected) | 0 |" in md
    rec.timeline = []  # sim may leave the formation timeline to be derived from the agents'
    rec.transitions = [Transition(5.0, 2, 1, 2, 1), Transition(5.0, 1, 1, 2, 1)]
    assert "| 5.0 | S1 | S2 | I1 |" in summary_markdown(rec, paper)


def test_plot_run_dir(tmp_path, paper, capsys) -> None:
    run = tmp_path / "run"
    run.mkdir()
    save_record(synthetic_record(paper), run / "trajectories.npz")
    shutil.copy(PAPER, run / "scenario.toml")
    (run / "report.json").write_text('{"scenario": "paper", "min_separation_m": 1118.0, '
                                     '"solve_ms": {"p50": 10, "p95": 20, "max": 30}}')
    assert plot.main([str(run)]) == 0
    assert_pngs([run / n for n in ALL | {"convergence.png"}], ALL | {"convergence.png"})
    md = (run / "summary.md").read_text()
    assert "## report.json" in md and "trajectories.npz" in md and "![map](map.png)" in md
    assert "summary.md" in capsys.readouterr().out


def test_plot_tlog(tmp_path, paper) -> None:
    tlog = tmp_path / "gcs.tlog"
    write_run(tlog, paper)
    assert plot.main([str(tlog)]) == 2  # no scenario next to it and none given
    out = tmp_path / "plots"
    assert plot.main([str(tlog), "--scenario", str(PAPER), "--out", str(out), "--uav", "2"]) == 0
    assert_pngs([out / n for n in ALL], ALL)
    md = (out / "summary.md").read_text()
    assert "| 2.0 | S1 | S2 | I1 |" in md and "| 9.0 | S2 | S3 | I2 |" in md
    # a run directory holding only the tlog (and its scenario) works as well
    shutil.copy(PAPER, tmp_path / "scenario.toml")
    assert plot.main([str(tmp_path)]) == 0


@pytest.mark.parametrize("argv", [["/nonexistent"], [], ["x", "--dt", "0"]])
def test_plot_bad_usage(argv, capsys) -> None:
    assert plot.main(argv) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
