"""`formation-sitl bench` as a study (Fig. 14): the paired comparison by iteration budget, the
convergence traces by evaluations, and the shifted search box, on the paper's scenario cut
short (a few instances and seeds, budgets of 20 and 40 iterations)."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import formation_sitl_cli
from formation_core import dmpc
from formation_core.scenario import Scenario, load_scenario
from launcher.bench import (
    OPTIMIZERS,
    ShiftedBoxProblem,
    parse_budgets,
    run_bench,
    shift_box,
)

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "scenarios" / "paper.toml"
INSTANCES, SEEDS, BUDGETS = 3, 2, (20, 40)
PAIRS = ("rqpso_vs_pso", "rqpso_vs_qpso")


@pytest.fixture(scope="module")
def short_paper(tmp_path_factory: pytest.TempPathFactory) -> Scenario:
    path = tmp_path_factory.mktemp("bench") / "paper30.toml"  # instances, not the mission
    text = PAPER.read_text()
    assert re.search(r"(?m)^duration_s = 200\.0$", text)
    path.write_text(re.sub(r"(?m)^duration_s = 200\.0$", "duration_s = 30.0", text))
    return load_scenario(path)


@pytest.fixture(scope="module")
def problem(short_paper: Scenario) -> dmpc.DmpcProblem:
    from engine.shards import run_sim

    captured = run_sim(short_paper, seed=short_paper.seed, capture=True).problems
    return captured[len(captured) // 2][2]


@pytest.fixture(scope="module")
def bench(short_paper: Scenario) -> dict[str, Any]:
    return run_bench(short_paper, instances=INSTANCES, seeds=SEEDS, baseline_instances=1,
                     budgets=BUDGETS)


def _check_pairs(entry: dict[str, Any]) -> None:
    for key in PAIRS:
        p = entry[key]
        assert p["pairs"] == INSTANCES * SEEDS, (key, p)
        assert 0.0 <= p["win_rate"] <= 1.0 and 0.0 <= p["tie_rate"] <= 1.0, (key, p)
        assert {"median_cost_ratio", "wilcoxon_p", "wilcoxon_p_less"} <= set(p)


def test_paired_by_iterations_holds_every_budget(bench: dict[str, Any]) -> None:
    study = bench["paired_by_iterations"]
    assert list(study) == ["20", "40"]
    for b in BUDGETS:
        _check_pairs(study[str(b)])
        assert study[str(b)]["evaluations"] == (b + 1) * bench["particles"]
    # the budgets are really run: the 40-iteration traces are 40 long, and less search
    # leaves RQPSO's median plan worse than at the scenario's 400 iterations
    longest = bench["convergence_longest"]
    assert longest["iterations"] == 40
    for opt in OPTIMIZERS:
        assert len(longest["trace_median"][opt]) == 40 == len(longest["evaluations"])
    assert longest["trace_median"]["rqpso"][-1] > bench["rqpso"]["trace_median"][-1]


def test_convergence_traces_are_indexed_by_evaluations(bench: dict[str, Any]) -> None:
    m, iters = bench["particles"], bench["iterations"]
    for opt in OPTIMIZERS:
        evals = bench[opt]["trace_evaluations"]
        assert len(evals) == len(bench[opt]["trace_median"]) == iters
        # the initial swarm, then one evaluation per particle an iteration (README: 8,020)
        assert evals[0] == 2 * m and evals[-1] == (iters + 1) * m
        assert set(np.diff(evals)) == {m}


def test_shift_box_widens_one_side_of_each_dimension(problem: dmpc.DmpcProblem) -> None:
    prob = problem
    lo, hi = prob.bounds()
    shifted, first_hi = shift_box(prob, np.random.default_rng(0), 0.5)
    new_lo, new_hi = shifted.bounds()
    assert not (np.array_equal(lo, new_lo) and np.array_equal(hi, new_hi))
    assert np.all(new_lo <= lo) and np.all(new_hi >= hi)  # the original box kept inside
    np.testing.assert_allclose(new_hi - new_lo, 1.5 * (hi - lo))
    upper = new_hi > hi
    assert np.array_equal(upper, new_lo == lo) and upper[0] == first_hi
    assert np.all(upper[1:] != upper[:-1])  # alternating by dimension
    # the old centre sits a third of the new width from the side that did not move
    rel = (0.5 * (lo + hi) - new_lo) / (new_hi - new_lo)
    np.testing.assert_allclose(rel, np.where(upper, 1 / 3, 2 / 3))


def test_the_optimisers_search_the_shifted_box(short_paper: Scenario,
                                              problem: dmpc.DmpcProblem) -> None:
    prob = problem
    opts = dataclasses.replace(dmpc.SolverOptions.from_config(short_paper.dmpc, "pso"),
                               iterations=30)
    plain = dmpc.solve_problem(prob, opts, np.random.default_rng(5))
    # the wrapper without a box is the problem itself, bit for bit
    base = {f.name: getattr(prob, f.name) for f in dataclasses.fields(dmpc.DmpcProblem)}
    same = dmpc.solve_problem(ShiftedBoxProblem(**base), opts, np.random.default_rng(5))
    np.testing.assert_array_equal(plain.u, same.u)
    shifted, _ = shift_box(prob, np.random.default_rng(0))
    moved = dmpc.solve_problem(shifted, opts, np.random.default_rng(5))
    assert moved.cost != plain.cost


def test_shifted_box_study(bench: dict[str, Any]) -> None:
    shifted = bench["shifted_box"]
    _check_pairs(shifted)
    assert shifted["iterations"] == 40  # the largest budget <= 400 given
    shift = shifted["shift"]
    assert shift["fraction_of_width"] == 0.5 and shift["instances_widened"] == INSTANCES
    assert len(shift["first_side_upper"]) == INSTANCES
    for opt in OPTIMIZERS:
        per = shifted["by_optimizer"][opt]
        assert 0.0 <= per["outside_original_box"] <= 1.0
        assert 0.0 <= per["violation_rate"] <= 1.0
    # a relabelling would leave every plan as it was
    assert sum(shifted["by_optimizer"][o]["costs_differ"] for o in OPTIMIZERS) >= 1


def test_parse_budgets() -> None:
    assert parse_budgets("400,100,100") == (100, 400)
    for bad in ("x", "0", "", "100,,200", "100,-5"):
        with pytest.raises(ValueError):
            parse_budgets(bad)


@pytest.mark.parametrize("value", ["x", "0", "100,,200", "-1"])
def test_cli_rejects_bad_budgets(value: str, capsys: pytest.CaptureFixture[str]) -> None:
    try:
        rc = formation_sitl_cli.main(["bench", str(PAPER), f"--budgets={value}"])
    except SystemExit as exc:
        rc = exc.code if isinstance(exc.code, int) else 1
    out, err = capsys.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and out == ""
    assert len(lines) == 1 and lines[0].startswith("formation-sitl bench: --budgets"), lines
