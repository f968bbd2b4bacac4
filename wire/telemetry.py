"""What an agent tells the ground station over MAVLink, and how the station reads it back.

The agent (compid 191) sends, once per control step, NAMED_VALUE_INT `INT_NAMES` and
NAMED_VALUE_FLOAT `FLOAT_NAMES`, DEBUG_FLOAT_ARRAY `PLAN_ARRAY` (its published plan) and
`HEARD_ARRAY` (whose plans it holds), and a STATUSTEXT per FSM transition in the form of
:func:`format_fsm_text`, which :func:`parse_fsm_text` reads (docs/WIRE.md).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from formation_core.limits import MAX_UAV_ID

__all__ = ["ARRAY_FLOATS", "FLOAT_NAMES", "HEARD_ARRAY", "INT_NAMES", "PLAN_ARRAY",
           "ArrayAssembler", "array_chunks", "format_fsm_text", "heard_ids", "named_value",
           "parse_fsm_text", "plan_points", "text_of"]

# NAMED_VALUE_INT: FSM state 1..5, membership epoch, jammer role bits (k-th radar, EWRs
# first), every radar's jammer id (8 bits each), slot index (-1: none), members, deadline
# misses
INT_NAMES = ("FSM", "EPOCH", "ROLE", "JAMMERS", "SLOT", "MEMBERS", "DLMISS")
# NAMED_VALUE_FLOAT: solve time (ms), own cost, violation (m), speed command (m/s), heading
# command (deg), desired north/east (m), reference (virtual leader) north/east (m)
FLOAT_NAMES = ("SOLVE_MS", "COST", "VIOL", "VCMD", "HDGCMD", "DES_N", "DES_E", "REF_N", "REF_E",
               "FCOST")

# DEBUG_FLOAT_ARRAY (id 350) names: the agent's own plan as (north_m, east_m) pairs, its
# step 0 first (N + 1 points); the ids of the UAVs whose plans it holds this step
PLAN_ARRAY = "PLAN"
HEARD_ARRAY = "HEARD"
ARRAY_FLOATS = 58  # DEBUG_FLOAT_ARRAY.data
MAX_CHUNKS = 8  # array_id = 8 * (values in the whole array) + chunk index
MAX_ARRAY_VALUES = 2 * 61  # a 60-step horizon's plan; >= 254 ids is not needed (MAX_UAV_ID)

_FSM_TEXT = re.compile(
    r"^FSM S([1-5])>S([1-5]) I([1-9]) t=([-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?)\s*$"
)


def format_fsm_text(from_state: int, to_state: int, event: int, t_s: float) -> str:
    """The STATUSTEXT an agent sends on a transition: ``"FSM S2>S3 I2 t=12.0"``."""
    return f"FSM S{from_state}>S{to_state} I{event} t={t_s:.1f}"


def parse_fsm_text(text: str) -> tuple[int, int, int, float] | None:
    """``"FSM S2>S3 I2 t=12.0"`` -> (2, 3, 2, 12.0); anything else -> None."""
    m = _FSM_TEXT.match(text.strip())
    if m is None:
        return None
    return int(m.group(1)), int(m.group(2)), int(m.group(3)), float(m.group(4))


def text_of(value: Any) -> str:
    """A MAVLink char[] field as str (pymavlink gives str or bytes depending on version)."""
    if isinstance(value, bytes | bytearray):
        value = bytes(value).decode("utf-8", errors="replace")
    return str(value).split("\x00", 1)[0]


def named_value(msg: Any) -> tuple[str, int | float]:
    """A NAMED_VALUE_INT / NAMED_VALUE_FLOAT as (name, value): int for the one, float for the
    other - the one reading of the agent's named values (its names: `INT_NAMES`,
    `FLOAT_NAMES`)."""
    name = text_of(msg.name)
    return (name, int(msg.value)) if msg.get_type() == "NAMED_VALUE_INT" else (
        name, float(msg.value))


def array_chunks(values: Sequence[float]) -> list[tuple[int, list[float]]]:
    """One array as DEBUG_FLOAT_ARRAY payloads: [(array_id, data)], data NaN-padded to
    `ARRAY_FLOATS`; array_id = 8 * len(values) + chunk index, so a reader knows when it has
    the whole array. Raises ValueError past `MAX_CHUNKS` chunks."""
    n = len(values)
    chunks = max(1, math.ceil(n / ARRAY_FLOATS))
    if chunks > MAX_CHUNKS or 8 * n + chunks > 0xFFFF:
        raise ValueError(f"array of {n} values: more than {MAX_CHUNKS} DEBUG_FLOAT_ARRAYs")
    out = []
    for c in range(chunks):
        part = [float(v) for v in values[c * ARRAY_FLOATS:(c + 1) * ARRAY_FLOATS]]
        out.append((8 * n + c, part + [math.nan] * (ARRAY_FLOATS - len(part))))
    return out


@dataclass
class ArrayAssembler:
    """DEBUG_FLOAT_ARRAY chunks in, whole arrays out: one sender's arrays of one name.

    Chunks of one array share `time_usec`; an array is complete when all its chunks of that
    time are in. A malformed array_id or a chunk of another time starts over (counted)."""

    parts: dict[int, list[float]] = field(default_factory=dict)
    time_usec: int | None = None
    dropped: int = 0

    def add(self, time_usec: int, array_id: int, data: Sequence[float]) -> list[float] | None:
        n, c = divmod(int(array_id), 8)
        chunks = max(1, math.ceil(n / ARRAY_FLOATS))
        if c >= chunks or len(data) < ARRAY_FLOATS:
            self.dropped += 1
            return None
        if time_usec != self.time_usec:
            if self.parts:
                self.dropped += 1
            self.parts, self.time_usec = {}, time_usec
        self.parts[c] = list(data[:ARRAY_FLOATS])
        if len(self.parts) < chunks:
            return None
        flat = [v for k in range(chunks) for v in self.parts[k]][:n]
        self.parts = {}
        return flat


def plan_points(flat: Sequence[float]) -> list[tuple[float, float]]:
    """A whole `PLAN_ARRAY` as (north_m, east_m) points, step 0 first."""
    return [(flat[k], flat[k + 1]) for k in range(0, len(flat) - 1, 2)
            if math.isfinite(flat[k]) and math.isfinite(flat[k + 1])]


def heard_ids(flat: Sequence[float]) -> list[int]:
    """A whole `HEARD_ARRAY` as sorted UAV ids (anything not an id 1..MAX_UAV_ID dropped)."""
    return sorted({int(v) for v in flat if math.isfinite(v) and 1 <= v <= MAX_UAV_ID})
