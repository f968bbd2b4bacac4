"""What `up` makes of a finished run: its report, its run directory, its last lines, its exit.

`finish_run` reads what the children left - the clock's record and summary in lockstep
(trajectories.npz, clock.json, and the safety report the clock computed from its whole
record: the solve timings are in no other file), the ground station's tlog in real time,
each agent's and vehicle's exit line in DIR/logs/ - and hands the run directory's one writer
(wire/rundir.py) a typed result: the record, the safety report and the process facts.

It reads only these attributes of the launcher: `cfg` (UpConfig), `children` (each `.name`
and `.returncode`), `deaths`, `recovered`, `logs`, `stop_signal`, `start_error`,
`timed_out`.
"""

from __future__ import annotations

import contextlib
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from engine.refused import refused_input
from engine.up_plan import (
    UpConfig,
    agent_process_groups,
    layout_facts,
    mesh_security_facts,
    run_identities,
)
from formation_core.errors import PayloadError
from formation_core.metrics import compute_report, report_extras
from formation_core.orders import fenced
from formation_core.record import RunRecord
from formation_core.scenario import Scenario
from wire.rundir import UNSET, RunFacts, RunResult, exit_status, summary_line, write_run
from wire.runfile import load_record

__all__ = ["VEHICLE_COUNTERS", "finish_run", "vehicle_summaries"]

# the counters of each vehicle's exit line that go into report.json's "vehicle_counters"
VEHICLE_COUNTERS = (
    "rx_frames", "bad_crc", "bad_payload", "unknown_msg", "wrong_target", "bad_signature",
    "unsigned", "replay", "cmd_denied", "sp_accepted", "sp_clamped", "sp_bad_value",
    "sp_not_guided", "failsafe",
)
EXIT_LATE = 3  # a real-time run that missed deadlines (without --allow-late)


class _Child(Protocol):
    name: str

    @property
    def returncode(self) -> int | None: ...


class Supervised(Protocol):
    """The launcher, as far as the outcome reads it."""

    cfg: UpConfig
    children: Sequence[_Child]
    deaths: list[dict[str, Any]]
    recovered: list[dict[str, Any]]
    logs: Path
    stop_signal: int | None
    start_error: str | None
    timed_out: bool


@dataclass(frozen=True)
class _Recorded:
    """What the run left to compute its numbers from."""

    record: RunRecord | None
    clock_summary: dict[str, Any] | None  # lockstep: clock.json
    error: str | None  # why there are no safety numbers
    from_journal: bool = False  # lockstep: the clock died for good, its journal has the steps


