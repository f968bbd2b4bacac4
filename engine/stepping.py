"""How `sim` steps its UAVs in one process: a shard of them, one tick at a time.

A :class:`Shard` holds some UAVs of a run (engine/assembly.py builds them) and takes a step
when the lockstep clock releases it: it hands the messages of the last tick to its UAVs'
meshes, lets vehicles and agents talk until nobody has anything left to say (`exchange`), and
returns what its UAVs said - the bus messages and the clock's inputs - for the clock in the
first process (engine/shards.py) to feed and to send to every shard before the next tick.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from clock.core import LockstepClock
from engine.assembly import Uav, build_uavs
from formation_core.dmpc import DmpcProblem, DmpcSolution
from formation_core.metrics import compute_report, report_extras
from formation_core.orders import fenced
from formation_core.record import RunRecord
from formation_core.scenario import Scenario
from onboard.agent import OnboardAgent
from onboard.mesh_memory import MemoryBus
from onboard.mesh_route import route_plan, route_traffic
from vehicle_sim.host import API
from wire.lockstep import AgentStep, Tick, VehicleStep

__all__ = ["AgentCounters", "Message", "Problems", "Shard", "ShardBus", "SimResult",
           "convergence_traces", "exchange", "sim_result"]

# (key, payload, sender): a plan has its sender's id (not delivered back to it), a vehicle's
# position broadcast None (every mesh hears it; the sender's own drops its own vehicle)
Message = tuple[str, bytes, int | None]
Problems = list[tuple[int, float, DmpcProblem]]


class AgentCounters(NamedTuple):
    """What one agent of `sim` counted: its mesh's counters and its radio model's."""

    uav: int
    mesh: dict[str, int]
    radio: dict[str, int]


@dataclass
class SimResult:
    record: RunRecord
    report: dict
    problems: Problems = field(default_factory=list)


def exchange(uavs: dict[int, Uav], acting: list[int], pool: ThreadPoolExecutor | None,
              timer: Callable[[], float], tick: Tick | None = None) -> None:
    """Let vehicles and agents talk until nobody has anything left to say.

    UAV by UAV in id order: the vehicle is released for `tick` (first round only), its agent
    takes what the vehicle said and steps, and the vehicle takes the setpoint. With a pool
    the agent's step stops at its solve (the compiled solve drops the GIL) and is finished
    later, in id order, as soon as its solve and the earlier ones have ended, so the next
    UAVs' vehicle physics and step preparation run beside the solves. The run is the same
    bit for bit whatever the order: what one UAV says in a tick (its vehicle's broadcast,
    its plan) reaches another's step only in a later tick (the mesh's lockstep poll)."""

    def solve(agent: OnboardAgent) -> tuple[DmpcSolution | None, float]:
        t0 = timer()
        sol = agent.core.solve_pending(agent.pending.core)  # type: ignore[union-attr]
        return sol, timer() - t0

    def vehicle_takes(u: Uav) -> bool:
        if not u.vehicle_end.pending:
            return False
        u.fleet.on_datagrams(u.node, API, u.vehicle_end.recv_batch(1 << 30))
        return True

    def finish(u: Uav, future: Future[tuple[DmpcSolution | None, float]]) -> None:
        u.agent.complete(*future.result())
        vehicle_takes(u)

    if tick is not None:
        active = set(acting)
        for i, u in uavs.items():
            if i not in active:  # a vehicle whose agent is gone flies on
                u.fleet.release(tick)
    while True:
        moved = False
        solving: deque[tuple[Uav, Future[tuple[DmpcSolution | None, float]]]] = deque()
        for i in acting:
            u = uavs[i]
            if tick is not None:
                u.fleet.release(tick)
            if u.agent_end.pending:
                u.agent.feed()
                moved = True
            u.agent.pump()
            if pool is not None and u.agent.pending is not None:
                solving.append((u, pool.submit(solve, u.agent)))
                moved = True
            elif not solving:
                moved |= vehicle_takes(u)
            while solving and solving[0][1].done():
                finish(*solving.popleft())
        while solving:
            finish(*solving.popleft())
        for u in uavs.values():
            moved |= vehicle_takes(u)
        tick = None
        if not moved:
            return


class ShardBus(MemoryBus):
    """A shard's bus: what its meshes put waits in `outbox` for the tick's end; `deliver`
    hands a tick's messages (every shard's) to the meshes as MemoryBus would have."""

    def __init__(self) -> None:
        super().__init__()
        self.outbox: list[Message] = []

    def put_plan(self, mesh: Any, key: str, data: bytes) -> None:
        self.outbox.append((key, data, mesh.config.uav_id))

    def broadcast(self, key: str, data: bytes) -> None:
        self.outbox.append((key, data, None))

    def take(self) -> list[Message]:
        out, self.outbox = self.outbox, []
        return out

    def deliver(self, messages: Sequence[Message]) -> None:
        for key, data, sender in messages:
            if sender is None:
                route_traffic(self.meshes, key, data)
            else:
                route_plan(self.meshes, key, data, sender)


class _Inputs:
    """The clock's inputs a shard's UAVs gave in a tick, kept in order for the clock."""

    def __init__(self) -> None:
        self.items: list[VehicleStep | AgentStep] = []

    def on_vehicle(self, vs: VehicleStep) -> None:
        self.items.append(vs)

    def on_agent(self, a: AgentStep) -> None:
        self.items.append(a)

    def take(self) -> list[VehicleStep | AgentStep]:
        out, self.items = self.items, []
        return out


class Shard:
    """Some UAVs of a run, built and stepped as `sim` does, without the clock."""

    def __init__(self, scenario: Scenario, ids: Sequence[int], *, optimizer: str, seed: int,
                 compiled: bool, capture: bool, timer: Callable[[], float],
                 threads: int = 1) -> None:
        self.bus = ShardBus()
        self._inputs = _Inputs()
        self._capture = capture
        self._timer = timer
        self.uavs = build_uavs(scenario, self._inputs, optimizer=optimizer, seed=seed,
                               compiled=compiled, capture=capture, timer=timer, ids=ids,
                               bus=self.bus)
        self._pool: ThreadPoolExecutor | None = None
        if threads > 1 and len(self.uavs) > 1:
            self._pool = ThreadPoolExecutor(threads, thread_name_prefix="solve")
            for u in self.uavs.values():
                u.agent.defer_solves = True

    def step(self, tick: Tick, heard: Sequence[Message],
             ) -> tuple[list[Message], list[VehicleStep | AgentStep], Problems]:
        """Hear the last tick's messages, take step `tick.k`; what the UAVs said in it."""
        self.bus.deliver(heard)
        acting = [i for i in tick.alive if i in self.uavs]
        for i in acting:
            self.uavs[i].gate.add(tick)
        exchange(self.uavs, acting, self._pool, self._timer, tick)
        problems = self._new_problems(acting, tick.t_s) if self._capture else []
        return self.bus.take(), self._inputs.take(), problems

    def _new_problems(self, acting: Sequence[int], t_s: float) -> Problems:
        """The DMPC subproblems the acting agents solved in the step just taken, in order."""
        found: Problems = []
        for i in acting:
            u = self.uavs[i]
            out = u.agent.last_out
            if u.agent.stats.steps > u.steps_seen and out is not None and out.solved \
                    and out.problem is not None:
                found.append((i, t_s, out.problem))
            u.steps_seen = u.agent.stats.steps
        return found

    def finish(self, heard: Sequence[Message]) -> list[AgentCounters]:
        """Hear the last tick's messages; the UAVs' mesh and radio counters, in scenario
        order."""
        self.bus.deliver(heard)
        self.close()
        return [AgentCounters(i, u.agent.mesh.counters, dict(u.agent.mesh.radio.counters))
                for i, u in self.uavs.items()]

    def close(self) -> None:
        """Stop the solve threads (if any); idempotent."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None


def sim_result(clock: LockstepClock, scenario: Scenario, optimizer: str, seed: int,
               agents: Sequence[AgentCounters], problems: Problems) -> SimResult:
    """The record, the report (the radio counters summed, each agent's mesh counters as
    `up`'s report has them) and the deaths."""
    record = clock.record.build()
    # an uploaded fence's zones count as the scenario's do (formation_core.orders.fenced)
    report = compute_report(record, fenced(scenario, clock.orders_log), optimizer,
                            extra=report_extras(record, seed, [a.radio for a in agents]))
    if clock.orders_log:
        report["missions"] = clock.orders_log
    place = {i: n for n, i in enumerate(scenario.ids)}
    report["agents"] = {str(a.uav): {"mesh": a.mesh}
                        for a in sorted(agents, key=lambda a: place[a.uav])}
    report["deaths"] = [d.as_dict() for d in clock.deaths]
    return SimResult(record=record, report=report, problems=problems)


def convergence_traces(
    problems: list[tuple[int, float, DmpcProblem]], scenario: Scenario, seed: int,
    optimizers: Sequence[str] = ("rqpso", "pso"), max_instances: int = 12,
) -> dict[str, np.ndarray]:
    """Fig. 14: median best-cost-per-iteration over captured instances, per optimiser."""
    from formation_core import dmpc

    cfg = scenario.dmpc
    if not problems:
        return {}
    pick = np.linspace(0, len(problems) - 1, min(max_instances, len(problems))).astype(int)
    out = {}
    for opt in optimizers:
        traces = []
        for j, idx in enumerate(pick):
            _, _, prob = problems[idx]
            sol = dmpc.solve_problem(prob, dmpc.SolverOptions.from_config(cfg, opt),
                                     np.random.default_rng([seed, 7, j]))
            tr = np.where(sol.trace_violation > 0, np.nan, sol.trace_cost)
            traces.append(tr)
        out[opt] = np.nanmedian(np.array(traces), axis=0)
    return out
