"""What an agent tells the ground station over MAVLink, and how the station reads it back.

The agent (compid 191) sends, once per control step, NAMED_VALUE_INT `INT_NAMES` and
NAMED_VALUE_FLOAT `FLOAT_NAMES`, and a STATUSTEXT per FSM transition in the form of
:func:`format_fsm_text`, which :func:`parse_fsm_text` reads (docs/WIRE.md).
"""

from __future__ import annotations

import re
from typing import Any

__all__ = ["FLOAT_NAMES", "INT_NAMES", "MAX_ID", "format_fsm_text", "named_value",
           "parse_fsm_text", "text_of"]

MAX_ID = 254  # MAVLink system ids 1..254: the ids a UAV may have

# NAMED_VALUE_INT: FSM state 1..5, membership epoch, jammer role bits (k-th radar, EWRs
# first), every radar's jammer id (8 bits each), slot index (-1: none), members, deadline
# misses
INT_NAMES = ("FSM", "EPOCH", "ROLE", "JAMMERS", "SLOT", "MEMBERS", "DLMISS")
# NAMED_VALUE_FLOAT: solve time (ms), own cost, violation (m), speed command (m/s), heading
# command (deg), desired north/east (m), reference (virtual leader) north/east (m)
FLOAT_NAMES = ("SOLVE_MS", "COST", "VIOL", "VCMD", "HDGCMD", "DES_N", "DES_E", "REF_N", "REF_E",
               "FCOST")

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
