"""The clock's journal: its record, step by step, so that a clock death loses no step flown.

One JSON object a line (DIR/journal.jsonl), appended and flushed as things happen:

- the header, first: ``{"journal": 1, "scenario": NAME, "sha256": ..., "steps": N, "dt_s": ...}``
  (the scenario file's hash: a journal resumes only the run it belongs to);
- ``{"k": K, "vehicles": [VehicleStep...], "agents": [AgentStep...]}`` for each completed
  step, the messages wire/lockstep.py defines, as the clock kept them;
- ``{"death": {"uav", "kind", "k", "t_s", "reason"}}`` for each death, as it is seen;
- ``{"resume": K, "restart": N}`` where restart N of the clock took over at step K.

Replaying it into a fresh :class:`clock.core.LockstepClock` gives the clock the state it had:
its record, its deaths, the tick it was at (:func:`resume`). A last line cut short (the clock
died while writing it) is ignored; anything else unreadable is a :class:`JournalError`.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from clock.core import Death, LockstepClock
from formation_core.errors import FormationError
from formation_core.record import RunRecord
from formation_core.scenario import Scenario
from wire.lockstep import (
    AgentStep,
    LockstepPayloadError,
    VehicleStep,
    decode_agent_step,
    decode_vehicle_step,
    encode,
)

__all__ = ["JOURNAL_NAME", "VERSION", "JournalError", "JournalWriter", "Replayed",
           "read_journal", "record_from_journal", "resume", "scenario_hash"]

VERSION = 1
JOURNAL_NAME = "journal.jsonl"


class JournalError(FormationError):
    """A journal that cannot be resumed: not one, another run's, or damaged inside."""


def scenario_hash(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


class JournalWriter:
    """Appends to a journal (a new one gets its header); every line flushed at once, so
    that what a SIGKILL leaves is every line but, at worst, the one being written."""

    def __init__(self, path: Path, scenario: Scenario, scenario_sha256: str) -> None:
        self.path = Path(path)
        fresh = not self.path.exists() or self.path.stat().st_size == 0
        if not fresh:
            _drop_cut_line(self.path)  # what a writer killed mid-line left: read_journal skips it
        self._file: IO[str] | None = self.path.open("a", encoding="utf-8")
        if fresh:
            self._line({"journal": VERSION, "scenario": scenario.name,
                        "sha256": scenario_sha256, "steps": scenario.steps,
                        "dt_s": scenario.dt_s})

    def _line(self, obj: dict[str, Any]) -> None:
        if self._file is None:
            return
        self._file.write(json.dumps(obj, separators=(",", ":")) + "\n")
        self._file.flush()

    def step(self, k: int, vehicles: list[VehicleStep], agents: list[AgentStep]) -> None:
        if self._file is None:
            return
        # the messages as they came (their floats round-trip exactly)
        body = (f'{{"k":{k},"vehicles":[' + ",".join(encode(v).decode() for v in vehicles)
                + '],"agents":[' + ",".join(encode(a).decode() for a in agents) + "]}\n")
        self._file.write(body)
        self._file.flush()

    def death(self, d: Death) -> None:
        self._line({"death": {"uav": d.uav, "kind": d.kind, "k": d.k, "t_s": d.t_s,
                              "reason": d.reason}})

    def resumed(self, k: int, restart: int) -> None:
        self._line({"resume": k, "restart": restart})

    def close(self) -> None:
        f, self._file = self._file, None
        if f is not None:
            f.close()


def _drop_cut_line(path: Path) -> None:
    """Truncate `path` after its last whole line."""
    with path.open("r+b") as f:
        data = f.read()
        if data and not data.endswith(b"\n"):
            f.truncate(data.rfind(b"\n") + 1)


@dataclass(frozen=True)
class Replayed:
    """What a journal held: the lines in order (steps, deaths, resumes) and the restarts."""

    header: dict[str, Any]
    lines: list[dict[str, Any]]
    restarts: int

    @property
    def steps(self) -> int:
        return sum("k" in line for line in self.lines)


def read_journal(path: Path, scenario: Scenario | None = None,
                 scenario_sha256: str | None = None) -> Replayed:
    """The journal at `path`, checked against the run it should belong to (if given)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise JournalError(f"journal {path}: cannot read it ({exc})") from None
    raw = text.split("\n")
    lines: list[dict[str, Any]] = []
    for n, line in enumerate(raw, 1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError:
            if n == len(raw) and not text.endswith("\n"):
                break  # the line being written when the clock died
            raise JournalError(f"journal {path}: line {n} is not JSON") from None
        if not isinstance(obj, dict):
            raise JournalError(f"journal {path}: line {n} is not an object")
        lines.append(obj)
    if not lines or lines[0].get("journal") != VERSION:
        raise JournalError(f"journal {path}: no version-{VERSION} journal header")
    header, body = lines[0], lines[1:]
    if scenario is not None and (header.get("scenario") != scenario.name
                                 or header.get("steps") != scenario.steps):
        raise JournalError(f"journal {path}: of scenario {header.get('scenario')!r} "
                           f"({header.get('steps')} steps), not {scenario.name!r} "
                           f"({scenario.steps} steps)")
    if scenario_sha256 is not None and header.get("sha256") != scenario_sha256:
        raise JournalError(f"journal {path}: written for another version of the scenario "
                           "file (sha256 differs)")
    return Replayed(header, body, sum("resume" in line for line in body))


def _json_bytes(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode()


def resume(clock: LockstepClock, journal: Replayed) -> LockstepClock:
    """Replay `journal` into a fresh `clock` (at step 0): after it, the clock is at the step
    the journal's clock was in, with its record and its deaths."""
    if clock.k != 0 or len(clock.record):
        raise ValueError("resume: the clock must be fresh")
    # a step's deaths are applied after its messages: the row holds what the clock kept,
    # a message that came before the death too (one after it was refused, so is not there)
    deaths: list[dict[str, Any]] = []
    for n, line in enumerate(journal.lines, 2):
        try:
            if "k" in line:
                if line["k"] != clock.k:
                    raise JournalError(f"journal: line {n} is step {line['k']}, "
                                       f"expected {clock.k}")
                for v in line["vehicles"]:
                    clock.on_vehicle(decode_vehicle_step(_json_bytes(v)))
                for a in line["agents"]:
                    clock.on_agent(decode_agent_step(_json_bytes(a)))
                _apply_deaths(clock, deaths)
                clock.advance()
            elif "death" in line:
                deaths.append(line["death"])
        except (KeyError, TypeError, ValueError, LockstepPayloadError) as exc:
            if isinstance(exc, JournalError):
                raise
            raise JournalError(f"journal: line {n}: {exc}") from None
    try:
        _apply_deaths(clock, deaths)  # those of the step in flight
    except (KeyError, TypeError, ValueError) as exc:
        raise JournalError(f"journal: a death: {exc}") from None
    return clock


def _apply_deaths(clock: LockstepClock, deaths: list[dict[str, Any]]) -> None:
    for d in deaths:
        if d["reason"] != "agent_crash":  # the clock enacts those by itself
            clock.mark_dead(int(d["uav"]), str(d["kind"]), str(d["reason"]))
    deaths.clear()


def record_from_journal(path: Path, scenario: Scenario) -> RunRecord:
    """The run record of the steps a journal holds (what a clock that died had flown)."""
    return resume(LockstepClock(scenario), read_journal(path, scenario)).record.build()
