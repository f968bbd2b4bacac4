"""Samples on the vehicles' simulated clock, held at the control times (sample-and-hold).

The tlog replay (`gcs.tlog`) rebuilds a whole record this way; the live map holds the FSM
states the live model has heard the same way (`held_fsm_states`), so both give the report's
timeline rule (`formation_core.metrics.majority_timeline`) the same kind of input.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass
class Series:
    """Time-stamped samples of one quantity, appended in any order."""

    t: list[float] = field(default_factory=list)
    v: list[tuple[float, ...]] = field(default_factory=list)

    def add(self, t_s: float, *values: float) -> None:
        if math.isfinite(t_s):
            self.t.append(t_s)
            self.v.append(tuple(float(x) for x in values))

    def hold(self, grid: NDArray[np.float64], width: int, max_age_s: float = math.inf
             ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(values (T, width), age of each held sample (T,)); NaN where absent or too old."""
        out = np.full((len(grid), width), np.nan)
        age = np.full(len(grid), np.inf)
        if not self.t:
            return out, age
        order = np.argsort(np.asarray(self.t), kind="stable")
        ts = np.asarray(self.t)[order]
        vs = np.asarray(self.v, dtype=float)[order]
        idx = np.searchsorted(ts, grid + 1e-9, side="right") - 1
        ok = idx >= 0
        age[ok] = grid[ok] - ts[idx[ok]]
        ok &= age <= max_age_s
        out[ok] = vs[idx[ok]]
        return out, age


def control_grid(t_first_s: float, t_last_s: float, dt_s: float) -> NDArray[np.float64]:
    """The control times k * dt within [t_first_s, t_last_s] (a hair of rounding allowed)."""
    k0, k1 = math.ceil(t_first_s / dt_s - 1e-9), math.floor(t_last_s / dt_s + 1e-9)
    return np.arange(k0, k1 + 1, dtype=float) * dt_s


def held_states(series: Series, grid: NDArray[np.float64]) -> NDArray[np.int64]:
    """(T,) an integer quantity (an FSM state, a role) held at `grid`, 0 before any sample."""
    held, _ = series.hold(grid, 1)
    return np.where(np.isfinite(held[:, 0]), held[:, 0], 0).astype(np.int64)


def held_fsm_states(fsm: Sequence[Series], dt_s: float, lost_s: float
                    ) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.bool_]]:
    """(grid (T,), FSM states (T, n), fresh (T, n)) of n agents' FSM samples: the control
    times they span, each agent's state held there, and whether its latest sample is at
    most max(lost_s, 3 dt) old (it still reports: a member)."""
    times = [t for s in fsm for t in s.t]
    if not times:
        return np.zeros(0), np.zeros((0, len(fsm)), np.int64), np.zeros((0, len(fsm)), bool)
    grid = control_grid(min(times), max(times), dt_s)
    states = np.zeros((len(grid), len(fsm)), dtype=np.int64)
    fresh = np.zeros((len(grid), len(fsm)), dtype=bool)
    for j, s in enumerate(fsm):
        states[:, j] = held_states(s, grid)
        fresh[:, j] = s.hold(grid, 1)[1] <= max(lost_s, 3 * dt_s)
    return grid, states, fresh
