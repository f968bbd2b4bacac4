"""`formation-sitl mc`: a Monte Carlo safety certificate, on every local core or a Dask cluster.

    formation-sitl mc SCENARIO --runs N --out DIR [--workers K] [--scheduler tcp://HOST:PORT]
                      [--seed S] [--no-figures]

Run i is `sim` of the scenario perturbed by the draws of its own seed (`[montecarlo]`,
`formation_core.montecarlo`). Runs go to a process pool over every local core (the default),
or with `--scheduler` to an existing Dask distributed cluster (`dask scheduler`, `dask
worker`); a run gives the same report wherever it ran. Every finished run is stored as it
finishes in DIR/mc.sqlite: Ctrl-C loses nothing, and the same command again skips the
finished runs and completes the rest. At the end DIR/certificate.json and certificate.md
(and the figures), and for the worst runs a standalone scenario file DIR/worst/run_NNNN.toml
that `formation-sitl sim` replays to the same report.

Exit status: 0 when no run violated safety, 4 when one did, 1 when a run raised, 2 for bad
input, 130/143 when interrupted (the finished runs are kept).
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import json
import math
import multiprocessing
import os
import re
import signal
import socket
import sqlite3
import sys
import time
import tomllib
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from types import FrameType
from typing import Any

import tomli_w

from formation_core.errors import ScenarioError
from formation_core.metrics import json_ready
from formation_core.montecarlo import (
    CERTIFICATE_KINDS,
    certificate,
    perturb_document,
    run_seed,
    run_summary,
)
from formation_core.scenario import Scenario, load_scenario, parse_scenario
from launcher import SCENARIO_HELP, OneLineParser, out_problem, resolve_scenario
from wire.rundir import EXIT_SAFETY, write_provenance

__all__ = ["Store", "main", "run_document"]

EXIT_INTERRUPTED = {signal.SIGINT: 130, signal.SIGTERM: 143}
_SCHEDULER = re.compile(r"tcp://[A-Za-z0-9.\-\[\]:]+:\d{1,5}")


# --------------------------------------------------------------------------- one run


def run_document(text: str) -> dict[str, Any]:
    """Run one perturbed scenario (its TOML text) with `sim`; the report, as `sim` writes it.

    A top-level function of plain data in and out, so that a process pool and a Dask worker
    can run it alike.
    """
    from engine.shards import run_sim

    scenario = parse_scenario(tomllib.loads(text), source="mc run")
    t0 = time.perf_counter()
    result = run_sim(scenario, seed=scenario.seed)
    report = dict(result.report)
    report["wall_s"] = round(time.perf_counter() - t0, 3)
    report["host"] = socket.gethostname()
    # as `sim` writes report.json: NaN as null, plain JSON types only
    return json.loads(json.dumps(json_ready(report), default=_plain, allow_nan=False))


def _plain(x: Any) -> Any:
    if hasattr(x, "item"):
        return x.item()
    if isinstance(x, set | frozenset | tuple):
        return list(x)
    raise TypeError(f"not JSON: {type(x).__name__}")


def _worker_init(scenario_text: str) -> None:
    """A pool worker: the parent owns Ctrl-C (it stops the workers with SIGTERM, which kills
    them outright), and the compiled solver is loaded before the first run."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    from onboard.agent import warmup

    warmup(parse_scenario(tomllib.loads(scenario_text), source="mc worker"))


# --------------------------------------------------------------------------- the store


class Store:
    """DIR/mc.sqlite: the study (scenario text, base seed) and every finished run."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.db = sqlite3.connect(str(path))
        self.db.execute("CREATE TABLE IF NOT EXISTS study (key TEXT PRIMARY KEY, value TEXT)")
        self.db.execute(
            "CREATE TABLE IF NOT EXISTS runs (run INTEGER PRIMARY KEY, seed INTEGER NOT NULL,"
            " scenario TEXT NOT NULL, report TEXT, error TEXT, wall_s REAL, host TEXT)")
        self.db.commit()

    def bind(self, scenario_text: str, base_seed: int) -> str | None:
        """Tie the store to one study; the reason if it holds another one's runs."""
        want = {"scenario_sha256": hashlib.sha256(scenario_text.encode()).hexdigest(),
                "base_seed": str(base_seed)}
        have = dict(self.db.execute("SELECT key, value FROM study").fetchall())
        for key, value in want.items():
            if key in have and have[key] != value:
                return (f"{self.path} holds runs of another study ({key} differs); "
                        "use another --out")
        self.db.executemany("INSERT OR IGNORE INTO study VALUES (?, ?)", list(want.items()))
        self.db.commit()
        return None

    def done(self) -> set[int]:
        return {r for (r,) in self.db.execute("SELECT run FROM runs WHERE error IS NULL")}

    def put(self, run: int, seed: int, text: str, report: dict[str, Any] | None,
            error: str | None) -> None:
        self.db.execute(
            "INSERT OR REPLACE INTO runs VALUES (?, ?, ?, ?, ?, ?, ?)",
            (run, seed, text, None if report is None else json.dumps(report), error,
             None if report is None else report.get("wall_s"),
             None if report is None else report.get("host")))
        self.db.commit()  # a finished run survives whatever comes next

    def results(self, runs: int) -> tuple[list[tuple[int, int, str, dict[str, Any]]], int]:
        """(run, seed, scenario text, report) of runs 0..runs-1 that finished; and errors."""
        out, errors = [], 0
        for run, seed, text, report, error in self.db.execute(
                "SELECT run, seed, scenario, report, error FROM runs WHERE run < ? ORDER BY run",
                (runs,)):
            if error is not None:
                errors += 1
            else:
                out.append((run, seed, text, json.loads(report)))
        return out, errors

    def close(self) -> None:
        self.db.close()


