"""The lockstep clock's logic (pure): who is waited for, when a step is complete, the record.

:class:`LockstepClock` is fed the participants' messages (wire/lockstep.py) and deaths and
says which tick to publish. The `formation-sitl clock` process runs it over zenoh; `sim` runs
it in memory, so both release steps, count the living and build the run record alike.

Step k is complete when, for every UAV whose vehicle is alive, the vehicle reported t_k and,
if its agent is alive too (and k is not the last sample), the agent reported step k and the
vehicle applied the setpoint the agent stamped with t_k. A dead agent is not waited for; its
vehicle flies on (its setpoint-loss failsafe runs in simulated time). A dead vehicle takes
its UAV out: its agent cannot act any more.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from formation_core.jamming import radar_keys
from formation_core.metrics import views_agree
from formation_core.mission import MissionError
from formation_core.orders import FENCE, fence_zones
from formation_core.record import RunRecord, Transition
from formation_core.scenario import Scenario
from wire.cells import Cell, CellGrid
from wire.lockstep import AgentStep, Order, Tick, VehicleStep, crash_steps

__all__ = ["Death", "LockstepClock", "RecordBuilder"]

ORDERS_BUDGET = 32768  # bytes of uploads in one tick (JSON), wire.lockstep.MAX_BYTES / 2


def _size(order: Order) -> int:
    return len(json.dumps(order))


@dataclass(frozen=True)
class Death:
    uav: int
    kind: str  # "agent" | "vehicle"
    k: int  # the step it was seen in
    t_s: float
    reason: str  # "liveliness" | "hang" | "exit" | "agent_crash" (a scenario event)

    def as_dict(self) -> dict[str, object]:
        return {"uav": self.uav, "process": f"{self.kind}{self.uav}", "k": self.k,
                "at_sim_s": self.t_s, "reason": self.reason}


@dataclass
class RecordBuilder:
    """Fills a :class:`RunRecord` step by step from vehicle states and agent reports."""

    scenario: Scenario
    _rows: list[tuple[dict[int, Sequence[float]], dict[int, AgentStep]]] = field(
        default_factory=list)

    def add(self, states: Mapping[int, Sequence[float]], agents: Mapping[int, AgentStep]) -> None:
        self._rows.append((dict(states), dict(agents)))

    def __len__(self) -> int:
        return len(self._rows)

    def build(self) -> RunRecord:
        sc = self.scenario
        ids = list(sc.ids)
        col = {i: c for c, i in enumerate(ids)}
        radars = radar_keys(sc)
        T, n = len(self._rows), len(ids)
        states = np.full((T, n, 4), np.nan)
        commands = np.full((T, n, 2), np.nan)
        desired = np.full((T, n, 4), np.nan)
        fsm = np.zeros((T, n), dtype=np.int64)
        jam = np.zeros((T, len(radars)), dtype=np.int64)
        agree = np.ones(T, dtype=bool)
        alive = np.zeros((T, n), dtype=bool)  # in the air: the vehicle reported its state
        acting = np.zeros((T, n), dtype=bool)  # its agent acted: a member
        reference = np.full((T, 4), np.nan)
        solve_ms: list[float] = []
        solve_cost: list[float] = []
        solve_viol: list[float] = []
        fcost = np.full((T, n), np.nan)
        step_ms = np.full((T, n), np.nan)
        # the longest plan any agent put (a plan is N + 1 points; NaN-padded)
        width = max((len(a.plan) for _, ag in self._rows for a in ag.values()), default=0)
        plans = np.full((T, n, width, 2), np.nan)
        heard = np.zeros((T, n, n), dtype=bool)
        transitions: list[Transition] = []
        for k, (st, ag) in enumerate(self._rows):
            for i, x in st.items():
                states[k, col[i]] = x
                alive[k, col[i]] = True
            last = k == T - 1 and not ag
            if last:  # the last sample: states only, labels carried forward
                if k > 0:
                    fsm[k], jam[k], acting[k] = fsm[k - 1], jam[k - 1], acting[k - 1]
                continue
            for i in ids:
                a = ag.get(i)
                if a is None:
                    continue
                c = col[i]
                acting[k, c] = True
                commands[k, c] = a.command
                desired[k, c] = a.desired
                fsm[k, c] = a.fsm
                step_ms[k, c] = a.solve_ms
                if a.plan:
                    plans[k, c, :len(a.plan)] = a.plan
                heard[k, c, [col[h] for h in a.heard_ids if h in col]] = True
                if a.solved:
                    solve_ms.append(a.solve_ms)
                    solve_cost.append(a.cost)
                    solve_viol.append(a.violation)
                    fcost[k, c] = a.formation_cost
                for f, to, ev in a.transitions:
                    transitions.append(Transition(a.t_s, i, f, to, ev))
            live = [ag[i] for i in ids if i in ag]
            if live:
                lead = live[0]
                roles = dict(lead.jammers)
                jam[k] = [roles.get(r, 0) for r in radars]
                reference[k] = lead.reference
                agree[k] = views_agree([a.fsm for a in live],
                                       [[dict(a.jammers).get(r, 0) for r in radars] for a in live])
        return RunRecord(
            t_s=np.arange(T) * sc.dt_s, ids=np.array(ids), states=states, commands=commands,
            desired=desired, fsm_state=fsm, jammer=jam, agree=agree, alive=alive,
            solve_ms=solve_ms, solve_cost=solve_cost, solve_violation=solve_viol,
            transitions=transitions, reference=reference, acting=acting, formation_cost=fcost,
            plans=plans, heard=heard, step_solve_ms=step_ms,
        )


class LockstepClock:
    """Releases steps 0..steps (the last one is a sample only: no agent acts on it)."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.ids = list(scenario.ids)
        self.dt_s = scenario.dt_s
        self.last_k = scenario.steps
        self.k = 0
        self.deaths: list[Death] = []
        self.dead_agents: set[int] = set()
        self.dead_vehicles: set[int] = set()
        self._vehicle: dict[int, VehicleStep] = {}
        self._agent: dict[int, AgentStep] = {}
        self._manifest: tuple[tuple[int, int], ...] = ()
        self._plan_cells: tuple[Cell, ...] = ()
        self._broadcast: tuple[int, ...] = ()
        self._vehicle_cells: tuple[Cell, ...] = ()
        self.grid = CellGrid.of(scenario)  # the vehicles' cells, as they put their steps
        self._view: tuple[tuple[int, int, int], ...] = ()
        self.record = RecordBuilder(scenario)
        self.counters = {"stale": 0, "unknown": 0, "late_dead": 0}
        self.done = False
        # the journal's ears (clock/journal.py): each completed step's messages, each death
        self.on_step: Callable[[int, list[VehicleStep], list[AgentStep]], None] | None = None
        self.on_death: Callable[[Death], None] | None = None
        self.resend = 0  # Tick.resend: changed by the clock process to have reports put again
        # the scenario's agent_crash events, enacted here so that `sim` and lockstep `up`
        # lose the agent at the same step: gone from the tick of the first step at or after
        # t_s (the rule of the agents' own events); the agent stops when it sees that tick
        self._crashes = crash_steps(scenario)
        self._enact_crashes()
        # uploads (issue 29): what the vehicles accepted in step k goes to their agents with
        # tick k+1, a scenario's mission event with the tick of the first step at or after
        # its t_s; `orders_log` is the run's record of them ({t_s, k, uav, type, items})
        self._orders: tuple[Order, ...] = ()
        self._waiting: list[Order] = []
        self._scripted = sorted(
            (max(math.ceil(e.t_s / self.dt_s - 1e-9), 0), int(e.id), e.items)
            for e in scenario.events if e.event == "mission" and e.id is not None)
        self.orders_log: list[dict[str, object]] = []
        self._take_orders(())

    def _enact_crashes(self) -> None:
        while self._crashes and self._crashes[0][0] <= self.k:
            self.mark_dead(self._crashes.pop(0)[1], "agent", "agent_crash")

    @property
    def t_s(self) -> float:
        return self.k * self.dt_s

    def alive_agents(self) -> tuple[int, ...]:
        return tuple(i for i in self.ids if i not in self.dead_agents)

    def tick(self, done: bool = False) -> Tick:
        """The tick releasing the current step (`done`: the run's record is whole, the
        participants may leave)."""
        return Tick(k=self.k, t_s=self.t_s, alive=self.alive_agents(), plans=self._manifest,
                    end=self.k >= self.last_k or done, view=self._view,
                    vehicles=self._broadcast, plan_cells=self._plan_cells,
                    vehicle_cells=self._vehicle_cells, resend=self.resend, done=done,
                    orders=self._orders)

    def _take_orders(self, uploaded: Sequence[Order]) -> None:
        """The orders of the current step's tick: the uploads of the step before, then the
        scenario's mission events due now."""
        self._waiting += uploaded
        while self._scripted and self._scripted[0][0] <= self.k:
            _, uav, items = self._scripted.pop(0)
            self._waiting.append((uav, 0, items))
        # a tick carries ORDERS_BUDGET bytes of them at most (it must stay a payload of
        # 64 KiB): the rest wait for the next ticks, in order
        orders: list[Order] = []
        size = 0
        while self._waiting and (not orders or size + _size(self._waiting[0]) <= ORDERS_BUDGET):
            size += _size(self._waiting[0])
            orders.append(self._waiting.pop(0))
        self._orders = tuple(orders)
        for u, t, rows in orders:
            entry: dict[str, object] = {"t_s": self.t_s, "k": self.k, "uav": u, "type": t,
                                        "items": [list(r) for r in rows]}
            if t == FENCE:  # the zones it is (as the agents fly them)
                try:
                    entry["zones"] = [{"north_m": n, "east_m": e, "radius_m": r}
                                      for n, e, r in fence_zones(self.scenario, rows)]
                except MissionError as exc:
                    entry["refused"] = str(exc)
            self.orders_log.append(entry)

    # ------------------------------------------------------------------ input

    def on_vehicle(self, vs: VehicleStep) -> None:
        self._take(vs, self.dead_vehicles, self._vehicle)

    def on_agent(self, a: AgentStep) -> None:
        self._take(a, self.dead_agents, self._agent)

    def _take(self, msg: VehicleStep | AgentStep, dead: set[int], into: dict) -> None:
        """Keep a report of the current step from a live participant; count the others."""
        if msg.uav not in self.ids:
            self.counters["unknown"] += 1
        elif msg.k != self.k or msg.uav in dead:
            self.counters["stale"] += 1
        else:
            into[msg.uav] = msg

    def mark_dead(self, uav: int, kind: str, reason: str) -> None:
        """An agent or a vehicle is gone (seen in the current step). A vehicle takes its
        agent with it."""
        if uav not in self.ids or self.done:
            return
        if self.k >= self.last_k and (kind == "agent" or uav in self._vehicle):
            return  # the run's end: agents stop on the last sample, vehicles after it
        kinds = ("agent",) if kind == "agent" else ("vehicle", "agent")
        for what in kinds:
            dead = self.dead_agents if what == "agent" else self.dead_vehicles
            if uav in dead:
                continue
            dead.add(uav)
            self.deaths.append(Death(uav, what, self.k, self.t_s, reason))
            if self.on_death is not None:
                self.on_death(self.deaths[-1])

    # ------------------------------------------------------------------ progress

    def waiting_for(self) -> list[tuple[str, int]]:
        """What the current step still waits for: ("vehicle"|"agent"|"setpoint", uav)."""
        out: list[tuple[str, int]] = []
        acting = self.k < self.last_k
        for i in self.ids:
            if i in self.dead_vehicles:
                continue
            vs = self._vehicle.get(i)
            if vs is None:
                out.append(("vehicle", i))
                continue
            if not acting or i in self.dead_agents:
                continue
            if i not in self._agent:
                out.append(("agent", i))
            elif vs.applied < self.k:
                out.append(("setpoint", i))
        return out

    def complete(self) -> bool:
        return not self.done and not self.waiting_for()

    def advance(self) -> Tick | None:
        """Record the completed step and move to the next; its tick, or None at the end."""
        states = {i: v.state for i, v in self._vehicle.items()}
        agents = {i: a for i, a in self._agent.items() if i not in self.dead_agents}
        if self.on_step is not None:
            self.on_step(self.k, [self._vehicle[i] for i in sorted(self._vehicle)],
                         [agents[i] for i in sorted(agents)])
        self.record.add(states, agents)
        self._manifest = tuple(sorted((i, a.seq) for i, a in agents.items()))
        self._plan_cells = tuple(agents[i].cell for i, _ in self._manifest)
        self._broadcast = tuple(sorted(states))  # vehicles that said where they were
        self._vehicle_cells = tuple(self.grid.cell(states[i][0], states[i][1])
                                    for i in self._broadcast)
        self._view = tuple((i, a.fsm, a.heard) for i, a in sorted(agents.items()))
        # an upload is the vehicle's only for its own UAV
        uploaded = [o for i in sorted(self._vehicle) for o in self._vehicle[i].orders
                    if o[0] == i]
        self._vehicle, self._agent = {}, {}
        if self.k >= self.last_k or self.dead_vehicles >= set(self.ids):
            self.done = True  # the scenario's end, or no vehicle is left to fly it
            return None
        self.k += 1
        self._enact_crashes()
        self._take_orders(uploaded)
        return self.tick()

    def summary(self) -> dict[str, object]:
        return {"steps": self.k, "last_k": self.last_k, "done": self.done,
                "ended_early": self.done and self.k < self.last_k,
                "deaths": [d.as_dict() for d in self.deaths], "counters": dict(self.counters),
                "t_s": self.t_s}