def finish_run(run: Supervised, wall_s: float) -> int:
    """Write the run directory of a finished `up` run, print its last lines; its exit status
    (128 + N after signal N, 1 on an error, 3 for a late real-time run, else 0 or 4)."""
    c = run.cfg
    lockstep = not c.realtime
    processes = {ch.name: ch.returncode for ch in run.children}
    got = _recorded(run)
    agents = _agent_summaries(run.logs, c.scenario.ids)
    radios = [a["radio"] for a in agents.values() if "radio" in a]
    safety = _safety(c, got.record, radios, lockstep)
    if got.record is not None and c.figures:
        from gcs.figures import render_figures

        try:
            # an uploaded fence is drawn with the scenario's zones
            render_figures(got.record, fenced(c.scenario, safety.get("missions", [])), c.out)
        except Exception as exc:  # figures must never lose the report
            print(f"formation-sitl up: figures failed: {exc}", file=sys.stderr)
    if got.clock_summary is not None:
        _merge_clock_deaths(run.deaths, got.clock_summary.get("deaths", []), _hosts(c))
    late = None if lockstep else _late(run, agents, got.record)
    reached = _reached(c.scenario, got.record) if lockstep else None
    waited = sum(int((a.get("lockstep") or {}).get("manifest_timeouts") or 0)
                 for a in agents.values())
    error = _error(run, got, reached)
    if error is None and waited:
        error = (f"{waited} plan(s) a tick named never came within 30 s (the agents went on "
                 "without them): this run may differ from sim's")
    vehicles = vehicle_summaries(run.logs, c.scenario.ids)
    facts = RunFacts(
        mode="sitl", lockstep=lockstep, speedup=c.speedup, wall_s=round(wall_s, 2),
        processes=processes, layout=layout_facts(c), signing=c.signing_key is not None,
        mesh_security=mesh_security_facts(c),
        deaths=run.deaths,
        recovered=_recovered(run) if lockstep else UNSET,
        incomplete=UNSET if reached is None else True,
        sim_time_reached_s=UNSET if reached is None else reached,
        scenario_duration_s=UNSET if reached is None else c.scenario.duration_s,
        manifest_timeouts=waited or UNSET,
        network={"loss": c.loss, "latency_ms": c.latency_ms, "blackouts": c.blackouts},
        agents=agents,
        # not "vehicles": that is the count of UAVs, a key shared with `sim`'s report
        vehicle_counters=vehicles,
        refused=refused_input(agents, vehicles, agent_process_groups(c)),
        # stopped by Ctrl-C / SIGTERM before the scenario's end: the numbers cover less
        interrupted=run.stop_signal is not None,
        seed=UNSET if "seed" in safety else c.scenario.seed,  # every agent's (up passes none)
        clock=got.clock_summary if lockstep else UNSET,
        realtime_valid=UNSET if lockstep else late is None,
        realtime_late=UNSET if late is None else late,
        error=UNSET if error is None else error)
    # the clock wrote the lockstep record (but from its journal, when it died for good); the
    # real-time one is made here, from the tlog
    report = write_run(c.out, RunResult(
        safety=safety, facts=facts,
        record=got.record if not lockstep or got.from_journal else None,
        scenario_path=c.scenario_path, argv=c.argv, scenario=c.scenario)) or {}
    if "min_separation_m" in report:
        print(summary_line(c.scenario.name, report, c.out))
    _print_end(run, wall_s, late, error)
    if run.stop_signal is not None:
        # as a shell reports a process ended by that signal: 130 after Ctrl-C
        return 128 + int(run.stop_signal)
    if error is not None:
        return 1
    if late is not None and not c.allow_late:
        return EXIT_LATE
    return exit_status(report)


def _recorded(run: Supervised) -> _Recorded:
    """The run's record: the clock's (lockstep; from its journal if it died for good), or
    the ground station's tlog (real time)."""
    c = run.cfg
    if not c.realtime:
        return _clock_record(run)
    tlog = c.out / "run.tlog"
    if not (c.gcs and tlog.exists()):
        return _Recorded(None, None, None)
    from gcs.tlog import record_from_tlog

    try:
        return _Recorded(record_from_tlog(tlog, c.scenario), None, None)
    except PayloadError as exc:  # e.g. no vehicle ever flew: no safety numbers
        return _Recorded(None, None, f"no safety numbers: {exc}")


def _clock_record(run: Supervised) -> _Recorded:
    from clock.journal import JOURNAL_NAME, JournalError, record_from_journal

    c = run.cfg
    clock_summary = _read_json(c.out / "clock.json")
    with contextlib.suppress(PayloadError):
        return _Recorded(load_record(c.out / "trajectories.npz"), clock_summary, None)
    with contextlib.suppress(JournalError):  # every step the clock journaled
        record = record_from_journal(c.out / JOURNAL_NAME, c.scenario)
        if len(record.t_s):
            return _Recorded(record, clock_summary, None, from_journal=True)
    logs = sorted(run.logs.glob("clock*.log"), key=lambda p: p.stat().st_mtime)
    log = logs[-1] if logs else run.logs / "clock.log"  # the newest clock's says why
    return _Recorded(None, clock_summary, (
        "no safety numbers: the clock recorded no run"
        + (f" (see {log})" if log.exists() else
           " (it never started)" if run.stop_signal is None else
           ": interrupted before it started")))