# --------------------------------------------------------------------------- executors


RunAll = Callable[[list[str]], Iterator[tuple[int, Any, str | None]]]


def _error_of(fut: Any) -> str | None:
    """A finished future's error as one line (a run that raised, a worker that died, a
    cancelled task), or None for a result."""
    try:
        exc = fut.exception()
    except BaseException as cancelled:
        return f"{type(cancelled).__name__}: {cancelled}"
    return None if exc is None else f"{type(exc).__name__}: {exc}"


def _local(workers: int, scenario_text: str) -> RunAll:
    def run_all(texts: list[str]) -> Iterator[tuple[int, Any, str | None]]:
        # spawned, not forked: a worker shares no lock or thread with this process (the
        # progress bar's); a worker that dies fails its runs (BrokenProcessPool), it never
        # hangs the study
        ex = cf.ProcessPoolExecutor(max_workers=workers,
                                    mp_context=multiprocessing.get_context("spawn"),
                                    initializer=_worker_init, initargs=(scenario_text,))
        try:
            futures = {ex.submit(run_document, t): k for k, t in enumerate(texts)}
            for fut in cf.as_completed(futures):
                error = _error_of(fut)
                yield futures[fut], None if error else fut.result(), error
        finally:
            # an interrupted study stops its runs at once; the finished ones are stored
            for proc in list(getattr(ex, "_processes", {}).values()):
                proc.terminate()
            ex.shutdown(wait=True, cancel_futures=True)
    return run_all


def _dask(address: str) -> RunAll:
    def run_all(texts: list[str]) -> Iterator[tuple[int, Any, str | None]]:
        from distributed import Client, as_completed

        with Client(address, timeout="30s") as client:
            futures = client.map(run_document, texts, pure=False)
            index = {f.key: k for k, f in enumerate(futures)}
            try:
                for fut in as_completed(futures):
                    error = _error_of(fut)
                    yield index[fut.key], None if error else fut.result(), error
            finally:
                client.cancel(futures)
    return run_all


# --------------------------------------------------------------------------- outputs


def write_certificate(out: Path, cert: dict[str, Any], scenario: Scenario,
                      results: Sequence[tuple[int, int, str, dict[str, Any]]],
                      figures: bool) -> None:
    worst_dir = out / "worst"
    worst_dir.mkdir(exist_ok=True)
    texts = {run: text for run, _, text, _ in results}
    for w in cert["worst"]:
        name = f"run_{w['run']:04d}.toml"
        (worst_dir / name).write_text(texts[w["run"]], encoding="utf-8")
        w["replay"] = f"worst/{name}"
    (out / "certificate.json").write_text(json.dumps(cert, indent=2, allow_nan=False) + "\n")
    (out / "certificate.md").write_text(certificate_markdown(cert, scenario))
    if figures:
        write_figures(out, cert, scenario)


