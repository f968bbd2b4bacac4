"""A UAV of `sim` put together: its vehicle shell and its agent shell, joined in memory.

Each is configured by the same derivation as the processes of `up` use (the vehicle's by
`vehicle_sim.config.vehicle_config`, as `formation-sitl vehicle` does; the agent's by
`onboard.config.agent_config`, as `formation-sitl agent` does), and built from the same
classes; only the transports differ (memory links and a memory bus instead of UDP and zenoh).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

from formation_core.scenario import Scenario
from onboard.agent import OnboardAgent, VehicleLink, radio_model
from onboard.config import AgentOptions, agent_config, formation_id
from onboard.gate import MemoryGate
from onboard.mesh_memory import MemoryBus, MemoryMesh
from vehicle_sim.autopilot import Autopilot
from vehicle_sim.config import vehicle_config
from vehicle_sim.host import VehicleNode
from vehicle_sim.lockstep import LockstepFleet
from wire.cells import CellGrid
from wire.keys import vehicle_step_key
from wire.link import MemoryLink
from wire.lockstep import AgentStep, VehicleStep, encode

__all__ = ["SIM_FORMATION_ID", "ClockInputs", "Uav", "build_uavs", "sim_agent_options"]

# the memory mesh's key chunk when the scenario's name is none (nothing leaves the process)
SIM_FORMATION_ID = "sim"


@dataclass
class Uav:
    """One UAV of `sim`: the vehicle shell and the agent shell, joined in memory."""

    fleet: LockstepFleet
    node: VehicleNode
    vehicle_end: MemoryLink
    agent_end: MemoryLink
    agent: OnboardAgent
    gate: MemoryGate
    steps_seen: int = 0


class ClockInputs(Protocol):
    """Where the UAVs' step messages go: the lockstep clock, or a shard's list for it."""

    def on_vehicle(self, vs: VehicleStep) -> None: ...

    def on_agent(self, a: AgentStep) -> None: ...


def sim_agent_options(optimizer: str, seed: int) -> AgentOptions:
    """What `sim` decides for every agent: memory links, lockstep, the run's optimizer and
    seed, no network flags (the scenario's [network] as it is)."""
    return AgentOptions(mavlink_url="memory", lockstep=True, name_fallback=SIM_FORMATION_ID,
                        seed=seed, optimizer=optimizer)


def build_uavs(scenario: Scenario, clock: ClockInputs, *, optimizer: str, seed: int,
               compiled: bool, capture: bool, timer: Callable[[], float],
               ids: Sequence[int] | None = None, bus: MemoryBus | None = None,
               ) -> dict[int, Uav]:
    """Every UAV as the processes of `up` have it - a VehicleNode under a LockstepFleet and an
    OnboardAgent with its Mesh and clock gate - over memory transports instead of UDP/zenoh.
    `ids` builds only those UAVs (one shard of a run across processes), on `bus`."""
    bus = MemoryBus() if bus is None else bus
    uavs: dict[int, Uav] = {}
    own = set(scenario.ids if ids is None else ids)
    options = sim_agent_options(optimizer, seed)
    fid = formation_id(scenario, options.formation_id, options.name_fallback)

    grid = CellGrid.of(scenario)

    def vehicle_said(vs: VehicleStep) -> None:  # to the clock, and as the position broadcast
        clock.on_vehicle(vs)
        cell = grid.cell(vs.state[0], vs.state[1])
        bus.broadcast(vehicle_step_key(fid, vs.uav, cell), encode(vs))

    for port, i in enumerate(scenario.ids):  # ports by place in the scenario, in any shard
        if i not in own:
            continue
        vehicle_end, agent_end = MemoryLink.pair(f"vehicle{i}", f"agent{i}", port)
        gcs = MemoryLink("GCS", ("memory", -1 - port))  # nobody listens: nothing is encoded
        node = VehicleNode(Autopilot(vehicle_config(scenario, i, n_links=2)),
                           [gcs, vehicle_end])
        cfg = agent_config(scenario, i, options)
        gate = MemoryGate(clock.on_agent)
        mesh = MemoryMesh(cfg.mesh, radio_model(cfg), bus).open()
        agent = OnboardAgent(cfg, VehicleLink(agent_end, i), mesh, gate, wall=timer,
                             compiled=compiled, keep_problem=capture)
        uavs[i] = Uav(LockstepFleet([node], vehicle_said), node, vehicle_end, agent_end,
                      agent, gate)
    return uavs
