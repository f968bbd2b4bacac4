"""The simulated clock: wall time scaled by a speed-up factor.

Simulated time starts at 0 when the clock is made and runs `speedup` times faster than the
monotonic wall clock. Only the I/O shell reads it; pure logic is handed the time.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from formation_core.errors import ConfigError

__all__ = ["SimClock"]


class SimClock:
    def __init__(self, speedup: float = 1.0, monotonic: Callable[[], float] = time.monotonic,
                 ) -> None:
        if not speedup > 0 or speedup != speedup:
            raise ConfigError(f"speedup must be > 0 (got {speedup})")
        self.speedup = float(speedup)
        self._monotonic = monotonic
        self._t0 = monotonic()

    def anchor_wall(self, epoch_wall_s: float, now_wall_s: float) -> None:
        """Make t = 0 the wall-clock instant `epoch_wall_s` (now is `now_wall_s`), so that
        vehicles in different processes given the same epoch share simulated time."""
        self._t0 = self._monotonic() - (now_wall_s - epoch_wall_s)

    def now_s(self) -> float:
        """Simulated seconds since the clock started."""
        return (self._monotonic() - self._t0) * self.speedup

    def wall_until(self, t_s: float) -> float:
        """Wall seconds from now until simulated time `t_s` (<= 0 when it has passed)."""
        return self._t0 + t_s / self.speedup - self._monotonic()
