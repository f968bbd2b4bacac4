"""What agents tell each other: the formation view and the published plan (pure data).

A :class:`Plan` is what an agent publishes every control step (on its zenoh plan key,
wire/keys.py; in `sim` it is handed over in memory with the same one-step delay). The wire
codec lives in ``wire.plan_codec``; this module only defines the
content, so that `sim` and the SITL exchange exactly the same information.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from formation_core.mission import Fence, Route

# FSM states (MODEL.md §7); the numbers are also the MAVLink custom_mode / NAMED_VALUE_INT
S1, S2, S3, S4, S5 = 1, 2, 3, 4, 5
STATE_NAMES = {S1: "S1", S2: "S2", S3: "S3", S4: "S4", S5: "S5"}

# Events I1..I9 are their numbers
I1, I2, I3, I4, I5, I6, I7, I8, I9 = range(1, 10)


@dataclass(frozen=True)
class FormationView:
    """One agent's belief about the formation; merged deterministically with what it hears.

    - `epoch` counts transitions; the view with the larger (epoch, -author) wins a merge.
    - `members` are the UAV ids in the formation (joins/leaves, I5/I6).
    - `sensed` is the grow-only set of threat keys ("ewr0", "adr1") any member has sensed.
    - `jammers` assigns a jammer to each radar under a cooperative task: ((key, id), ...).
    - `slots` is the slot index of each member: ((id, slot), ...).
    - `detours` is the chain of no-fly-zone detours of the virtual leader, as
      ((t_entry_s, zone_index), ...): every agent rebuilds the same reference from it.
    - `ready` are the members that found their own I2 condition true in this epoch.
    - `known` is the gossip table of the latest state heard of each UAV, directly or
      relayed: ((id, t_s, north_m, east_m, speed_mps, heading_rad), ...). It carries
      positions beyond radio range (a jammer's, a far member's) and liveness: a UAV not
      heard of for `plan_timeout_s` counts as gone (I6).
    - `route` and `fence`: a ground station's mission and fence uploaded during the run
      (formation_core/orders.py); merged newest-wins, like `sensed` independent of the
      epoch, so an upload reaches every agent that hears the formation.
    """

    state: int = S1
    epoch: int = 0
    author: int = 0
    members: frozenset[int] = frozenset()
    sensed: frozenset[str] = frozenset()
    jammers: tuple[tuple[str, int], ...] = ()
    slots: tuple[tuple[int, int], ...] = ()
    detours: tuple[tuple[float, int], ...] = ()
    ready: frozenset[int] = frozenset()
    known: tuple[tuple[int, float, float, float, float, float], ...] = ()
    route: Route | None = None
    fence: Fence | None = None

    def order_key(self) -> tuple[int, int]:
        return (self.epoch, -self.author)

    def jammer_of(self, key: str) -> int | None:
        for k, j in self.jammers:
            if k == key:
                return j
        return None

    def slot_of(self, vid: int) -> int | None:
        for v, s in self.slots:
            if v == vid:
                return s
        return None

    def agrees_with(self, other: FormationView) -> bool:
        """Same formation state and jammer roles (the agreement measured in the report)."""
        return self.state == other.state and dict(self.jammers) == dict(other.jammers)


@dataclass(frozen=True)
class Plan:
    """A published predicted trajectory (MODEL.md §5, INTERFACES.md "The zenoh mesh").

    `states` is (N, 4): north_m, east_m, speed_mps, heading_rad at t0_s + (s + 1) * dt_s,
    s = 0..N-1; `state0` is the sender's own state at t0_s (its step 0).
    """

    sender: int
    seq: int
    t0_s: float
    dt_s: float
    state0: NDArray[np.float64]
    states: NDArray[np.float64]
    view: FormationView = field(default_factory=FormationView)

    def position_at(self, t_s: float) -> NDArray[np.float64]:
        """(north, east) at time t_s by linear interpolation; extrapolates past the tail."""
        return self.shifted(t_s, 1)[0, :2]

    def shifted(self, t_s: float, n_steps: int) -> NDArray[np.float64]:
        """The plan re-sampled at t_s + dt, ..., t_s + n_steps dt, shape (n_steps, 4).

        Beyond the published horizon the tail is extended at constant speed and heading
        (Izadi et al.: extend the missing tail of a delayed prediction).
        """
        times, full = self._samples
        want = t_s + self.dt_s * np.arange(1, n_steps + 1)
        out = np.empty((n_steps, 4))
        for c in range(4):
            out[:, c] = np.interp(want, times, full[:, c])
        last_t = times[-1]
        m = int(np.searchsorted(want, last_t, side="right"))  # `want` rises: want[m:] > last_t
        if m < n_steps:
            last = full[-1]
            dt = want[m:] - last_t
            out[m:, 0] = last[0] + last[2] * np.cos(last[3]) * dt
            out[m:, 1] = last[1] + last[2] * np.sin(last[3]) * dt
            out[m:, 2] = last[2]
            out[m:, 3] = last[3]
        return out

    @cached_property
    def _samples(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(times (N+1,), states (N+1, 4)) from t0_s on: every receiver re-samples the same
        plan (shared, read-only) several times, so once is enough."""
        full = np.vstack([self.state0[None, :], self.states])
        times = self.t0_s + self.dt_s * np.arange(len(full))
        full.flags.writeable = times.flags.writeable = False  # shared, as the plan is
        return times, full
