"""`formation-sitl bench`: solver benchmark on DMPC subproblems captured from a `sim` run.

The same instances are solved by rqpso, qpso and pso (compiled kernel) over several seeds,
and by RQPSO with the plain vectorised-numpy cost (`numpy_baseline`), all in this one run,
so the speed-up is a ratio measured side by side on this machine.

Fig. 14 as a study (docs/MODEL-CHOICES.md): the same pairs again at several iteration
budgets (`paired_by_iterations`, equal evaluations for all three), the convergence traces by
evaluations, and the paper's budget in a box shifted off the optimum's centre
(`shifted_box`), against the centre bias known from optimiser benchmarks.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from engine.shards import run_sim
from formation_core import dmpc
from formation_core.errors import ScenarioError
from formation_core.scenario import Scenario, load_scenario
from launcher import SCENARIO_HELP, OneLineParser, out_problem, resolve_scenario

OPTIMIZERS = ("rqpso", "qpso", "pso")
# iteration budgets of the paired study (`--budgets`): the paper's 400 with two halvings and
# two doublings, to see where the ordering of the optimisers changes with the budget
BUDGETS = (100, 200, 400, 800, 1600)
SHIFT_BUDGET = 400  # the shifted-box check runs at the paper's budget (or the largest below)
SHIFT_FRACTION = 0.5  # each dimension's box grows by this share of its width, on one side
SHIFT_SEED_OFFSET = 14  # the shift's sides are drawn apart from the solvers' seeds


@dataclass(frozen=True)
class ShiftedBoxProblem(dmpc.DmpcProblem):
    """A DMPC subproblem searched over another box: `solve` asks the problem for its bounds,
    so the optimisers see `box` while cost, constraints and model are the original's."""

    box: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None

    def bounds(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        if self.box is None:
            return super().bounds()
        return self.box[0].copy(), self.box[1].copy()


def shift_box(problem: dmpc.DmpcProblem, rng: np.random.Generator,
              fraction: float = SHIFT_FRACTION) -> tuple[ShiftedBoxProblem, bool]:
    """`problem` with its box widened by `fraction` of each width on one side, the sides
    alternating by dimension, the first drawn from `rng` (returned: True = upper side).

    The new box holds the old one, so every plan of the original is still there and the
    optimum moves off the box's centre (the old centre sits at 1/3 or 2/3 of the new width):
    an optimiser that did well only because the optimum sat at the centre loses it. Beyond
    the reachable set the model saturates, so such commands fly like the reachable extreme;
    only the move suppression, which weighs the commands themselves, tells them apart.
    """
    lo, hi = problem.bounds()
    width = hi - lo
    first_hi = bool(rng.integers(2))
    up = (np.arange(lo.size) % 2 == 0) == first_hi
    box = (np.where(up, lo, lo - fraction * width), np.where(up, hi + fraction * width, hi))
    base = {f.name: getattr(problem, f.name) for f in fields(dmpc.DmpcProblem)}
    return ShiftedBoxProblem(**base, box=box), first_hi


def parse_budgets(text: str) -> tuple[int, ...]:
    """`--budgets 100,200,400`: iteration counts >= 1, sorted, each once."""
    try:
        budgets = sorted({int(part) for part in text.split(",")})
    except ValueError:
        raise ValueError(f"{text!r}: comma-separated iteration counts (e.g. 100,400)") from None
    if budgets[0] < 1:
        raise ValueError("every budget must be >= 1")
    return tuple(budgets)


def _solve(problem: dmpc.DmpcProblem, scenario: Scenario, optimizer: str, seed: int,
           compiled: bool, iterations: int | None = None) -> tuple[float, dmpc.DmpcSolution]:
    options = dmpc.SolverOptions.from_config(scenario.dmpc, optimizer)
    if iterations is not None:  # the study's budget; every other setting the scenario's
        options = replace(options, iterations=iterations)
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    sol = dmpc.solve_problem(problem, options, rng, compiled=compiled)
    return (time.perf_counter() - t0) * 1000.0, sol


def _solver_seed(base_seed: int, instance: int, seed: int) -> int:
    return base_seed * 1000 + 17 * instance + seed


def _pass(problems: Sequence[dmpc.DmpcProblem], scenario: Scenario, optimizer: str,
          seeds: int, base_seed: int, iterations: int, traces: bool = False) -> dict[str, list]:
    """One optimiser on every (instance, seed), in that order and with the same solver seeds
    in every pass: passes of other optimisers, budgets or boxes pair with it draw for draw."""
    out: dict[str, list] = {"ms": [], "cost": [], "viol": [], "u": [], "trace": []}
    for j, prob in enumerate(problems):
        for s in range(seeds):
            ms, sol = _solve(prob, scenario, optimizer, _solver_seed(base_seed, j, s), True,
                             iterations)
            out["ms"].append(ms)
            out["cost"].append(sol.cost)
            out["viol"].append(sol.violation)
            out["u"].append(sol.u)
            if traces:  # best feasible cost so far: NaN while the best is infeasible
                out["trace"].append(np.where(sol.trace_violation > 0, np.nan, sol.trace_cost))
    return out


def evaluations(particles: int, iterations: int) -> list[int]:
    """Cost evaluations spent by the end of each iteration: the initial swarm, then one per
    particle an iteration (20 x 400: 8,020), the same for all three optimisers."""
    return [(t + 2) * particles for t in range(iterations)]


def _median_trace(traces: list[NDArray[np.float64]]) -> list[float | None]:
    tr = np.array(traces)
    with np.errstate(all="ignore"):
        med = np.nanmedian(np.where(np.isfinite(tr), tr, np.nan), axis=0)
    return [None if not np.isfinite(v) else float(v) for v in med]


def _summary(run: dict[str, list], particles: int, iterations: int) -> dict[str, Any]:
    return {
        "solve_ms": {"p50": float(np.percentile(run["ms"], 50)),
                     "p95": float(np.percentile(run["ms"], 95))},
        "final_cost": {"median": float(np.median(run["cost"])),
                       "mean": float(np.mean(run["cost"]))},
        "violation_rate": float(np.mean(np.asarray(run["viol"]) > 0)),
        "trace_median": _median_trace(run["trace"]),
        "trace_evaluations": evaluations(particles, iterations),
    }


def _paired(passes: dict[str, dict[str, list]]) -> dict[str, Any]:
    a = passes["rqpso"]
    return {f"rqpso_vs_{other}": paired_stats(a["cost"], a["viol"], passes[other]["cost"],
                                              passes[other]["viol"])
            for other in ("pso", "qpso")}


def _capture(scenario: Scenario, base_seed: int, instances: int) -> list[dmpc.DmpcProblem]:
    captured = run_sim(scenario, seed=base_seed, capture=True).problems
    if not captured:
        raise ValueError("the sim run solved no DMPC problem (no formation?)")
    pick = np.unique(np.linspace(0, len(captured) - 1, min(instances, len(captured))).astype(int))
    return [captured[i][2] for i in pick]


def run_bench(
    scenario: Scenario, *, instances: int = 40, seeds: int = 5, baseline_instances: int = 10,
    seed: int | None = None, budgets: Sequence[int] = BUDGETS,
) -> dict[str, Any]:
    """Capture the subproblems of a sim run and benchmark the optimisers on a spread of them:
    at the scenario's iterations, paired at each of `budgets`, and in a shifted box."""
    if not budgets or min(budgets) < 1:
        raise ValueError("run_bench: budgets must be iteration counts >= 1")
    budgets = sorted(set(budgets))
    base_seed = scenario.seed if seed is None else seed
    problems = _capture(scenario, base_seed, instances)
    # compile every path once outside the timings
    for opt in OPTIMIZERS:
        _solve(problems[0], scenario, opt, 0, True)
    m, iters = scenario.dmpc.particles, scenario.dmpc.iterations
    out: dict[str, Any] = {"instances": len(problems), "seeds": seeds, "particles": m,
                           "iterations": iters, "horizon": scenario.dmpc.horizon,
                           "budgets": budgets}
    t0 = time.perf_counter()
    main = {opt: _pass(problems, scenario, opt, seeds, base_seed, iters, traces=True)
            for opt in OPTIMIZERS}
    main_s = time.perf_counter() - t0
    for opt in OPTIMIZERS:
        out[opt] = _summary(main[opt], m, iters)
    out["paired"] = _paired(main)  # in (instance, seed) order: the same draws' seeds
    by_budget: dict[int, dict[str, dict[str, list]]] = {}
    out["paired_by_iterations"] = {}
    for b in budgets:  # the scenario's own budget is the pass above, not solved twice
        t0 = time.perf_counter()
        by_budget[b] = main if b == iters else {
            opt: _pass(problems, scenario, opt, seeds, base_seed, b, traces=b == budgets[-1])
            for opt in OPTIMIZERS}
        out["paired_by_iterations"][str(b)] = {
            **_paired(by_budget[b]), "evaluations": (b + 1) * m,
            "wall_s": main_s if b == iters else time.perf_counter() - t0}
    longest = by_budget[budgets[-1]]
    out["convergence_longest"] = {
        "iterations": budgets[-1], "evaluations": evaluations(m, budgets[-1]),
        "trace_median": {opt: _median_trace(longest[opt]["trace"]) for opt in OPTIMIZERS}}
    shift_b = max([b for b in budgets if b <= SHIFT_BUDGET], default=budgets[0])
    out["shifted_box"] = _shifted_study(problems, scenario, seeds, base_seed, shift_b,
                                        by_budget[shift_b])
    out["numpy_baseline"] = _baseline(problems[:baseline_instances], scenario, base_seed)
    return out


def _shifted_study(problems: Sequence[dmpc.DmpcProblem], scenario: Scenario, seeds: int,
                   base_seed: int, iterations: int,
                   centred: dict[str, dict[str, list]]) -> dict[str, Any]:
    """The paired comparison again with every instance's box shifted (`shift_box`), the same
    instances, seeds and budget; beside it, how each optimiser's plans moved against the
    centred box's (`centred`: the same pass in the original box)."""
    t0 = time.perf_counter()
    rng = np.random.default_rng(base_seed + SHIFT_SEED_OFFSET)
    shifted, first_hi = zip(*(shift_box(p, rng) for p in problems), strict=True)
    passes = {opt: _pass(shifted, scenario, opt, seeds, base_seed, iterations)
              for opt in OPTIMIZERS}
    boxes = [p.bounds() for p in problems]
    per_opt: dict[str, Any] = {}
    for opt in OPTIMIZERS:
        c_new, c_old = np.asarray(passes[opt]["cost"]), np.asarray(centred[opt]["cost"])
        feas = (np.asarray(passes[opt]["viol"]) <= 0) & (np.asarray(centred[opt]["viol"]) <= 0)
        outside = [bool(np.any((u < lo) | (u > hi)))
                   for u, (lo, hi) in zip(passes[opt]["u"], np.repeat(boxes, seeds, axis=0),
                                          strict=True)]
        per_opt[opt] = {
            "costs_differ": int(np.sum(c_new != c_old)),
            "median_cost_ratio_to_centred": (float(np.median(c_new[feas] / c_old[feas]))
                                             if feas.any() and np.all(c_old[feas] > 0)
                                             else None),
            "outside_original_box": float(np.mean(outside)),
            "violation_rate": float(np.mean(np.asarray(passes[opt]["viol"]) > 0)),
        }
    widened = [np.any(s.bounds()[0] != lo) or np.any(s.bounds()[1] != hi)
               for s, (lo, hi) in zip(shifted, boxes, strict=True)]
    return {
        **_paired(passes),
        "iterations": iterations,
        "evaluations": (iterations + 1) * scenario.dmpc.particles,
        "shift": {"fraction_of_width": SHIFT_FRACTION,
                  "rule": "each dimension's box widened on one side by fraction x its width, "
                          "the side alternating by dimension, the first drawn per instance; "
                          "the original box (and optimum) kept inside, off the new centre",
                  "seed": base_seed + SHIFT_SEED_OFFSET,
                  "first_side_upper": list(first_hi),
                  "instances_widened": int(np.sum(widened))},
        "by_optimizer": per_opt,
        "wall_s": time.perf_counter() - t0,
    }


def _baseline(problems: Sequence[dmpc.DmpcProblem], scenario: Scenario,
              base_seed: int) -> dict[str, Any]:
    base_times, fast_times = [], []
    for j, prob in enumerate(problems):
        ms_np, _ = _solve(prob, scenario, "rqpso", _solver_seed(base_seed, j, 0), False)
        ms_fast, _ = _solve(prob, scenario, "rqpso", _solver_seed(base_seed, j, 0), True)
        base_times.append(ms_np)
        fast_times.append(ms_fast)
    return {
        "solve_ms": {"p50": float(np.percentile(base_times, 50)),
                     "p95": float(np.percentile(base_times, 95))},
        "instances": len(base_times),
        "compiled_same_instances_ms_p50": float(np.percentile(fast_times, 50)),
        "speedup_p50": float(np.percentile(base_times, 50) / np.percentile(fast_times, 50)),
    }


def paired_stats(cost_a: Sequence[float], viol_a: Sequence[float], cost_b: Sequence[float],
                 viol_b: Sequence[float]) -> dict[str, Any]:
    """A against B on the same (instance, seed) pairs: how often A's plan is better by the
    solver's own rule (less violation; equal violation, less cost), the median cost ratio
    A/B over the pairs where both are feasible, and the Wilcoxon signed-rank p-value of the
    cost differences there (two-sided; `wilcoxon_p_less`: A's costs lower, one-sided)."""
    from scipy.stats import wilcoxon

    ca, va, cb, vb = (np.asarray(x, dtype=float) for x in (cost_a, viol_a, cost_b, viol_b))
    if not ca.shape == va.shape == cb.shape == vb.shape:
        raise ValueError("paired_stats: the four sequences must have one length")
    better = (va < vb) | ((va == vb) & (ca < cb))
    tie = (va == vb) & (ca == cb)
    both = (va <= 0) & (vb <= 0) & (cb > 0)
    out: dict[str, Any] = {"pairs": len(ca), "win_rate": float(better.mean()),
                           "tie_rate": float(tie.mean()), "both_feasible": int(both.sum())}
    if both.any():
        out["median_cost_ratio"] = float(np.median(ca[both] / cb[both]))
        diff = ca[both] - cb[both]
        if np.any(diff != 0):
            out["wilcoxon_p"] = float(wilcoxon(ca[both], cb[both]).pvalue)
            out["wilcoxon_p_less"] = float(wilcoxon(ca[both], cb[both],
                                                    alternative="less").pvalue)
    out.setdefault("median_cost_ratio", None)
    out.setdefault("wilcoxon_p", None)
    out.setdefault("wilcoxon_p_less", None)
    return out


def render_bench_figure(bench: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(16, 4))
    longest = bench["convergence_longest"]
    for opt in OPTIMIZERS:
        tr = np.array([np.nan if v is None else v for v in bench[opt]["trace_median"]])
        (line,) = ax1.plot(bench[opt]["trace_evaluations"], tr,
                           label=f"{opt} ({bench['iterations']} it.)")
        if longest["iterations"] != bench["iterations"]:
            tr = np.array([np.nan if v is None else v for v in longest["trace_median"][opt]])
            ax1.plot(longest["evaluations"], tr, "--", color=line.get_color(), lw=0.8,
                     label=f"{opt} ({longest['iterations']} it.)")
    ax1.set_xscale("log")
    ax1.set_yscale("log")
    ax1.set_xlabel(f"cost evaluations ({bench['particles']} particles x iterations)")
    ax1.set_ylabel("median best feasible cost")
    ax1.set_title("Convergence on captured DMPC instances (Fig. 14)")
    ax1.legend(fontsize=7)
    _render_win_rates(ax2, bench)
    names = [*OPTIMIZERS, "numpy_baseline"]
    p50 = [bench[n]["solve_ms"]["p50"] for n in names]
    ax3.bar(names, p50)
    ax3.set_ylabel("solve time p50 (ms)")
    ax3.set_yscale("log")
    ax3.set_title("Solve time per agent-step")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _render_win_rates(ax: Any, bench: dict[str, Any]) -> None:
    """RQPSO's paired win rate by budget (evaluations), the shifted box as open markers."""
    study = bench["paired_by_iterations"]
    evals = [study[k]["evaluations"] for k in study]
    shifted = bench["shifted_box"]
    for other in ("pso", "qpso"):
        key = f"rqpso_vs_{other}"
        (line,) = ax.plot(evals, [study[k][key]["win_rate"] for k in study], "o-",
                          label=f"RQPSO vs {other.upper()}")
        ax.plot([shifted["evaluations"]], [shifted[key]["win_rate"]],
                "s", mfc="none", color=line.get_color(), label=f"vs {other.upper()}, shifted box")
    ax.axhline(0.5, color="grey", lw=0.8, ls=":")
    ax.set_xscale("log")
    ax.set_ylim(0.0, 1.0)
    ax.set_xlabel("cost evaluations per solve (equal for both)")
    ax.set_ylabel("RQPSO win rate over paired (instance, seed) runs")
    ax.set_title("Paired comparison by budget")
    ax.legend(fontsize=7)


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="formation-sitl bench", description=__doc__.split("\n")[0])
    p.add_argument("scenario", type=Path,
                   help=SCENARIO_HELP)
    p.add_argument("--out", type=Path, default=Path("out/bench"),
                   help="output directory (default %(default)s)")
    p.add_argument("--instances", type=int, default=40,
                   help="DMPC instances captured from the sim run (default %(default)s)")
    p.add_argument("--seeds", type=int, default=5,
                   help="solver seeds per instance and optimizer (default %(default)s)")
    p.add_argument("--baseline-instances", type=int, default=10,
                   help="instances also solved by the numpy baseline (default %(default)s)")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of the sim run and of the solvers (default: the scenario's)")
    p.add_argument("--budgets", default=",".join(map(str, BUDGETS)),
                   help="iteration budgets of the paired study, comma-separated; the "
                        f"shifted-box check runs at the largest <= {SHIFT_BUDGET} "
                        "(default %(default)s)")
    return p


def main(argv: Sequence[str]) -> int:
    args = build_parser().parse_args(list(argv))
    args.scenario = resolve_scenario(args.scenario)
    for name in ("instances", "seeds", "baseline_instances"):
        if getattr(args, name) < 1:
            print(f"formation-sitl bench: --{name.replace('_', '-')}: must be >= 1",
                  file=sys.stderr)
            return 2
    if args.seed is not None and args.seed < 0:
        print("formation-sitl bench: --seed: must be >= 0", file=sys.stderr)
        return 2
    try:
        budgets = parse_budgets(args.budgets)
    except ValueError as exc:
        print(f"formation-sitl bench: --budgets: {exc}", file=sys.stderr)
        return 2
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(f"formation-sitl bench: {exc}", file=sys.stderr)
        return 2
    problem = out_problem(args.out.resolve())  # before the benchmark, not after it
    if problem is not None:
        print(f"formation-sitl bench: --out {args.out}: {problem}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    bench = run_bench(scenario, instances=args.instances, seeds=args.seeds,
                      baseline_instances=args.baseline_instances, seed=args.seed,
                      budgets=budgets)
    bench["wall_s"] = time.perf_counter() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench.json").write_text(json.dumps(bench, indent=2) + "\n")
    render_bench_figure(bench, args.out / "bench.png")
    _print_summary(bench)
    return 0


def _print_summary(bench: dict[str, Any]) -> None:
    for opt in (*OPTIMIZERS, "numpy_baseline"):
        b = bench[opt]
        extra = ""
        if opt in OPTIMIZERS:
            extra = (f"  final cost median {b['final_cost']['median']:.4g}"
                     f"  violation rate {b['violation_rate']:.3f}")
        print(f"{opt:15s} solve p50 {b['solve_ms']['p50']:8.2f} ms  p95 "
              f"{b['solve_ms']['p95']:8.2f} ms{extra}")
    print(f"speed-up (numpy baseline / compiled rqpso, p50, same instances): "
          f"{bench['numpy_baseline']['speedup_p50']:.1f}x")
    for key, p in bench["paired"].items():
        ratio = "n/a" if p["median_cost_ratio"] is None else f"{p['median_cost_ratio']:.3f}"
        pval = "n/a" if p["wilcoxon_p"] is None else f"{p['wilcoxon_p']:.2g}"
        print(f"{key}: wins {p['win_rate']:.0%} of {p['pairs']} paired (instance, seed) runs, "
              f"median cost ratio {ratio}, Wilcoxon p {pval}")
    print(f"paired by budget ({bench['particles']} particles, the same instances and seeds; "
          "win rate / median cost ratio RQPSO/other / one-sided Wilcoxon p, RQPSO lower):")
    print(f"{'iterations':>12s} {'evaluations':>11s}  {'RQPSO vs PSO':^26s}  "
          f"{'RQPSO vs QPSO':^26s}  {'wall s':>7s}")
    rows = list(bench["paired_by_iterations"].items())
    shifted = bench["shifted_box"]
    rows.append((f"{shifted['iterations']} shifted", shifted))
    for label, row in rows:
        cells = [_cell(row[f"rqpso_vs_{other}"]) for other in ("pso", "qpso")]
        print(f"{label:>12s} {row['evaluations']:>11d}  {cells[0]:^26s}  {cells[1]:^26s}  "
              f"{row['wall_s']:7.1f}")
    per = shifted["by_optimizer"]
    ratios = ", ".join(f"{o} {_num(per[o]['median_cost_ratio_to_centred'], '.4f')}"
                       for o in OPTIMIZERS)
    outside = ", ".join(f"{o} {per[o]['outside_original_box']:.1%}" for o in OPTIMIZERS)
    print(f"shifted box (+{shifted['shift']['fraction_of_width']:.0%} of each width on one "
          f"side): median plan cost / the centred box's: {ratios}; "
          f"final plans outside the original box: {outside}")


def _num(value: float | None, fmt: str) -> str:
    return "n/a" if value is None else format(value, fmt)


def _cell(p: dict[str, Any]) -> str:
    ratio, pless = _num(p["median_cost_ratio"], ".3f"), _num(p["wilcoxon_p_less"], ".2g")
    return f"{p['win_rate']:5.1%} / {ratio} / {pless}"