def _safety(c: Any, record: RunRecord | None, radios: list[dict[str, int]],
            lockstep: bool) -> dict[str, Any]:
    """The safety report ({} without a record), with the agents' radio counters."""
    if record is None:
        return {}
    sc: Scenario = c.scenario
    if not lockstep:
        return compute_report(record, sc, sc.dmpc.optimizer,
                              extra=report_extras(record, sc.seed, radios))
    # the clock's, computed from its whole record (the solve timings included: they are
    # in no other file); recomputed without them if it is missing
    safety = _read_json(c.out / "report.json") or compute_report(
        record, sc, sc.dmpc.optimizer, extra=report_extras(record, sc.seed, []))
    safety["radio"] = report_extras(record, sc.seed, radios)["radio"]
    return safety


def _late(run: Supervised, agents: dict[str, Any], record: RunRecord | None,
          ) -> dict[str, Any] | None:
    """Real time: how late the run was (None: on time), see _lateness."""
    c = run.cfg
    killed = {int(d["uav"]) for d in run.deaths if d.get("killed_by") and "uav" in d}
    late = _lateness(agents, c.scenario, c.pace, killed)
    covered = float(record.t_s[-1]) if record is not None and len(record.t_s) else 0.0
    if record is not None and covered < c.scenario.duration_s - 2 * c.scenario.dt_s:
        # the ground station's record ends early (it lost packets): not a whole run
        late = late or {"deadline_misses": 0, "late_s_max": 0.0,
                        "agents_without_summary": [], "speedup_that_held": None}
        late["record_covers_s"] = covered
    return late


def _reached(sc: Scenario, record: RunRecord | None) -> float | None:
    """Lockstep: the simulated time a run that ended early reached (None: it did not)."""
    if record is None or len(record.t_s) > sc.steps:
        return None
    return float(record.t_s[-1]) if len(record.t_s) else 0.0


def _recovered(run: Supervised) -> list[dict[str, Any]]:
    """report.json's "recovered", a ground station's restart with the gap in its tlog."""
    entries = [dict(e) for e in run.recovered]
    tlog = run.cfg.out / "run.tlog"
    for e in entries:
        if e["process"] == "gcs" and isinstance(e.get("tlog_offset"), int) and tlog.exists():
            from gcs.tlog import tlog_gap

            e["gap_sim_s"] = tlog_gap(tlog, e["tlog_offset"])
    return entries


def _error(run: Supervised, got: _Recorded, reached: float | None = None) -> str | None:
    """What went wrong, the first cause first; None for a run that went as asked."""
    c = run.cfg
    lockstep = not c.realtime
    error = got.error
    if run.start_error is not None:
        error = run.start_error  # the cause, over what it left out of the record
    tlog = c.out / "run.tlog"
    if error is None and not lockstep and c.gcs and not tlog.exists():
        error = (f"no safety numbers: the ground station recorded no {tlog} "
                 f"(see {run.logs / 'gcs.log'})")
    crashed = [d["process"] for d in run.deaths if "killed_by" not in d]
    if error is None and crashed:
        error = (f"{len(crashed)} process death(s): {', '.join(crashed)} "
                 f"(logs in {run.logs})")
    if error is None and run.timed_out:
        error = ("timeout: the run made no progress" if lockstep else
                 "timeout: a vehicle still ran 60 s of wall time after the scenario's end")
    summary = got.clock_summary
    if error is None and summary is not None and "error" in summary:
        error = f"clock: {summary['error']}"
    if error is None and reached is not None and run.stop_signal is None:
        error = (f"incomplete: the run ended at {reached:g} of {c.scenario.duration_s:g} "
                 "simulated s" + (" (the clock died; its journal holds the steps flown)"
                                  if got.from_journal else ""))
    return error


