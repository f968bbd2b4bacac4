"""A recorded run as arrays: what `sim` produces and what the ground station reconstructs.

Both `sim` (in process) and `up` (from the tlog) fill a :class:`RunRecord`, so the report
and the figures are computed by the same code from the same shape of data.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Transition:
    t_s: float
    uav: int  # the agent that made it (0 = formation-wide summary)
    from_state: int
    to_state: int
    event: int  # 1..9 for I1..I9


@dataclass
class RunRecord:
    """Samples at the control rate. n = number of UAVs, T = number of samples.

    - `t_s` (T,) simulated time
    - `ids` (n,) UAV ids, column order of every per-UAV array
    - `states` (T, n, 4): north_m, east_m, speed_mps, heading_rad (true plant state)
    - `commands` (T, n, 2): speed_cmd_mps, heading_cmd_rad applied at t_s (NaN if none)
    - `desired` (T, n, 4): slot state the UAV tracks (NaN when not in formation)
    - `fsm_state` (T, n) int: each agent's FSM state
    - `jammer` (T, n_radars) int: jammer id per radar (0 = none); radar order EWRs then ADRs
    - `agree` (T,) bool: all live agents' views agree on state and jammer roles
    - `alive` (T, n) bool: the vehicle is in the air (its state is known)
    - `acting` (T, n) bool or None: its agent acted in that step (a formation member);
      None means the same as `alive` (a record from a tlog)
    - `solve_ms` list of per-solve times (ms), `solve_cost` list of final costs
    - `transitions` every agent's transitions; `timeline` the formation-level one
    - `formation_cost` (T, n) or None: each agent's formation cost (16) of the step
    - `traces` optional {optimizer: (iterations,) best-cost trace} for Fig. 14
    - `plans` (T, n, P, 2) or None: the plan each agent published in the step, (north_m,
      east_m) of its P = N + 1 points, step 0 first (NaN: none); what run.mcap draws
    - `heard` (T, n, n) bool or None: heard[k, a, b], agent a used b's plan in step k (the
      links held or dropped)
    - `step_solve_ms` (T, n) or None: each agent's compute time of the step (wall ms, NaN:
      did not act); like `solve_ms` never compared, never in trajectories.npz
    """

    t_s: NDArray[np.float64]
    ids: NDArray[np.int64]
    states: NDArray[np.float64]
    commands: NDArray[np.float64]
    desired: NDArray[np.float64]
    fsm_state: NDArray[np.int64]
    jammer: NDArray[np.int64]
    agree: NDArray[np.bool_]
    alive: NDArray[np.bool_]
    solve_ms: list[float] = field(default_factory=list)
    solve_cost: list[float] = field(default_factory=list)
    solve_violation: list[float] = field(default_factory=list)
    transitions: list[Transition] = field(default_factory=list)
    timeline: list[Transition] = field(default_factory=list)
    traces: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    reference: NDArray[np.float64] | None = None  # (T, 4) virtual leader state
    acting: NDArray[np.bool_] | None = None
    formation_cost: NDArray[np.float64] | None = None  # (T, n) (16) per agent-step, NaN: none
    plans: NDArray[np.float64] | None = None  # (T, n, P, 2)
    heard: NDArray[np.bool_] | None = None  # (T, n, n)
    step_solve_ms: NDArray[np.float64] | None = None  # (T, n) wall

    @property
    def members(self) -> NDArray[np.bool_]:
        """(T, n): in the air and with an agent that acts (alive where `acting` is None)."""
        return self.alive if self.acting is None else self.alive & self.acting
