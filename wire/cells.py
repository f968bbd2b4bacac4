"""The formation's key space partitioned by position (docs/WIRE.md "Cells"): who hears whom.

A plan and a vehicle's position broadcast are put under the cell of the sender's position
(``formation/<fid>/cell/<cx>/<cy>/uav/<id>/...``, wire/keys.py). A receiver listens to the
cells that meet a disk of :attr:`CellGrid.reach_m` around its own position, so the mesh
carries what the radio model could deliver (d_com_m) and not every UAV's traffic to every
UAV. The radio model stays the judge of each message heard.

Timing (lockstep): what is sent in step m is admitted by a receiver's poll at step m + 1,
with the receiver's position then. A receiver fixes the cells it hears in step m at its own
step m - LEAD_STEPS, from its position at that step; it moves at most (LEAD_STEPS + 1) steps
of flight before the poll that judges the message, so ``reach_m`` is d_com_m plus that
flight (at the fastest speed the scenario allows) and a margin. Every in-range message is
then heard; the step-indexed set (not the moment a subscription reached the router) decides
what a receiver counts as heard, so `sim` and `up` count alike.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

if TYPE_CHECKING:  # keys.py imports this module: no scenario parser at import
    from formation_core.scenario import Scenario

__all__ = ["LEAD_STEPS", "NO_CELLS", "ORIGIN", "Cell", "CellGrid", "ListenPlan", "union"]

LEAD_STEPS = 2  # the cells of step m are fixed (and subscribed) at step m - LEAD_STEPS
_FLIGHT_MARGIN = 1.1  # on the flight bound: the margin that makes it a bound
_SLACK_M = 1.0


class Cell(NamedTuple):
    """A cell of the grid: column along north, row along east (cell widths from 0, 0)."""

    north_ix: int
    east_ix: int


@dataclass(frozen=True)
class CellGrid:
    """Square cells `width_m` wide; a receiver hears the cells within `reach_m` of it.

    An infinite `width_m` is one cell (0, 0) for everything: no partition (a scenario
    without a finite radio range, or a tool that hears all)."""

    width_m: float = math.inf
    reach_m: float = math.inf
    dt_s: float = 1.0

    def __post_init__(self) -> None:
        if not self.width_m > 0 or math.isnan(self.width_m):
            raise ValueError(f"cells: width_m must be > 0 (got {self.width_m!r})")
        if not self.reach_m > 0 or math.isnan(self.reach_m):
            raise ValueError(f"cells: reach_m must be > 0 (got {self.reach_m!r})")
        if not (math.isfinite(self.dt_s) and self.dt_s > 0):
            raise ValueError(f"cells: dt_s must be finite and > 0 (got {self.dt_s!r})")

    @classmethod
    def of(cls, scenario: Scenario) -> CellGrid:
        """The grid of a scenario: a receiver's reach is d_com_m and the flight of
        LEAD_STEPS + 1 steps at the fastest allowed speed; cells half as wide, so that a
        receiver hears at most 5 x 5 cells (21.6 on average), an area 1.7 times its
        reach's disk (3 x 3 cells as wide as the reach: 2.9 times)."""
        d_com = scenario.formation.d_com_m
        if not math.isfinite(d_com):
            return cls(dt_s=scenario.dt_s)
        speed = max([scenario.limits.v_max_mps, *(v.speed_mps for v in scenario.vehicles)])
        reach = d_com + (LEAD_STEPS + 1) * scenario.dt_s * speed * _FLIGHT_MARGIN + _SLACK_M
        return cls(width_m=reach / 2, reach_m=reach, dt_s=scenario.dt_s)

    @property
    def partitioned(self) -> bool:
        return math.isfinite(self.width_m)

    def cell(self, north_m: float, east_m: float) -> Cell:
        """The cell of a position (a non-finite one: cell 0, 0, where range drops it)."""
        if not (self.partitioned and math.isfinite(north_m) and math.isfinite(east_m)):
            return Cell(0, 0)
        return Cell(math.floor(north_m / self.width_m), math.floor(east_m / self.width_m))

    def around(self, north_m: float, east_m: float) -> frozenset[Cell]:
        """The cells that meet the disk of `reach_m` around a position."""
        if not (self.partitioned and math.isfinite(north_m) and math.isfinite(east_m)):
            return frozenset({Cell(0, 0)})
        w, r = self.width_m, self.reach_m
        out = set()
        for i in range(math.floor((north_m - r) / w), math.floor((north_m + r) / w) + 1):
            dn = max(i * w - north_m, 0.0, north_m - (i + 1) * w)
            for j in range(math.floor((east_m - r) / w), math.floor((east_m + r) / w) + 1):
                de = max(j * w - east_m, 0.0, east_m - (j + 1) * w)
                if dn * dn + de * de <= r * r:
                    out.add(Cell(i, j))
        return frozenset(out)

    def step_of(self, t_s: float) -> int:
        return round(t_s / self.dt_s)


NO_CELLS = CellGrid()  # one cell for everything: no partition
ORIGIN = Cell(0, 0)


class ListenPlan:
    """The cells one receiver hears, step by step: set at step k for steps k + LEAD_STEPS on.

    ``hears(cell, step)`` is the one rule of what a receiver counts as heard (in `up` after
    zenoh handed the sample over, in `sim` on the memory bus)."""

    KEEP = 2 * LEAD_STEPS + 2  # entries older than this many steps before the newest go

    def __init__(self, first: frozenset[Cell]) -> None:
        self._entries: list[tuple[int, frozenset[Cell]]] = [(-(1 << 62), first)]

    def listen(self, from_step: int, cells: frozenset[Cell]) -> None:
        """Hear `cells` in the steps from `from_step` on (replacing what was set for them)."""
        entries = [*((s, c) for s, c in self._entries if s < from_step), (from_step, cells)]
        while len(entries) > 1 and entries[1][0] <= from_step - self.KEEP:
            entries.pop(0)
        # one assignment of a finished list: a transport's thread reads it meanwhile
        self._entries = entries

    def cells_at(self, step: int | None) -> frozenset[Cell]:
        """The cells heard in `step` (None: the newest set)."""
        if step is None:
            return self._entries[-1][1]
        chosen = self._entries[0][1]
        for s, cells in self._entries:
            if s > step:
                break
            chosen = cells
        return chosen

    def hears(self, cell: Cell, step: int | None) -> bool:
        return cell in self.cells_at(step)

    def subscribed(self) -> frozenset[Cell]:
        """Every cell some kept step hears: what the transport must subscribe to."""
        return frozenset().union(*(c for _, c in self._entries))


def union(plans: Iterable[ListenPlan]) -> frozenset[Cell]:
    """The cells a process must subscribe to for its receivers."""
    return frozenset().union(*(p.subscribed() for p in plans))