def certificate_markdown(cert: dict[str, Any], scenario: Scenario) -> str:
    lines = [f"# Monte Carlo certificate: {cert['scenario']}", "",
             f"- runs: {cert['runs']} (base seed {cert['base_seed']}); failed: "
             f"{cert['failed_runs']}; errors: {cert['errors']}",
             f"- per-run failure probability <= {cert['failure_upper_95']:.4f} "
             f"(one-sided Clopper-Pearson, {cert['confidence']:.0%})",
             "- runs with a violation, by kind: " + ", ".join(
                 f"{k} {v}" for k, v in cert["violations_by_kind"].items()),
             f"- d_safe {scenario.formation.d_safe_m:g} m", "",
             "| quantity | min | p5 | p50 | p95 | max |", "|---|---|---|---|---|---|"]
    for key, d in cert["distributions"].items():
        if d is not None:
            lines.append(f"| {key} | " + " | ".join(f"{d[q]:.1f}" for q in
                                                   ("min", "p5", "p50", "p95", "max")) + " |")
    lines += ["", "Worst runs (replay: `formation-sitl sim FILE`):", ""]
    lines += [f"- run {w['run']} (seed {w['seed']}): {'FAILED' if w['failed'] else 'ok'}, "
              f"min separation {_m(w['min_separation_m'])} -> `{w['replay']}`"
              for w in cert["worst"]]
    return "\n".join(lines) + "\n"


