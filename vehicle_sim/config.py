"""A vehicle's configuration from the scenario: the one derivation.

Used by `formation-sitl vehicle` (vehicle_sim/cli.py: one process, or `--count K` vehicles in
one, under `up`) and by `sim` (engine/assembly.py, every vehicle in memory). What each caller
passes: the number of MAVLink links the vehicle serves (the CLI: one per --gcs-url and the
API link; `sim`: a ground-station link nobody listens to and the agent's memory link), and
the vehicle's place among those one process hosts (the CLI with --count: k of K, spreading
their telemetry streams over the 10 Hz period; `sim` and a vehicle alone: 0 of 1).
"""

from __future__ import annotations

from formation_core.scenario import Scenario
from vehicle_sim.autopilot import AutopilotConfig

__all__ = ["STREAM_SPREAD_S", "vehicle_config"]

STREAM_SPREAD_S = 0.1  # --count: vehicle k's streams start at 0.1 * k / K simulated s


def vehicle_config(scenario: Scenario, uav_id: int, *, n_links: int = 2, index: int = 0,
                   hosted: int = 1) -> AutopilotConfig:
    """Vehicle `uav_id`'s autopilot configuration (KeyError if the scenario has none), the
    `index`-th of `hosted` vehicles in its process."""
    # spread the hosted vehicles over the 10 Hz period: short bursts, low jitter
    return AutopilotConfig.from_scenario(scenario, uav_id, n_links=n_links,
                                         stream_phase_s=STREAM_SPREAD_S * index / hosted)
