"""The zenoh key space of a formation (docs/WIRE.md): every key is built and parsed here.

    formation/<fid>/cell/<cx>/<cy>/uav/<id>/plan           an agent's plans (onboard/mesh.py)
    formation/<fid>/cell/<cx>/<cy>/uav/<id>/vehicle/step   a vehicle's lockstep step (its
                                                           position broadcast)
    formation/<fid>/uav/<id>/alive           an agent's liveliness token
    formation/<fid>/uav/<id>/step            an agent's lockstep step report (wire/lockstep.py)
    formation/<fid>/uav/<id>/vehicle/alive   a vehicle's liveliness token
    formation/<fid>/clock/tick               the lockstep clock's ticks
    formation/<fid>/clock/alive              the clock's liveliness token

``<fid>`` is one key chunk (:func:`formation_id_problem`); ``<id>`` a UAV id 1..254 written in
decimal without leading zeros; ``<cx>/<cy>`` the cell of the sender's position when it put
the sample (wire/cells.py: integers, no leading zeros, ``-`` for negatives), so that a
receiver subscribes to the cells within radio reach only. A builder given :data:`ANY` for
the formation, the UAV or the cell gives the wildcard a subscriber declares.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from formation_core.limits import MAX_UAV_ID
from wire.cells import ORIGIN, Cell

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
    "all_plans_key",
    "all_vehicle_steps_key",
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
_CELL_CHUNK = re.compile(r"0|-?[1-9][0-9]{0,8}")
AnyCell = Cell | str  # a cell, or ANY for the wildcard


def formation_id_problem(formation_id: object) -> str | None:
    """Why `formation_id` cannot be the <fid> chunk of the keys, or None."""
    if not isinstance(formation_id, str) or not formation_id or _BAD_CHUNK.search(formation_id):
        return f"must be one key chunk without / * $ ? # or spaces (got {formation_id!r})"
    return None


def _uav_key(fid: str, uav: int | str, leaf: str) -> str:
    return f"{ROOT}/{fid}/uav/{uav}/{leaf}"


def _cell_key(fid: str, cell: AnyCell, uav: int | str, leaf: str) -> str:
    where = f"{ANY}/{ANY}" if cell == ANY else f"{cell[0]}/{cell[1]}"
    return f"{ROOT}/{fid}/cell/{where}/uav/{uav}/{leaf}"


def plan_key(fid: str, uav: int | str, cell: AnyCell = ORIGIN) -> str:
    return _cell_key(fid, cell, uav, PLAN)


def all_plans_key(fid: str) -> str:
    """Every plan of formation `fid` (ANY: of any formation), in every cell."""
    return plan_key(fid, ANY, ANY)


def alive_key(fid: str, uav: int | str) -> str:
    return _uav_key(fid, uav, ALIVE)


def agent_step_key(fid: str, uav: int | str) -> str:
    return _uav_key(fid, uav, AGENT_STEP)


def vehicle_step_key(fid: str, uav: int | str, cell: AnyCell = ORIGIN) -> str:
    return _cell_key(fid, cell, uav, VEHICLE_STEP)


def all_vehicle_steps_key(fid: str) -> str:
    """Every vehicle's step of formation `fid`, in every cell (the clock hears them all)."""
    return vehicle_step_key(fid, ANY, ANY)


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
    """A parsed ``formation/<fid>/[cell/<cx>/<cy>/]uav/<id>/<leaf>`` key."""

    formation_id: str
    uav_id: int
    leaf: str  # PLAN, ALIVE, AGENT_STEP, VEHICLE_STEP, VEHICLE_ALIVE (or another tail)
    cell: Cell | None = None  # the plans' and vehicle steps' cell


def formation_of(key: str) -> str | None:
    """The <fid> chunk of a key of the ``formation/<fid>/uav/...`` or
    ``formation/<fid>/cell/...`` space, whatever follows."""
    parts = key.split("/", 3)
    if len(parts) < 4 or parts[0] != ROOT or parts[2] not in ("uav", "cell"):
        return None
    return parts[1]


def parse_uav_key(key: str) -> UavKey | None:
    """The parts of a UAV's key, or None if it is not one.

    The id must be written canonically (``3``, not ``03``) and lie in 1..254, a cell's
    indices too (``-2``, not ``-02``); the leaf is everything after the id (one chunk or
    more, never empty). Plans and vehicle steps have a cell, the other leaves none.
    """
    parts = key.split("/", 4)
    if len(parts) != 5 or parts[0] != ROOT:
        return None
    cell = None
    if parts[2] == "cell":
        more = parts[3].split("/") + parts[4].split("/", 3)
        if len(more) != 5 or more[2] != "uav":
            return None
        cx, cy, _, uid, leaf = more
        if not (_CELL_CHUNK.fullmatch(cx) and _CELL_CHUNK.fullmatch(cy)):
            return None
        if leaf not in (PLAN, VEHICLE_STEP):
            return None
        cell = Cell(int(cx), int(cy))
    elif parts[2] == "uav":
        uid, leaf = parts[3], parts[4]
        if leaf in (PLAN, VEHICLE_STEP):
            return None  # these live in cells
    else:
        return None
    if not leaf or not _ID_CHUNK.fullmatch(uid) or int(uid) > MAX_UAV_ID:
        return None
    return UavKey(parts[1], int(uid), leaf, cell)