def _print_end(run: Supervised, wall_s: float, late: dict[str, Any] | None,
               error: str | None) -> None:
    """The run's last lines: where its report is, why a real-time run is invalid, the error."""
    c = run.cfg
    print(f"formation-sitl up: {c.scenario.name} done in {wall_s:.1f} s wall "
          f"({'lockstep' if not c.realtime else f'real time x{c.pace:g}'}); report "
          f"{c.out / 'report.json'}"
          + (f"; {len(run.deaths)} process death(s)" if run.deaths else ""))
    if c.http is not None and (c.out / "run.tlog").exists():
        print(f"formation-sitl up: replay it on the map: formation-sitl plot {c.out} "
              f"--http {c.http[0]}:{c.http[1] or 8765}")
    if late is not None and error is None:
        why = []
        if late["deadline_misses"]:
            why.append(f"{late['deadline_misses']} missed deadline(s), lateness up to "
                       f"{late['late_s_max']:.2f} simulated s of the {c.scenario.dt_s:g} s "
                       f"period")
        if late.get("speedup_that_held"):
            why.append(f"this host holds about {late['speedup_that_held']:g}x (the period "
                       "over the agents' p95 control-step wall time)")
        if late["agents_without_summary"]:
            why.append(f"no exit summary from agent(s) {late['agents_without_summary']}")
        if "record_covers_s" in late:
            why.append(f"the ground station's record covers only "
                       f"{late['record_covers_s']:.0f} of {c.scenario.duration_s:g} s")
        print(f"formation-sitl up: REAL-TIME RUN INVALID: {'; '.join(why)} (lockstep, the "
              "default, is never late)", file=sys.stderr)
    if error is not None:
        print(f"formation-sitl up: {error}", file=sys.stderr)


def _read_json(path: Path) -> dict[str, Any] | None:
    with contextlib.suppress(OSError, json.JSONDecodeError):
        value = json.loads(path.read_text(encoding="utf-8"))
        return value if isinstance(value, dict) else None
    return None


def _hosts(c: UpConfig) -> dict[tuple[str, int], str]:
    """(kind, uav) -> the name of the process that hosts it."""
    return {(i.role, uav): i.name for i in run_identities(c) for uav in i.uav_ids}


def _merge_clock_deaths(deaths: list[dict[str, Any]], seen: list[dict[str, Any]],
                        hosts: dict[tuple[str, int], str] | None = None) -> None:
    """The clock's view of each death (step, simulated time, how it was seen) joins up's
    (return code, or the fault asked for). One up never saw end is a fault of its own: a
    hang the clock gave up on ("hang"), a token gone while its process ran ("lease")."""
    by_name = {d["process"]: d for d in deaths}
    lost_vehicles = {d.get("uav") for d in seen if str(d.get("process")).startswith("vehicle")}
    for d in seen:
        uav, reason = d.get("uav"), d.get("reason")
        kind = "vehicle" if str(d.get("process")).startswith("vehicle") else "agent"
        if kind == "agent" and uav in lost_vehicles:
            continue  # its vehicle's death took it (clock.core: a vehicle takes its agent)
        name = (hosts or {}).get((kind, uav), d.get("process"))  # type: ignore[arg-type]
        mine = by_name.get(name)
        if mine is not None:
            mine.setdefault("at_sim_s", d.get("at_sim_s"))
            stopped = mine.get("signal") == "SIGSTOP"
            mine.setdefault("seen_by_clock",
                            "lease" if stopped and reason == "liveliness" else reason)
            continue
        if reason == "agent_crash":  # asked for by the scenario: not a crash
            entry = {"killed_by": "scenario agent_crash", "seen_by_clock": "agent_crash"}
        elif reason == "hang" or kind == "vehicle":
            entry = {"seen_by_clock": reason}
        elif reason == "liveliness":  # up saw no exit: alive, silent, its lease ran out
            entry = {"seen_by_clock": "lease"}
        else:
            continue
        deaths.append({"process": name, "uav": uav, "at_sim_s": d.get("at_sim_s"), **entry})
        by_name[name] = deaths[-1]


