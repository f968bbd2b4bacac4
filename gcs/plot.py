"""`formation-sitl plot RUN`: figures and `summary.md` from a run directory or a tlog.

RUN is either a directory written by `sim`/`up` (``trajectories.npz``, ``scenario.toml``,
``report.json``; a directory holding only the clock's ``journal.jsonl`` or a ``.tlog`` works
too) or a ``.tlog`` or journal file, whose scenario comes from ``--scenario`` or a
``scenario.toml`` next to it. A journal is read by the loader `main` is given (the
command's: launcher/plot.py, the clock's record of the steps it journaled). Figures and the
summary (and `run.mcap`, for Foxglove) go to ``--out`` (default: the run directory, or the
tlog's directory).

With ``--http HOST:PORT`` it writes nothing and serves the run in the browser map instead
(a time slider; ``#t=SECONDS`` in the URL opens it at that time) until Ctrl-C or
``--duration``.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from formation_core.errors import FormationError
from formation_core.orders import fenced
from formation_core.record import RunRecord
from formation_core.scenario import Scenario, load_scenario
from gcs.figures import render_figures
from gcs.livemap import record_frames, scene_of, tlog_plans
from gcs.summary import write_summary
from gcs.tlog import record_from_tlog
from gcs.web import MapServer, parse_http_address
from wire.cli import OneLineParser, UsageError
from wire.rundir import write_mcap
from wire.runfile import load_record

RUN_FILE = "trajectories.npz"
JOURNAL_FILE = "journal.jsonl"  # the lockstep clock's (clock/journal.py)
JournalLoader = Callable[[Path, Scenario], RunRecord]


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(raise_usage=True, prog="formation-sitl plot",
                      description=__doc__.splitlines()[0])
    p.add_argument("run", metavar="RUN", help="run directory or .tlog file")
    p.add_argument("--scenario", metavar="FILE",
                   help="scenario file (default: scenario.toml in the run directory / "
                        "next to the tlog)")
    p.add_argument("--out", metavar="DIR", help="where to write the PNGs and summary.md")
    p.add_argument("--uav", type=int, metavar="ID",
                   help="UAV of the command figures (default: the first, UAV1)")
    p.add_argument("--dt", type=float, metavar="S",
                   help="control step for a tlog (default: the scenario's dt_s)")
    p.add_argument("--http", metavar="HOST:PORT",
                   help="replay the run in a browser at http://HOST:PORT/ instead of "
                        "writing figures (port 0: any free port)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="with --http: stop serving after S wall seconds")
    return p


def _load(run: Path, scenario_flag: str | None, dt: float | None,
          journal_loader: JournalLoader | None = None,
          ) -> tuple[RunRecord, Scenario, str, dict[str, Any] | None, Path, Path | None]:
    journal: Path | None = None
    if run.is_dir():
        base = run
        npz = run / RUN_FILE
        tlogs = sorted(run.glob("*.tlog"))
        if journal_loader is not None and (run / JOURNAL_FILE).exists():
            journal = run / JOURNAL_FILE
        if not npz.exists() and not tlogs and journal is None:
            raise UsageError(f"plot: {run}: no {RUN_FILE}, no {JOURNAL_FILE} and no .tlog "
                             "in the directory")
    elif run.is_file() and run.suffix == ".tlog":
        base, npz, tlogs = run.parent, None, [run]
    elif run.is_file() and run.suffix == ".jsonl" and journal_loader is not None:
        base, npz, tlogs, journal = run.parent, None, [], run
    else:
        raise UsageError(f"plot: {run}: not a run directory, a .tlog or a journal file")
    scen_path = Path(scenario_flag) if scenario_flag else base / "scenario.toml"
    if not scen_path.exists():
        raise UsageError(f"plot: {run}: needs --scenario FILE (no {scen_path})")
    scenario = load_scenario(scen_path)
    report = None
    if (base / "report.json").exists():
        try:
            report = json.loads((base / "report.json").read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise UsageError(f"plot: {base / 'report.json'}: not valid JSON: {exc}") from None
    tlog = tlogs[0] if tlogs else None
    if npz is not None and npz.exists():
        return load_record(npz), scenario, str(npz), report, base, tlog
    if journal is not None and journal_loader is not None:  # the clock's record, as flown
        return journal_loader(journal, scenario), scenario, str(journal), report, base, tlog
    return record_from_tlog(tlogs[0], scenario, dt), scenario, str(tlogs[0]), report, base, tlog


def main(argv: Sequence[str], journal_loader: JournalLoader | None = None) -> int:
    """`plot`; `journal_loader` reads a clock's journal (None: journals are not read)."""
    try:
        args = build_parser().parse_args(list(argv))
        if args.dt is not None and not args.dt > 0:
            raise UsageError(f"plot: --dt: must be > 0 (got {args.dt:g})")
        if args.duration is not None and not args.duration > 0:
            raise UsageError(f"plot: --duration: must be > 0 (got {args.duration:g})")
        http = None if args.http is None else parse_http_address("plot: --http", args.http)
        record, scenario, source, report, base, tlog = _load(Path(args.run), args.scenario,
                                                             args.dt, journal_loader)
        # a fence uploaded during the run is drawn with the scenario's zones (issue 29)
        scenario = fenced(scenario, report.get("missions", []) if isinstance(report, dict)
                          else [])
        if args.uav is not None and args.uav not in set(record.ids.tolist()):
            raise UsageError(f"plot: --uav: UAV {args.uav} is not in the run "
                              f"(ids {record.ids.tolist()})")
    except (UsageError, ValueError) as exc:
        print(exc, file=sys.stderr)
        return 2
    except FormationError as exc:  # bad scenario, bad run file, tlog without positions
        print(f"plot: {exc}", file=sys.stderr)
        return 2
    if http is not None:
        return _serve(http, record, scenario, tlog, args.duration)
    out = Path(args.out) if args.out else base
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"plot: --out {out}: cannot be written: {exc.strerror or exc}", file=sys.stderr)
        return 2
    paths = render_figures(record, scenario, out, args.uav)
    summary = write_summary(record, scenario, out, source=source, figures=paths, report=report)
    paths.append(write_mcap(out, record, scenario))  # for Foxglove (docs/GCS.md)
    for p in [*paths, summary]:
        print(p)
    return 0


def _serve(http: tuple[str, int], record: RunRecord, scenario: Scenario, tlog: Path | None,
           duration_s: float | None) -> int:
    plans, heard = tlog_plans(tlog) if tlog is not None else ({}, None)
    frames = record_frames(record, scenario, plans, heard)
    try:
        server = MapServer(*http, scene_of(scenario, mode="replay"), frames=frames)
    except OSError as exc:
        print(f"plot: --http {http[0]}:{http[1]}: cannot serve: {exc.strerror or exc}",
              file=sys.stderr)
        return 1
    print(f"plot: replay of {len(frames)} samples at {server.url} (Ctrl-C stops)", flush=True)
    try:
        threading.Event().wait(duration_s)  # nothing sets it: --duration or Ctrl-C ends it
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
