"""Command-line values shared by the commands: the text of ``--blackout ID:START:END[:PEER]``.

Their ranges are checked once, by `formation_core.radio.merge_network`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from formation_core.limits import MAX_UAV_ID
from formation_core.scenario import Blackout

__all__ = ["parse_blackout"]


def _vehicle_id(text: str, what: str, flag: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise ValueError(f"{flag}: {what} must be a vehicle id 1..{MAX_UAV_ID} "
                         f"(got {text!r})") from None
    if not 1 <= value <= MAX_UAV_ID:
        raise ValueError(f"{flag}: {what} must be a vehicle id 1..{MAX_UAV_ID} (got {value})")
    return value


def _time(text: str, what: str, flag: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{flag}: {what} must be a time in s (got {text!r})") from None
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{flag}: {what} must be a finite time >= 0 s (got {text!r})")
    return value


def parse_blackout(text: str, ids: Sequence[int] | None = None) -> Blackout:
    """``ID:START:END[:PEER]`` -> Blackout; ID ``*`` (or ``all``) means every vehicle.

    Examples: ``3:10:20`` (vehicle 3 hears and is heard by nobody for 10 <= t < 20 s),
    ``3:10:20:4`` (only the link 3 <-> 4), ``*:10:20`` (every link). With ``ids`` (the
    scenario's vehicles), ID and PEER must be among them. Raises ValueError with a one-line
    message naming the flag and the bad part.
    """
    flag = f"--blackout {text!r}"
    parts = text.strip().split(":")
    if len(parts) not in (3, 4):
        raise ValueError(f"{flag}: expected ID:START:END[:PEER] (got {len(parts)} fields)")
    vid = None if parts[0].strip() in ("*", "all") else _vehicle_id(parts[0], "ID", flag)
    start_s = _time(parts[1], "START", flag)
    end_s = _time(parts[2], "END", flag)
    if end_s <= start_s:
        raise ValueError(f"{flag}: END must be > START ({end_s:g} <= {start_s:g})")
    peer = None
    if len(parts) == 4:
        if vid is None:
            raise ValueError(f"{flag}: PEER needs a vehicle ID (a link is ID <-> PEER)")
        peer = _vehicle_id(parts[3], "PEER", flag)
        if peer == vid:
            raise ValueError(f"{flag}: PEER must differ from ID")
    for what, v in (("ID", vid), ("PEER", peer)):
        if ids is not None and v is not None and v not in ids:
            raise ValueError(f"{flag}: {what}: {v} is not a vehicle of the scenario "
                             f"(vehicles {', '.join(map(str, ids))})")
    return Blackout(start_s=start_s, end_s=end_s, id=vid, peer=peer)
