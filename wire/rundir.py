"""The run directory (`sim --out`, `up --out`, `clock --out`): its one writer.

Every producer hands :func:`write_run` a :class:`RunResult` - the run record, the safety
report computed from it (`formation_core.metrics.compute_report` with what the producer adds
to it: seed, radio counters, deaths), and the process facts (:class:`RunFacts`) - and this
module alone writes the files from it:

| file | what | written by |
|---|---|---|
| ``report.json`` | the safety report, then the process facts (docs/SITL.md) | sim, clock, up |
| ``trajectories.npz`` | the record, solve timings left out (wire/runfile.py) | sim, clock, up |
| ``scenario.toml`` | a copy of the scenario file | sim, clock, up |
| ``provenance.json`` | what made the run (:func:`provenance`) | sim, up (and mc's directory) |
| ``clock.json`` | the lockstep clock's summary | clock |
| ``run.mcap`` | the record as Foxglove topics (wire/runmcap.py) | sim, clock, up, plot |

(`up` in lockstep leaves trajectories.npz to its clock; in real time it writes the record
it made from the ground station's tlog.)
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import platform
import shutil
import subprocess
import sys
from dataclasses import dataclass, field, fields
from importlib import metadata
from pathlib import Path
from typing import Any

from formation_core.metrics import json_ready
from formation_core.record import RunRecord
from formation_core.scenario import Scenario
from wire.runfile import save_record

__all__ = ["EXIT_SAFETY", "MCAP_FILE", "RUN_FACT_KEYS", "SAFETY_KEYS", "UNSET", "RunFacts",
           "RunResult", "exit_status", "provenance", "summary_line", "write_mcap",
           "write_provenance", "write_run"]
MCAP_FILE = "run.mcap"

# the report's safety counts: any of them non-zero makes `sim`, `up` and `mc` exit 4
SAFETY_KEYS = ("separation_violations", "nfz_incursions", "radar_detections",
               "comm_violations", "disconnected_steps")
EXIT_SAFETY = 4


def exit_status(report: dict) -> int:
    """0 for a clean run, 4 when any safety count is non-zero (INTERFACES: exit statuses)."""
    return EXIT_SAFETY if any(report.get(k) for k in SAFETY_KEYS) else 0


def summary_line(name: str, r: dict, out: Path) -> str:
    """The one-line safety summary `sim` and `up` end with."""
    flag = "" if not exit_status(r) else "  [SAFETY VIOLATIONS]"
    flown = (f"INCOMPLETE: {r['sim_time_reached_s']:.0f} of {r['scenario_duration_s']:.0f} s "
             "flown, the counts cover those" if r.get("incomplete")
             else f"{r['duration_s']:.0f} s")
    return (f"{name}: {r['vehicles']} UAVs, {flown}, {r['optimizer']}; "
            f"min separation {r['min_separation_m']:.0f} m, separation violations "
            f"{r['separation_violations']}, NFZ {r['nfz_incursions']}, radar "
            f"{r['radar_detections']}, comm {r['comm_violations']}, disconnected "
            f"{r['disconnected_steps']}; solve p50 {r['solve_ms']['p50']:.1f} ms"
            + (f"; wall {r['wall_s']:.1f} s" if "wall_s" in r else "")
            + _refused_note(r.get("refused"))
            + (f"; RECOVERED {len(r['recovered'])} restart(s) "
               f"({', '.join(sorted({e['process'] for e in r['recovered']}))})"
               if r.get("recovered") else "")
            + ("; INSECURE MESH (plain TCP, no access control)"
               if (r.get("mesh_security") or {}).get("mode") == "insecure" else "")
            + f" -> {out}/report.json{flag}")


def _refused_note(refused: dict | None) -> str:
    """`up`'s note of refused input, e.g. "; REFUSED 12 (MAVLink: unsigned 12)"."""
    if not refused or not refused.get("total"):
        return ""
    parts = [f"{label}: " + ", ".join(f"{k} {n}" for k, n in refused[key].items())
             for key, label in (("mesh", "mesh"), ("mavlink", "MAVLink")) if refused.get(key)]
    return f"; REFUSED {refused['total']} ({'; '.join(parts)})"


class _Unset:
    """A fact a producer does not report (the key is left out; None is a value)."""

    def __repr__(self) -> str:
        return "UNSET"


UNSET: Any = _Unset()

# report.json keys that say how a run ran (host, processes, wall time, the flags that change
# no number), not what it computed: a lockstep `up` and `sim` of one scenario differ in these
# alone, and are compared in every other key, bit for bit
RUN_FACT_KEYS = frozenset({
    "wall_s", "solve_ms", "processes", "agents", "vehicle_counters", "clock", "deaths",
    "mode", "lockstep", "speedup", "network", "interrupted", "layout", "signing",
    "mesh_security", "refused", "recovered"})