def _lateness(agents: dict[str, Any], scenario: Scenario, pace: float,
              killed: set[int]) -> dict[str, Any] | None:
    """None when every agent met every deadline (a killed one: until it was killed); else
    the worst lateness seen."""
    misses = sum(int(a.get("deadline_misses") or 0) for a in agents.values())
    missing = [i for i in scenario.ids if str(i) not in agents and i not in killed]
    if not misses and not missing:
        return None
    late_max = max((float(a.get("late_s_max") or 0.0) for a in agents.values()), default=0.0)
    # what this host sustains: one period of simulated time over the slowest agent's p95
    # control-step wall time (contention included); a rough guide, bench_sitl measures it
    step_ms = max((float(a.get("solve_ms_p95") or 0.0) for a in agents.values()), default=0.0)
    held = round(1000.0 * scenario.dt_s / step_ms, 1) if step_ms > 0 else None
    return {"deadline_misses": misses, "late_s_max": late_max,
            "agents_without_summary": missing, "speedup_that_held": held}


def _exit_line(path: Path, marker: str) -> dict[str, Any] | None:
    """The last JSON line of a child's log holding `marker` (its exit summary), or None."""
    with contextlib.suppress(OSError):
        for line in reversed(path.read_text(encoding="utf-8", errors="replace").splitlines()):
            if line.startswith("{") and marker in line:
                with contextlib.suppress(json.JSONDecodeError):
                    value = json.loads(line)
                    return value if isinstance(value, dict) else None
                return None
    return None


def _agent_summaries(logs: Path, ids: Sequence[int]) -> dict[str, Any]:
    """The JSON summary line each agent prints at exit (steps, deadline misses, counters)."""
    out: dict[str, Any] = {}
    for vid in ids:
        line = _exit_line(logs / f"agent{vid}.log", '{"agent": ')  # not the ready line
        if line is not None:
            out[str(vid)] = line
    for path in sorted(logs.glob("agents*-*.log")):  # processes hosting several agents
        with contextlib.suppress(OSError):
            for text in path.read_text(encoding="utf-8", errors="replace").splitlines():
                if text.startswith('{"agent": '):
                    with contextlib.suppress(json.JSONDecodeError):
                        value = json.loads(text)
                        if isinstance(value, dict) and value.get("agent") in ids:
                            out[str(value["agent"])] = value
    return out


def vehicle_summaries(logs: Path, ids: Sequence[int]) -> dict[str, dict[str, Any]]:
    """Each vehicle's counters from the JSON line its process prints at exit
    (DIR/logs/vehicleI.log, or vehiclesI-J.log for a process hosting several).

    {"I": {"mode": ..., "failsafe": n, "sp_clamped": n, ...}}; a vehicle whose log or exit
    line is missing or unreadable is left out.
    """
    hosts = {logs / f"vehicle{vid}.log": (vid, vid) for vid in ids}
    for path in logs.glob("vehicles*-*.log"):
        first, _, last = path.stem.removeprefix("vehicles").partition("-")
        if first.isdigit() and last.isdigit():
            hosts[path] = (int(first), int(last))
    lines: dict[str, Any] = {}  # each log speaks only for the vehicles its process hosted
    for path, (first, last) in hosts.items():
        line = _exit_line(path, '"vehicle_exit"')
        with contextlib.suppress(AttributeError, TypeError):
            lines.update((k, v) for k, v in line["vehicles"].items()  # type: ignore[index]
                         if k.isdigit() and first <= int(k) <= last)
    out: dict[str, dict[str, Any]] = {}
    for vid in ids:
        key = str(vid)
        try:
            entry = lines[key]
            counters = entry["counters"]
        except (KeyError, TypeError):
            continue
        if not isinstance(counters, dict):
            continue
        summary: dict[str, Any] = {}
        if isinstance(entry.get("mode"), str):
            summary["mode"] = entry["mode"]
        for name in VEHICLE_COUNTERS:
            n = counters.get(name)
            if isinstance(n, int) and not isinstance(n, bool):
                summary[name] = n
        out[key] = summary
    return out
