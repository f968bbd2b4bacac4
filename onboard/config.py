"""An agent's configuration from the scenario and the run's options: the one derivation.

Used by `formation-sitl agent` (onboard/cli.py, one process per agent under `up`) and by
`sim` (engine/assembly.py, every agent in memory), so both build the same AgentConfig from
the same inputs. What each caller passes (AgentOptions):

- `agent` passes its flags: the MAVLink URL (or None: the id's default UDP port), the
  network flags (merged over the scenario's [network] here, range-checked), the zenoh
  session's fields, --formation-id (or None: the scenario's name, used as it is: a name
  that is no key chunk is a ConfigError of MeshConfig, exit 2, and `up` refuses such a
  scenario before starting any agent, exit 2), --lockstep,
  --setpoint-hz, --duration, --seed and --optimizer as given (None: the scenario's), the log.
- `sim` passes url "memory", lockstep, the resolved seed and optimizer, no flags, and
  `name_fallback="sim"`: a scenario name that is no valid key chunk keys its memory mesh
  "sim" (nothing leaves the process, so `sim` runs such a scenario instead of refusing it).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from formation_core.radio import merge_network
from formation_core.scenario import Blackout, NetworkConfig, Scenario
from onboard.agent import AgentConfig
from onboard.mesh import MeshConfig
from wire.cells import CellGrid
from wire.keys import formation_id_problem
from wire.ports import api_port

__all__ = ["AgentOptions", "agent_config", "formation_id", "network_of"]


@dataclass(frozen=True)
class AgentOptions:
    """What a caller decides about an agent beyond the scenario (see the module's doc)."""

    mavlink_url: str | None = None  # None: udpin:127.0.0.1:<the id's API port>
    lockstep: bool = False
    formation_id: str | None = None  # None: the scenario's name
    name_fallback: str | None = None  # the key chunk when the name is none (sim: "sim")
    latency_ms: float | None = None  # network flags, over the scenario's [network]
    loss: float | None = None
    blackouts: tuple[Blackout, ...] = ()
    zenoh_mode: str | None = None
    zenoh_connect: tuple[str, ...] = ()
    zenoh_listen: tuple[str, ...] = ()
    zenoh_config: str | Path | None = None
    setpoint_hz: float = 5.0
    duration_s: float | None = None
    seed: int | None = None
    optimizer: str | None = None
    log_jsonl: Path | None = None


def formation_id(scenario: Scenario, given: str | None = None,
                 fallback: str | None = None) -> str:
    """The mesh's <fid> key chunk: `given`, else the scenario's name, else (a name that is
    no key chunk, with a `fallback`) the fallback."""
    if given:
        return given
    if fallback is not None and formation_id_problem(scenario.name) is not None:
        return fallback
    return scenario.name


def network_of(scenario: Scenario, options: AgentOptions) -> NetworkConfig:
    """The scenario's [network] with the options' flags merged over it (ValueError, one line,
    for a value out of range or a blackout naming no vehicle of the scenario)."""
    return merge_network(scenario.network, latency_ms=options.latency_ms, loss=options.loss,
                         blackouts=options.blackouts, known_ids=scenario.ids)


def agent_config(scenario: Scenario, uav_id: int, options: AgentOptions) -> AgentConfig:
    """Agent `uav_id`'s configuration (ValueError from the network flags, see network_of)."""
    net = network_of(scenario, options)
    mesh = MeshConfig(
        formation_id=formation_id(scenario, options.formation_id, options.name_fallback),
        uav_id=uav_id,
        mode=options.zenoh_mode,
        connect=options.zenoh_connect,
        listen=options.zenoh_listen,
        config_file=options.zenoh_config,
        plan_timeout_s=scenario.fsm.plan_timeout_s,
        lockstep=options.lockstep,
        cells=CellGrid.of(scenario),
    )
    return AgentConfig(
        uav_id=uav_id, scenario=scenario,
        mavlink_url=options.mavlink_url or f"udpin:127.0.0.1:{api_port(uav_id)}",
        mesh=mesh, latency_s=net.latency_ms / 1000.0, loss=net.loss, blackouts=net.blackouts,
        setpoint_hz=options.setpoint_hz, duration_s=options.duration_s, seed=options.seed,
        optimizer=options.optimizer, log_jsonl=options.log_jsonl, lockstep=options.lockstep,
    )