@dataclass(frozen=True)
class RunFacts:
    """What the processes of a run add to report.json after the safety numbers, in this
    order; a fact left UNSET is not in the report. A key the safety report already has keeps
    its place there and takes the fact's value (lockstep `up`: the clock's "deaths")."""

    mode: str = UNSET  # "sitl" (up)
    lockstep: bool = UNSET
    speedup: float | None = UNSET
    wall_s: float = UNSET
    processes: dict[str, int | None] = UNSET  # each child's return code
    layout: dict[str, Any] = UNSET  # up: how many agents/vehicles share a process, and why
    signing: bool = UNSET  # up: MAVLink 2 signing on every vehicle link (--signing-key)
    mesh_security: dict[str, Any] = UNSET  # up: mutual TLS and access control, or insecure
    deaths: list[dict[str, Any]] = UNSET
    # up: each restart of a child that holds no flight state, and what it cost
    recovered: list[dict[str, Any]] = UNSET
    # an early end: the run's numbers cover the simulated time reached only (not in
    # RUN_FACT_KEYS: a complete run has neither key, as `sim`)
    incomplete: bool = UNSET
    sim_time_reached_s: float = UNSET
    scenario_duration_s: float = UNSET
    # lockstep up: plans a tick named that never came (an agent went on without them after
    # 30 s): the run may differ from `sim`'s; only when there were any
    manifest_timeouts: int = UNSET
    network: dict[str, Any] = UNSET  # up's network flags, as given
    agents: dict[str, Any] = UNSET  # each agent's exit summary line
    vehicle_counters: dict[str, dict[str, Any]] = UNSET
    refused: dict[str, Any] = UNSET  # up: bad or forged input refused (engine/refused.py)
    interrupted: bool = UNSET
    seed: int = UNSET
    clock: dict[str, Any] | None = UNSET  # lockstep: the clock's summary (clock.json)
    realtime_valid: bool = UNSET
    realtime_late: dict[str, Any] = UNSET
    error: str = UNSET

    def items(self) -> list[tuple[str, Any]]:
        """The reported facts, in report order."""
        return [(f.name, getattr(self, f.name)) for f in fields(self)
                if getattr(self, f.name) is not UNSET]


@dataclass(frozen=True)
class RunResult:
    """A run's outcome, for :func:`write_run`."""

    # the safety report (compute_report's keys and the producer's additions); None: there is
    # no report (a clock that recorded nothing)
    safety: dict[str, Any] | None
    facts: RunFacts = field(default_factory=RunFacts)
    # written as trajectories.npz (its solve timings left out: they live in report.json
    # only, so that the file is the same for the same run); None: not written here
    record: RunRecord | None = None
    scenario_path: Path | None = None  # copied as scenario.toml
    argv: list[str] | None = None  # the command line for provenance.json; None: not written
    clock_summary: dict[str, Any] | None = None  # written as clock.json
    # with `record`: run.mcap is written from them (None: not written)
    scenario: Scenario | None = None

    def report(self) -> dict[str, Any]:
        """report.json's content: the safety report, then the facts."""
        report = dict(self.safety or {})
        report.update(self.facts.items())
        return report


def write_run(out: Path, result: RunResult) -> dict[str, Any] | None:
    """Write `result`'s files into `out` (made if missing); the report written, or None.

    The copy of the scenario and the provenance come after the results and never lose them:
    an OSError there is ignored (as is a scenario that is already `out`/scenario.toml)."""
    out.mkdir(parents=True, exist_ok=True)
    if result.record is not None:
        save_record(dataclasses.replace(result.record, solve_ms=[], step_solve_ms=None),
                    out / "trajectories.npz")
    report = None
    if result.safety is not None:
        report = result.report()
        (out / "report.json").write_text(
            json.dumps(json_ready(report), indent=2, default=str, allow_nan=False) + "\n")
    if result.record is not None and result.scenario is not None:
        write_mcap(out, result.record, result.scenario)
    with contextlib.suppress(OSError):
        if result.scenario_path is not None and \
                result.scenario_path.resolve() != (out / "scenario.toml").resolve():
            shutil.copyfile(result.scenario_path, out / "scenario.toml")
            for name in _companions(result.scenario_path):  # so that the copy loads
                (out / name).parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(result.scenario_path.parent / name, out / name)
    if result.clock_summary is not None:
        (out / "clock.json").write_text(json.dumps(result.clock_summary, indent=2) + "\n")
    if result.argv is not None:
        with contextlib.suppress(OSError):
            write_provenance(out, result.argv)
    return report


def write_mcap(out: Path, record: RunRecord, scenario: Scenario) -> Path:
    """`out`/run.mcap from the record (what `plot` writes too)."""
    from wire.runmcap import write_mcap as write_record_mcap  # foxglove-sdk: only when needed

    out.mkdir(parents=True, exist_ok=True)
    return write_record_mcap(out / MCAP_FILE, record, scenario)


def _companions(scenario_path: Path) -> list[str]:
    """The files a scenario names by a path relative to itself (`[reference] plan`), that a
    copy of it beside them needs; none that would land outside the run directory."""
    import tomllib

    try:
        plan = tomllib.loads(scenario_path.read_text(encoding="utf-8")) \
            .get("reference", {}).get("plan")
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, AttributeError):
        return []
    if not isinstance(plan, str) or Path(plan).is_absolute() or ".." in Path(plan).parts:
        return []
    return [plan] if (scenario_path.parent / plan).is_file() else []


def provenance(argv: list[str]) -> dict:
    """What made a run: the command line, the project's version (and git revision from a
    checkout), Python and the versions of the libraries that decide its numbers."""
    def version(dist: str) -> str | None:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return None

    root = Path(__file__).resolve().parents[1]
    rev = None
    if (root / ".git").exists():
        with contextlib.suppress(OSError, subprocess.SubprocessError):
            out = subprocess.run(["git", "-C", str(root), "describe", "--always", "--dirty"],
                                 capture_output=True, text=True, timeout=5)
            rev = out.stdout.strip() or None
    return {"argv": ["formation-sitl", *argv], "formation_sitl": version("formation-sitl"),
            "git": rev, "python": platform.python_version(), "machine": platform.machine(),
            "numpy": version("numpy"), "numba": version("numba"),
            "pymavlink": version("pymavlink"), "eclipse_zenoh": version("eclipse-zenoh"),
            "executable": sys.executable}


def write_provenance(out: Path, argv: list[str]) -> None:
    """provenance.json in `out` (`argv`: the command line after `formation-sitl`)."""
    (out / "provenance.json").write_text(json.dumps(provenance(argv), indent=2) + "\n")