def write_figures(out: Path, cert: dict[str, Any], scenario: Scenario) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = cert["per_run"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, key, limit, label in (
            (axes[0], "min_separation_m", scenario.formation.d_safe_m, "d_safe"),
            (axes[1], "tracking_error_max_m", scenario.fsm.position_tolerance_m,
             "I2 position tolerance")):
        ok = [r[key] for r in runs if r[key] is not None and not r["failed"]]
        bad = [r[key] for r in runs if r[key] is not None and r["failed"]]
        ax.hist([ok, bad], bins=30, stacked=True, color=["tab:blue", "tab:red"],
                label=["safe runs", "failed runs"])
        ax.axvline(limit, color="k", linestyle="--", label=label)
        ax.set_xlabel(key.replace("_", " "))
        ax.set_ylabel("runs")
        ax.legend()
    fig.suptitle(f"{cert['scenario']}: {cert['runs']} runs, {cert['failed_runs']} failed, "
                 f"failure <= {cert['failure_upper_95']:.3f} (95 %)")
    fig.tight_layout()
    fig.savefig(out / "certificate.png", dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------- command


def build_parser() -> OneLineParser:
    p = OneLineParser(prog="formation-sitl mc", description=__doc__.split("\n")[0])
    p.add_argument("scenario", type=Path,
                   help=SCENARIO_HELP)
    p.add_argument("--runs", type=int, required=True, help="number of runs N")
    p.add_argument("--out", type=Path, required=True, help="study directory (resumable)")
    p.add_argument("--workers", type=int, default=None,
                   help="local worker processes (default: every core)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="run on this Dask distributed scheduler instead of locally")
    p.add_argument("--seed", type=int, default=None,
                   help="base seed (default: the scenario's); run i's seed derives from it")
    p.add_argument("--no-figures", action="store_true", help="skip certificate.png")
    return p


def main(argv: Sequence[str]) -> int:
    args = build_parser().parse_args(list(argv))

    def bad(msg: str) -> int:
        print(f"formation-sitl mc: {msg}", file=sys.stderr)
        return 2

    args.scenario = resolve_scenario(args.scenario)
    try:
        scenario = load_scenario(args.scenario)  # every problem of the file, one line
        text = Path(args.scenario).read_text(encoding="utf-8")
        doc = tomllib.loads(text)
    except (OSError, UnicodeDecodeError, ScenarioError, tomllib.TOMLDecodeError) as exc:
        return bad(str(exc))
    if not 1 <= args.runs <= 1_000_000:
        return bad(f"--runs: must be in 1..1000000 (got {args.runs})")
    if args.workers is not None and not 1 <= args.workers <= 1024:
        return bad(f"--workers: must be in 1..1024 (got {args.workers})")
    if args.workers is not None and args.scheduler is not None:
        return bad("--workers: the Dask cluster's workers run the runs; drop one of the two")
    if args.scheduler is not None and not _SCHEDULER.fullmatch(args.scheduler):
        return bad(f"--scheduler: must be tcp://HOST:PORT (got {args.scheduler!r})")
    if args.seed is not None and args.seed < 0:
        return bad(f"--seed: must be >= 0 (got {args.seed})")
    base_seed = scenario.seed if args.seed is None else args.seed
    out: Path = args.out
    problem = out_problem(out.resolve())
    if problem is not None:
        return bad(f"--out {out}: {problem}")
    try:
        out.mkdir(parents=True, exist_ok=True)
        store = Store(out / "mc.sqlite")
        problem = store.bind(text, base_seed)
    except (OSError, sqlite3.Error) as exc:
        return bad(f"--out {out}: cannot keep the study there ({exc})")
    try:
        if problem is not None:
            return bad(problem)
        write_provenance(out, ["mc", *argv])
        return _study(args, scenario, text, doc, base_seed, store, out)
    finally:
        store.close()


def _study(args: Any, scenario: Scenario, scenario_text: str, doc: dict[str, Any],
           base_seed: int, store: Store, out: Path) -> int:
    done = store.done() & set(range(args.runs))
    todo = [k for k in range(args.runs) if k not in done]
    seeds = {k: run_seed(base_seed, k) for k in todo}
    texts = {k: tomli_w.dumps(perturb_document(doc, scenario, seeds[k])) for k in todo}
    workers = args.workers or os.cpu_count() or 1
    where = (f"Dask cluster {args.scheduler}" if args.scheduler
             else f"{workers} local worker{'s' * (workers != 1)}")
    print(f"formation-sitl mc: {scenario.name}: {args.runs} runs ({len(done)} already done), "
          f"on {where}", file=sys.stderr)
    stop = {"signal": None}

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        stop["signal"] = signum
        raise KeyboardInterrupt

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    failures = sum(1 for *_, rep in store.results(args.runs)[0]
                   if any(rep.get(k) for k in CERTIFICATE_KINDS))
    order = list(todo)
    run_all = _dask(args.scheduler) if args.scheduler else _local(workers, scenario_text)
    progress = _Progress(args.runs, len(done), failures)
    results_in = run_all([texts[k] for k in order]) if order else iter(())
    try:
        for j, report, error in results_in:
            k = order[j]
            store.put(k, seeds[k], texts[k], report, error)
            progress.update(report, error)
    except (OSError, TimeoutError) as exc:  # the cluster cannot be reached, or went away
        progress.close()
        print(f"formation-sitl mc: {where}: {exc}; {len(store.done())} runs kept in "
              f"{store.path}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        signum = stop["signal"] or signal.SIGINT
        progress.close()
        print(f"formation-sitl mc: interrupted; {len(store.done())} of {args.runs} runs kept "
              f"in {store.path} (the same command completes the rest)", file=sys.stderr)
        return EXIT_INTERRUPTED.get(signum, 130)
    finally:
        if hasattr(results_in, "close"):
            results_in.close()  # stops the workers now (an interrupted study), not at exit
        for s, h in previous.items():
            signal.signal(s, h)
        progress.close()
    results, errors = store.results(args.runs)
    per_run = [run_summary(run, seed, rep) for run, seed, _, rep in results]
    cert = certificate(per_run, scenario=scenario.name, base_seed=base_seed, errors=errors)
    write_certificate(out, cert, scenario, results, not args.no_figures)
    print(f"{scenario.name}: {cert['runs']} runs, {cert['failed_runs']} failed, "
          f"{errors} errors; failure probability <= {cert['failure_upper_95']:.4f} (95 %); "
          f"min separation {_fmt(cert['distributions']['min_separation_m'])} -> "
          f"{out / 'certificate.json'}"
          + ("  [SAFETY VIOLATIONS]" if cert["failed_runs"] else ""))
    if errors:
        return 1
    return EXIT_SAFETY if cert["failed_runs"] else 0


def _m(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.0f} m"


def _fmt(d: dict[str, Any] | None) -> str:
    return "n/a" if d is None else f"{d['min']:.0f} m (p50 {d['p50']:.0f} m)"


class _Progress:
    """Runs done, failures so far and ETA: a rich bar on a terminal, else a line per 10 %."""

    def __init__(self, total: int, done: int, failures: int) -> None:
        self.total, self.done, self.failures, self.errors = total, done, failures, 0
        self.t0 = time.monotonic()
        self.started_at = done
        self.bar = None
        self._next_line = done + max(1, total // 10)
        if sys.stderr.isatty():
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeRemainingColumn,
            )

            self.bar = Progress(TextColumn("mc"), BarColumn(), MofNCompleteColumn(),
                                TextColumn("failed {task.fields[failed]}"),
                                TimeRemainingColumn(), console=Console(stderr=True))
            self.bar.start()
            self.task = self.bar.add_task("mc", total=total, completed=done, failed=failures)

    def update(self, report: dict[str, Any] | None, error: str | None) -> None:
        self.done += 1
        if error is not None:
            self.errors += 1
        elif report is not None and any(report.get(k) for k in CERTIFICATE_KINDS):
            self.failures += 1
        if self.bar is not None:
            self.bar.update(self.task, completed=self.done, failed=self.failures)
        elif self.done >= self._next_line or self.done == self.total:
            self._next_line = self.done + max(1, self.total // 10)
            rate = (self.done - self.started_at) / max(time.monotonic() - self.t0, 1e-9)
            eta = (self.total - self.done) / rate if rate > 0 else math.inf
            print(f"formation-sitl mc: {self.done}/{self.total} runs, {self.failures} failed, "
                  f"{self.errors} errors, ETA {eta:.0f} s", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()
            self.bar = None
