"""`formation-sitl bench`: solver benchmark on DMPC subproblems captured from a `sim` run.

The same instances are solved by rqpso, qpso and pso (compiled kernel) over several seeds,
and by RQPSO with the plain vectorised-numpy cost (`numpy_baseline`), all in this one run,
so the speed-up is a ratio measured side by side on this machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from engine.shards import run_sim
from formation_core import dmpc
from formation_core.errors import ScenarioError
from formation_core.scenario import Scenario, load_scenario
from launcher import SCENARIO_HELP, OneLineParser, out_problem, resolve_scenario

OPTIMIZERS = ("rqpso", "qpso", "pso")


def _solve(problem: dmpc.DmpcProblem, scenario: Scenario, optimizer: str, seed: int,
           compiled: bool) -> tuple[float, dmpc.DmpcSolution]:
    options = dmpc.SolverOptions.from_config(scenario.dmpc, optimizer)
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    sol = dmpc.solve_problem(problem, options, rng, compiled=compiled)
    return (time.perf_counter() - t0) * 1000.0, sol


def run_bench(
    scenario: Scenario, *, instances: int = 40, seeds: int = 5, baseline_instances: int = 10,
    seed: int | None = None,
) -> dict[str, Any]:
    """Capture the subproblems of a sim run and benchmark the optimisers on a spread of them."""
    base_seed = scenario.seed if seed is None else seed
    captured = run_sim(scenario, seed=base_seed, capture=True).problems
    if not captured:
        raise ValueError("the sim run solved no DMPC problem (no formation?)")
    pick = np.unique(np.linspace(0, len(captured) - 1, min(instances, len(captured))).astype(int))
    problems = [captured[i][2] for i in pick]
    # compile every path once outside the timings
    for opt in OPTIMIZERS:
        _solve(problems[0], scenario, opt, 0, True)
    out: dict[str, Any] = {"instances": len(problems), "seeds": seeds,
                           "particles": scenario.dmpc.particles,
                           "iterations": scenario.dmpc.iterations,
                           "horizon": scenario.dmpc.horizon}
    paired: dict[str, tuple[list[float], list[float]]] = {}
    for opt in OPTIMIZERS:
        times, costs, viols, traces = [], [], [], []
        for j, prob in enumerate(problems):
            for s in range(seeds):
                ms, sol = _solve(prob, scenario, opt, base_seed * 1000 + 17 * j + s, True)
                times.append(ms)
                costs.append(sol.cost)
                viols.append(sol.violation)
                traces.append(np.where(sol.trace_violation > 0, np.nan, sol.trace_cost))
        paired[opt] = (costs, viols)  # in (instance, seed) order: the same draws' seeds
        tr = np.array(traces)
        with np.errstate(all="ignore"):
            med = np.nanmedian(np.where(np.isfinite(tr), tr, np.nan), axis=0)
        out[opt] = {
            "solve_ms": {"p50": float(np.percentile(times, 50)),
                         "p95": float(np.percentile(times, 95))},
            "final_cost": {"median": float(np.median(costs)), "mean": float(np.mean(costs))},
            "violation_rate": float(np.mean(np.asarray(viols) > 0)),
            "trace_median": [None if not np.isfinite(v) else float(v) for v in med],
        }
    out["paired"] = {f"rqpso_vs_{other}": paired_stats(*paired["rqpso"], *paired[other])
                     for other in ("pso", "qpso")}
    base_times, fast_times = [], []
    for j, prob in enumerate(problems[:baseline_instances]):
        ms_np, _ = _solve(prob, scenario, "rqpso", base_seed * 1000 + 17 * j, False)
        ms_fast, _ = _solve(prob, scenario, "rqpso", base_seed * 1000 + 17 * j, True)
        base_times.append(ms_np)
        fast_times.append(ms_fast)
    out["numpy_baseline"] = {
        "solve_ms": {"p50": float(np.percentile(base_times, 50)),
                     "p95": float(np.percentile(base_times, 95))},
        "instances": len(base_times),
        "compiled_same_instances_ms_p50": float(np.percentile(fast_times, 50)),
        "speedup_p50": float(np.percentile(base_times, 50) / np.percentile(fast_times, 50)),
    }
    return out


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

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    for opt in OPTIMIZERS:
        tr = np.array([np.nan if v is None else v for v in bench[opt]["trace_median"]])
        ax1.plot(np.arange(1, len(tr) + 1), tr, label=opt)
    ax1.set_yscale("log")
    ax1.set_xlabel("iteration")
    ax1.set_ylabel("median best feasible cost")
    ax1.set_title("Convergence on captured DMPC instances (Fig. 14)")
    ax1.legend()
    names = [*OPTIMIZERS, "numpy_baseline"]
    p50 = [bench[n]["solve_ms"]["p50"] for n in names]
    ax2.bar(names, p50)
    ax2.set_ylabel("solve time p50 (ms)")
    ax2.set_yscale("log")
    ax2.set_title("Solve time per agent-step")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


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
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(f"formation-sitl bench: {exc}", file=sys.stderr)
        return 2
    problem = out_problem(args.out.resolve())  # before the benchmark, not after it
    if problem is not None:
        print(f"formation-sitl bench: --out {args.out}: {problem}", file=sys.stderr)
        return 2
    bench = run_bench(scenario, instances=args.instances, seeds=args.seeds,
                      baseline_instances=args.baseline_instances, seed=args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench.json").write_text(json.dumps(bench, indent=2) + "\n")
    render_bench_figure(bench, args.out / "bench.png")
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
    return 0
