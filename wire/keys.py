"""The zenoh key space of a formation (docs/WIRE.md): every key is built and parsed here.

    formation/<fid>/uav/<id>/plan            an agent's plans (onboard/mesh.py)
    formation/<fid>/uav/<id>/alive           an agent's liveliness token
    formation/<fid>/uav/<id>/step            an agent's lockstep step report (wire/lockstep.py)
    formation/<fid>/uav/<id>/vehicle/step    a vehicle's lockstep step (its position broadcast)
    formation/<fid>/uav/<id>/vehicle/alive   a vehicle's liveliness token
    formation/<fid>/clock/tick               the lockstep clock's ticks
    formation/<fid>/clock/alive              the clock's liveliness token

``<fid>`` is one key chunk (:func:`formation_id_problem`); ``<id>`` a UAV id 1..254 written in
decimal without leading zeros. A builder given :data:`ANY` for the formation or the UAV
gives the wildcard a subscriber declares.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from formation_core.limits import MAX_UAV_ID

__all__ = [
    "AGENT_STEP",
    "ALIVE",
    "ANY",
    "PLAN",
    "VEHICLE_ALIVE",
    "VEHICLE_STEP",
    "UavKey",
    "agent_step_key",
    "alive_key",
    "clock_alive_key",
    "formation_id_problem",
    "formation_of",
    "parse_uav_key",
    "plan_key",
    "tick_key",
    "uav_liveliness_key",
    "vehicle_alive_key",
    "vehicle_step_key",
]

ROOT = "formation"
ANY = "*"  # one chunk of any value: a subscriber's wildcard for a formation or a UAV
# the leaves under formation/<fid>/uav/<id>/
PLAN = "plan"
ALIVE = "alive"
AGENT_STEP = "step"
VEHICLE_STEP = "vehicle/step"
VEHICLE_ALIVE = "vehicle/alive"

_BAD_CHUNK = re.compile(r"[/*$?#\s]")
_ID_CHUNK = re.compile(r"[1-9][0-9]{0,2}")


def formation_id_problem(formation_id: object) -> str | None:
    """Why `formation_id` cannot be the <fid> chunk of the keys, or None."""
    if not isinstance(formation_id, str) or not formation_id or _BAD_CHUNK.search(formation_id):
        return f"must be one key chunk without / * $ ? # or spaces (got {formation_id!r})"
    return None


def _uav_key(fid: str, uav: int | str, leaf: str) -> str:
    return f"{ROOT}/{fid}/uav/{uav}/{leaf}"


def plan_key(fid: str, uav: int | str) -> str:
    return _uav_key(fid, uav, PLAN)


def alive_key(fid: str, uav: int | str) -> str:
    return _uav_key(fid, uav, ALIVE)


def agent_step_key(fid: str, uav: int | str) -> str:
    return _uav_key(fid, uav, AGENT_STEP)


def vehicle_step_key(fid: str, uav: int | str) -> str:
    return _uav_key(fid, uav, VEHICLE_STEP)


def vehicle_alive_key(fid: str, uav: int | str) -> str:
    return _uav_key(fid, uav, VEHICLE_ALIVE)


def uav_liveliness_key(fid: str) -> str:
    """Every liveliness token under the formation's UAVs (agents' and vehicles')."""
    return f"{ROOT}/{fid}/uav/**"


def tick_key(fid: str) -> str:
    return f"{ROOT}/{fid}/clock/tick"


def clock_alive_key(fid: str) -> str:
    return f"{ROOT}/{fid}/clock/alive"


@dataclass(frozen=True)
class UavKey:
    """A parsed ``formation/<fid>/uav/<id>/<leaf>`` key."""

    formation_id: str
    uav_id: int
    leaf: str  # PLAN, ALIVE, AGENT_STEP, VEHICLE_STEP, VEHICLE_ALIVE (or another tail)


def formation_of(key: str) -> str | None:
    """The <fid> chunk of a key of the ``formation/<fid>/uav/...`` space, whatever follows."""
    parts = key.split("/", 3)
    if len(parts) < 4 or parts[0] != ROOT or parts[2] != "uav":
        return None
    return parts[1]


def parse_uav_key(key: str) -> UavKey | None:
    """The parts of ``formation/<fid>/uav/<id>/<leaf>``, or None if it is not one.

    The id must be written canonically (``3``, not ``03``) and lie in 1..254; the leaf is
    everything after the id (one chunk or more, never empty).
    """
    parts = key.split("/", 4)
    if len(parts) != 5 or parts[0] != ROOT or parts[2] != "uav" or not parts[4]:
        return None
    if not _ID_CHUNK.fullmatch(parts[3]) or int(parts[3]) > MAX_UAV_ID:
        return None
    return UavKey(parts[1], int(parts[3]), parts[4])
