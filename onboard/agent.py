"""The onboard agent (companion computer, sysid i / compid 191): one loop, two transports.

Protocol duties, each in one place:
- `VehicleLink`: MAVLink 2 to and from the vehicle's API port (codec: pymavlink), over UDP or
  an in-process :class:`wire.link.MemoryLink` (`sim`).
- `OnboardAgent._handshake`: take control as a ground station would (DO_SET_MODE GUIDED,
  ARM), retried until acknowledged.
- `OnboardAgent._on_message`: telemetry -> own state and simulated time; formation commands
  (COMMAND_LONG MAV_CMD_USER_1, docs/WIRE.md) -> acknowledged events.
- `OnboardAgent.pump`: what is due at the vehicle's simulated time; in lockstep only once the
  clock's tick for the step is in and every plan it names has arrived (`onboard.gate`).
- `OnboardAgent._control_step`: poll the mesh (radio model at the receiver), step
  `formation_core.agent.FormationAgent`, send the setpoint, publish the plan, report the step
  to the clock.
- `OnboardAgent._report`: HEARTBEAT (onboard controller), NAMED_VALUE_INT/FLOAT, STATUSTEXT
  on transitions, so ground stations see the FSM.
All times are the vehicle's simulated time (from its telemetry), so `--speedup` needs no
flag here. `run_agent` is the process (UDP + zenoh); `sim` drives the same `OnboardAgent`
over memory transports (engine/assembly.py).
"""

from __future__ import annotations

import gc
import json
import logging
import math
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from formation_core import dmpc
from formation_core.agent import AgentOutput, FormationAgent, PendingStep, radar_keys
from formation_core.dmpc import DmpcSolution
from formation_core.plan import Plan
from formation_core.radio import RadioModel
from formation_core.scenario import CLOCK_EVENTS, Scenario
from onboard.gate import ClockGate, MemoryGate
from onboard.mesh import Mesh, MeshConfig
from onboard.mesh_hub import MeshHub
from onboard.mission_tell import MissionTeller
from wire.cli import print_line
from wire.commands import COMMAND_BY_EVENT
from wire.link import MemoryLink, UdpLink, parse_url
from wire.lockstep import AgentStep, crash_steps
from wire.mavlink import (
    AUTO,
    FAILSAFE,
    GUIDED,
    MASK_VELOCITY_YAW,
    MAV_CMD_FORMATION,
    Decoder,
    Encoder,
    param_name,
)
from wire.signing import signing_timestamp
from wire.telemetry import (
    FLOAT_NAMES,
    HEARD_ARRAY,
    INT_NAMES,
    PLAN_ARRAY,
    array_chunks,
    format_fsm_text,
)

log = logging.getLogger("onboard.agent")

COMPID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
# telemetry the agent does not read, switched off on its own (API) link to save CPU:
# GLOBAL_POSITION_INT, ATTITUDE, VFR_HUD, SYS_STATUS, GPS_RAW_INT, EXTENDED_SYS_STATE,
# POSITION_TARGET_LOCAL_NED, HOME_POSITION (LOCAL_POSITION_NED and HEARTBEAT stay)
UNUSED_STREAMS = (33, 30, 74, 1, 24, 245, 85, 242)
LOITER_SENSE_RETRY_S = 2.0  # an unconfirmed FS_LOIT_DIR is set again after this (simulated s)
LOITER_SENSE_TRIES = 5  # ... at most this many times for one value


@dataclass(frozen=True)
class AgentConfig:
    uav_id: int
    scenario: Scenario
    mavlink_url: str
    mesh: MeshConfig
    latency_s: float = 0.0
    loss: float = 0.0
    blackouts: tuple = ()
    setpoint_hz: float = 5.0  # simulated; PX4 wants > 2 Hz
    duration_s: float | None = None  # simulated; default: the scenario's
    seed: int | None = None
    optimizer: str | None = None
    log_jsonl: Path | None = None
    lockstep: bool = False  # act on a step only when the clock's tick for it is in
    manifest_grace_s: float = 30.0  # wall: how long to wait for a plan a tick names


class VehicleLink:
    """MAVLink 2 to the vehicle over a UDP or memory link; malformed bytes are dropped and
    counted."""

    def __init__(self, link: UdpLink | MemoryLink, sysid: int, key: bytes | None = None) -> None:
        self.link = link
        # with a key every frame is signed (a vehicle with the key refuses unsigned ones)
        self.encoder = Encoder(sysid, COMPID, key=key)
        self.decoder = Decoder()
        self.vehicle_addr: tuple[str, int] | None = None
        self.sysid = sysid
        self.counters = {"rx": 0, "bad": 0, "tx": 0}

    @classmethod
    def udp(cls, url: str, sysid: int, key: bytes | None = None) -> VehicleLink:
        return cls(UdpLink(parse_url(url), "vehicle"), sysid, key)

    def fileno(self) -> int:
        return self.link.sock.fileno()  # type: ignore[union-attr]

    def wait(self, timeout_s: float, *fds: int) -> None:
        """Block until the link (or one of `fds`) is readable, at most `timeout_s`."""
        select.select([self.fileno(), *fds], [], [], timeout_s)

    def recv(self) -> list[Any]:
        """Every message waiting now (none: an empty list)."""
        out = []
        for data, addr in self.link.recv_batch(256):
            for fr in self.decoder.frames(data):
                m = fr.msg
                if m is None:
                    self.counters["bad"] += 1
                    continue
                self.counters["rx"] += 1
                if m.get_srcSystem() == self.sysid and m.get_srcComponent() == 1:
                    self.vehicle_addr = addr
                out.append(m)
        return out

    def send(self, msg: Any) -> None:
        buf = self.encoder.encode(msg, signing_timestamp(time.time()))
        dest = self.vehicle_addr or self.link.remote
        if dest is not None and self.link.send_to(buf, dest):
            self.counters["tx"] += 1

    def close(self) -> None:
        self.link.close()


@dataclass
class _Telemetry:
    t_s: float | None = None
    state: np.ndarray | None = None  # north, east, speed, heading
    mode: int | None = None
    armed: bool = False
    heartbeats: int = 0


@dataclass
class _Stats:
    steps: int = 0
    deadline_misses: int = 0
    solve_ms: list[float] = field(default_factory=list)
    late_s: list[float] = field(default_factory=list)
    commands: int = 0
    manifest_timeouts: int = 0  # lockstep: a plan a tick named never came (not deterministic)
    loiter_sense_sets: int = 0  # PARAM_SETs of FS_LOIT_DIR sent (its place changed sides)


@dataclass
class _PendingControl:
    """A control step `pump` prepared and left at its DMPC solve (``defer_solves``)."""

    core: PendingStep  # its t_s is the step's, its own the state the step started from
    t_now: float
    inbox: Any
    w0: float
    begin_s: float | None = None  # wall seconds of the part before the solve, when deferred


class OnboardAgent:
    """One agent over given transports (see the module docstring)."""

    def __init__(self, cfg: AgentConfig, link: VehicleLink, mesh: Mesh,
                 gate: ClockGate | MemoryGate | None = None, *,
                 wall: Callable[[], float] = time.monotonic, compiled: bool = True,
                 keep_problem: bool = False) -> None:
        self.cfg = cfg
        sc = cfg.scenario
        self.core = FormationAgent(sc, cfg.uav_id, optimizer=cfg.optimizer, seed=cfg.seed,
                                   compiled=compiled, keep_problem=keep_problem)
        self.radars = radar_keys(sc)
        self.link = link
        self.mesh = mesh
        self.gate = gate
        self.wall = wall
        self.duration_s = cfg.duration_s if cfg.duration_s is not None else sc.duration_s
        home = sc.vehicle(cfg.uav_id)  # the cells it hears until its first steps say
        mesh.listen_from_start(home.north_m, home.east_m)
        if cfg.lockstep:  # its last step (the run's, or its crash's): what is sent from
            # then on no poll of it takes
            ends = [k for k, uav in crash_steps(sc) if uav == cfg.uav_id]
            mesh.end_step = max(min([math.ceil(self.duration_s / sc.dt_s - 1e-9), *ends]) - 1,
                                0)
        self.tel = _Telemetry()
        self.stats = _Stats()
        self.pending_commands: list[str | tuple[str, int]] = []
        # formation commands only: a fault (agent_crash) is done to the agent, not by it, and
        # a mission event comes as an upload would, from the clock
        self.events = sorted((e for e in sc.events if e.event not in CLOCK_EVENTS),
                             key=lambda e: e.t_s)
        self.next_event = 0
        self.next_step_t: float | None = None
        self.last_setpoint_t = -math.inf
        self.last_heartbeat_t = -math.inf
        self.command: tuple[float, float] | None = None  # (speed, heading) being flown
        # FS_LOIT_DIR as last set (the vehicle boots with the scenario's), when, and whether
        # the vehicle's PARAM_VALUE has confirmed it
        self.loiter_sense = sc.vehicle(cfg.uav_id).loiter_direction
        self.loiter_sense_t = -math.inf
        self.loiter_sense_confirmed = True
        self.loiter_sense_tries = 0
        self.last_out: AgentOutput | None = None
        self.handshake_done = False
        self.last_handshake_wall = -math.inf
        self.waiting_since_wall: float | None = None  # lockstep: gate closed since
        self.jsonl: IO[str] | None = None
        self.done = False
        self.stopped_by_clock: int | None = None  # the step the clock counted it gone from
        # `sim` on several cores: pump stops a step at its solve (`pending`), `complete`
        # finishes it, so that the solves of one step's agents run side by side
        self.defer_solves = False
        self.pending: _PendingControl | None = None
        # uploads its vehicle accepted, from the step's tick (issue 29); the mission
        # progress last told the vehicle: (route, waypoints reached, simulated s)
        self.tick_orders: list[tuple[int, Any]] = []
        self.told = MissionTeller(cfg.uav_id)

    def feed(self) -> None:
        """Handle every message the vehicle link has now."""
        for m in self.link.recv():
            self._on_message(m)

    def pump(self) -> bool:
        """Do what is due at the vehicle's simulated time; True once the run is over."""
        if self.done:
            return True
        if self.pending is not None:
            return False  # a step waits for its solve (`complete`)
        cfg = self.cfg
        sc = cfg.scenario
        # take GUIDED only with a command to stream: entering it starts the vehicle's
        # setpoint-loss clock, and the first step is the slowest
        if not self.handshake_done and self.command is not None:
            self._handshake()
        t = self.tel.t_s
        if t is None or self.tel.state is None:
            return False
        if t >= self.duration_s:
            self._skip_past(t)  # steps due before the end that never ran
            self.done = True
            return True
        if self.next_step_t is None:
            self.next_step_t = math.ceil(t / sc.dt_s - 1e-9) * sc.dt_s
        if t >= self.next_step_t and self._gate_open():
            self._control_step(self.next_step_t, t)
            if self.pending is not None:
                return False  # `complete` finishes the step (and this pump)
        self._between_steps(t)
        return False

    def _between_steps(self, t: float) -> None:
        cfg = self.cfg
        if self.gate is None:
            # free-running: hold the setpoint alive between steps. Never in lockstep, where
            # simulated time stands still between steps and one setpoint per step is the
            # step's (the vehicle tells the clock it applied it)
            since_sp = t - self.last_setpoint_t
            if self.command is not None and since_sp >= 1.0 / cfg.setpoint_hz:
                self._send_setpoint(t)
        if t - self.last_heartbeat_t >= 1.0:
            self._heartbeat(t)

    def complete(self, solution: DmpcSolution | None, solve_s: float) -> None:
        """Finish the step `pump` left at its solve (``defer_solves``): `solution` is
        ``self.core.solve_pending(self.pending.core)``, solved `solve_s` wall seconds."""
        p = self.pending
        if p is None:
            raise RuntimeError(f"agent {self.cfg.uav_id}: no step is waiting for its solve")
        self.pending = None
        self._finish_control(p, solution, solve_s)
        self._between_steps(p.t_now)

    def _gate_open(self) -> bool:
        """Lockstep: the tick of this step is in and every plan it names has arrived."""
        if self.gate is None or self.next_step_t is None:
            return True
        k = round(self.next_step_t / self.cfg.scenario.dt_s)
        tick = self.gate.tick(k)
        if tick is None:
            return False
        if self.cfg.uav_id not in tick.alive:
            # the clock counts this agent gone (the scenario's agent_crash, or a hang it gave
            # up on): it stops, as a crashed companion computer would; its vehicle flies on
            log.warning("agent %d: the clock counts me gone from step %d: stopping",
                        self.cfg.uav_id, k)
            self.stopped_by_clock = k
            self.done = True
            # from the step before on it hears nothing (Mesh.hears): what came before it
            # stopped is a race in `up`, and `sim`'s bus would go on handing it plans
            self.mesh.end_step = k - 1 if self.mesh.end_step is None else min(
                self.mesh.end_step, k - 1)
            return False
        # what it hears of what the tick names (the cells of step k - 1, wire/cells.py)
        def hears(cell: Any) -> bool:
            return self.mesh.hears(cell, k - 1)

        missing: list[Any] = list(self.mesh.missing(tick.heard_plans(hears)))
        if k > 0:  # and every vehicle's position broadcast of the step before it hears
            missing += [("broadcast", v) for v in
                        self.mesh.missing_traffic(tick.heard_vehicles(hears), k - 1)]
        if missing:
            now = self.wall()
            if self.waiting_since_wall is None or not self.mesh.linked():
                self.waiting_since_wall = now  # a router outage is waited out, not timed
            if now - self.waiting_since_wall < self.cfg.manifest_grace_s:
                return False
            self.stats.manifest_timeouts += 1
            log.warning("agent %d: step %d: plans %s never came, going on without them",
                        self.cfg.uav_id, k, missing)
        self.waiting_since_wall = None
        self.mesh.set_alive(tick.alive)
        self.tick_orders = [(t, rows) for u, t, rows in tick.orders if u == self.cfg.uav_id]
        return True

    def summary(self) -> dict[str, Any]:
        s = self.stats
        out = {"agent": self.cfg.uav_id, "steps": s.steps, "deadline_misses": s.deadline_misses,
               "solve_ms_p50": float(np.median(s.solve_ms)) if s.solve_ms else None,
               "solve_ms_p95": float(np.percentile(s.solve_ms, 95)) if s.solve_ms else None,
               "late_s_p50": float(np.median(s.late_s)) if s.late_s else None,
               "late_s_max": float(np.max(s.late_s)) if s.late_s else None,
               "mesh": self.mesh.counters, "link": self.link.counters,
               "radio": self.mesh.radio.counters}
        if self.gate is not None:
            out["lockstep"] = {**self.gate.counters, "manifest_timeouts": s.manifest_timeouts,
                               "stopped_by_clock_at_step": self.stopped_by_clock}
        return out

    # ------------------------------------------------------------------ MAVLink in

    def _on_message(self, m: Any) -> None:
        src, comp = m.get_srcSystem(), m.get_srcComponent()
        kind = m.get_type()
        if src == self.cfg.uav_id and comp == 1:
            if kind == "HEARTBEAT":
                self.tel.mode = int(m.custom_mode)
                self.tel.armed = bool(m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
                self.tel.heartbeats += 1
                if self.handshake_done and self.tel.mode not in (GUIDED, FAILSAFE, AUTO):
                    self.handshake_done = False  # someone took GUIDED away: ask again
            elif kind == "LOCAL_POSITION_NED":
                self.tel.t_s = m.time_boot_ms / 1000.0
                speed = math.hypot(m.vx, m.vy)
                heading = math.atan2(m.vy, m.vx)
                self.tel.state = np.array([m.x, m.y, speed, heading])
            elif (kind == "PARAM_VALUE" and not self.loiter_sense_confirmed
                  and param_name(m.param_id) == "FS_LOIT_DIR"
                  and (m.param_value < 0) == (self.loiter_sense < 0)):
                self.loiter_sense_confirmed = True  # an outstanding set took (only that)
            elif (kind == "COMMAND_ACK" and m.command == mavlink2.MAV_CMD_DO_SET_MODE
                  and m.result == mavlink2.MAV_RESULT_ACCEPTED):
                self.handshake_done = True
                log.info("agent %d: vehicle in GUIDED", self.cfg.uav_id)
                self._send_setpoint(self.tel.t_s or 0.0)  # its failsafe clock runs now
                for msgid in UNUSED_STREAMS:
                    self.link.send(mavlink2.MAVLink_command_long_message(
                        self.cfg.uav_id, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msgid, -1,
                        0, 0, 0, 0, 0))
        if kind == "COMMAND_LONG" and m.command == MAV_CMD_FORMATION and m.target_system in (
            0, self.cfg.uav_id) and m.target_component in (0, COMPID):
            self._formation_command(m)

    def _formation_command(self, m: Any) -> None:
        event = round(m.param1)
        name = COMMAND_BY_EVENT.get(event)
        result = mavlink2.MAV_RESULT_ACCEPTED
        if name is None:
            result = mavlink2.MAV_RESULT_DENIED
            self._statustext(f"formation command: unknown event {m.param1:g}",
                             mavlink2.MAV_SEVERITY_WARNING)
        elif name in ("leave", "join"):
            uid = round(m.param2)
            if uid not in self.cfg.scenario.ids:
                result = mavlink2.MAV_RESULT_DENIED
                self._statustext(f"formation command: no UAV {uid}",
                                 mavlink2.MAV_SEVERITY_WARNING)
            else:
                self.pending_commands.append((name, uid))
        else:
            self.pending_commands.append(name)
        self.stats.commands += 1
        self.link.send(mavlink2.MAVLink_command_ack_message(
            MAV_CMD_FORMATION, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))

    def _handshake(self) -> None:
        now = self.wall()
        if now - self.last_handshake_wall < 0.5 or self.tel.heartbeats == 0:
            return
        self.last_handshake_wall = now
        i = self.cfg.uav_id
        self.link.send(mavlink2.MAVLink_command_long_message(
            i, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        self.link.send(mavlink2.MAVLink_command_long_message(
            i, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            GUIDED, 0, 0, 0, 0, 0))

    # ------------------------------------------------------------------ control

    def _control_step(self, t_step: float, t_now: float) -> None:
        state = self.tel.state
        if state is None:
            return
        mesh = self.mesh
        commands = self.pending_commands
        self.pending_commands = []
        events = self.events
        while self.next_event < len(events) and events[self.next_event].t_s <= t_step + 1e-9:
            e = self.events[self.next_event]
            commands.append(e.event if e.id is None or e.event not in ("leave", "join")
                            else (e.event, e.id))
            self.next_event += 1
        if self.gate is None:
            # refresh the held setpoint first: the vehicle's setpoint-loss clock must not
            # run through this step's solve as well as through the wait before it
            self._send_setpoint(t_now)
        inbox = mesh.poll(t_step, (float(state[0]), float(state[1])))
        plans = {k: rp.plan for k, rp in inbox.plans.items()}
        w0 = self.wall()
        # liveliness gives fast leaves (a dead agent's token goes with its session); the
        # gossip table keeps members that are alive but beyond radio range. In lockstep
        # `alive` is the clock's (set on the mesh from the tick)
        traffic = {u: (vs.t_s, vs.state, vs.loiter) for u, vs in inbox.traffic.items()}
        orders, self.tick_orders = self.tick_orders, []
        core = self.core.begin_step(t_step, state, plans, alive=inbox.alive,
                                    commands=commands, traffic=traffic, orders=orders)
        for _, exc in self.core.refused_orders:
            self._statustext(f"mission refused: {exc}", mavlink2.MAV_SEVERITY_WARNING)
        pending = _PendingControl(core=core, t_now=t_now, inbox=inbox, w0=w0)
        if self.defer_solves:
            pending.begin_s = self.wall() - w0
            self.pending = pending
            return
        self._finish_control(pending, self.core.solve_pending(core), 0.0)

    def _finish_control(self, p: _PendingControl, solution: DmpcSolution | None,
                        solve_s: float) -> None:
        sc = self.cfg.scenario
        mesh = self.mesh
        t_step, t_now, inbox = p.core.t_s, p.t_now, p.inbox
        w1 = self.wall()
        out = self.core.finish_step(p.core, solution)
        # the step's compute: all of it in one go, or its three parts when deferred
        solve_ms = ((self.wall() - p.w0) if p.begin_s is None
                    else p.begin_s + solve_s + (self.wall() - w1)) * 1000.0
        self.command = (float(out.command[0]), float(out.command[1]))
        self._set_loiter_sense(out.loiter_sense, t_step)  # before the setpoint: a vehicle
        # that applies this step's setpoint has this step's sense
        self._send_setpoint(t_step if self.gate is not None else t_now)
        if self.handshake_done:
            self.told.tell(self.link, self.core.mission_progress(t_step), t_step)
        # CLOCK_MONOTONIC is one clock for every process of a machine, as is the mesh's
        # rx_monotonic_s: the jsonl's pub_mono_s and rx give publish -> receive latency
        pub_mono_s = time.monotonic()
        cell = mesh.publish(out.plan)
        k = round(t_step / sc.dt_s)
        # the cells it hears two steps on, from where it is (before the report: the
        # subscriptions reach the router before the clock can release those steps)
        mesh.listen(k, float(p.core.own[0]), float(p.core.own[1]))
        ref = self.core.reference(out.view).at(t_step)  # the virtual leader
        # deadline = one control period: step k's setpoint must leave before step k+1 is due.
        # The vehicle's clock moved on while this step ran: read what it sent meanwhile, so
        # the lateness is that of the setpoint's departure, solve time included
        self.feed()
        late_s = (self.tel.t_s or t_now) - t_step
        if late_s > sc.dt_s:
            self.stats.deadline_misses += 1
        if self.gate is not None:
            # last: once the clock has it, the vehicle may move on to the next step
            self.gate.report(AgentStep(
                uav=self.cfg.uav_id, k=k, seq=out.plan.seq, t_s=t_step,
                command=self.command, desired=tuple(map(float, out.desired)),  # type: ignore[arg-type]
                fsm=out.view.state, jammers=out.view.jammers,
                transitions=tuple((s.from_state, s.to_state, s.event) for s in out.steps),
                solved=out.solved, cost=float(out.cost), violation=float(out.violation),
                solve_ms=solve_ms, reference=tuple(map(float, ref)),  # type: ignore[arg-type]
                heard=len(inbox.plans), formation_cost=float(out.formation_cost), cell=cell,
                plan=plan_points_of(out.plan), heard_ids=tuple(sorted(inbox.plans))))
        self.stats.late_s.append(late_s)
        self.stats.steps += 1
        if out.solved:
            self.stats.solve_ms.append(solve_ms)
        self.last_out = out
        self._report(out, t_step, solve_ms, ref, sorted(inbox.plans))
        # next step: the following multiple of dt; skip steps that are already past
        self.next_step_t = t_step + sc.dt_s
        self._skip_past(self.tel.t_s or t_now)
        if self.jsonl is not None:
            self.jsonl.write(json.dumps({
                "t_s": t_step, "state": [float(x) for x in p.core.own],
                "command": list(self.command), "fsm": out.view.state, "epoch": out.view.epoch,
                "jammers": out.view.jammers, "solve_ms": solve_ms, "late_s": late_s,
                "heard": sorted(inbox.plans), "members": sorted(out.view.members),
                "steps": [(s.from_state, s.to_state, s.event) for s in out.steps],
                "seq": out.plan.seq, "pub_mono_s": pub_mono_s,
                "rx": {str(k): [rp.plan.seq, rp.rx_monotonic_s]
                       for k, rp in sorted(inbox.plans.items()) if k in inbox.updated},
            }) + "\n")

    def _skip_past(self, t_s: float) -> None:
        """Steps due before `t_s` whose own deadline has passed too are skipped and counted
        as misses; the next step is then the latest one still due."""
        dt = self.cfg.scenario.dt_s
        if self.next_step_t is not None and t_s >= self.next_step_t + dt:
            missed = int((t_s - self.next_step_t) // dt)
            self.stats.deadline_misses += missed
            self.next_step_t += missed * dt

    def _set_loiter_sense(self, sense: int | None, t_s: float) -> None:
        """FS_LOIT_DIR follows the UAV's place (`FormationAgent.failsafe_sense`, which the
        others predict a vehicle whose agent is gone by): PARAM_SET when it changes, again
        every LOITER_SENSE_RETRY_S of simulated time until a PARAM_VALUE confirms it (the
        parameter protocol's retry, at most LOITER_SENSE_TRIES sends for one value); only the
        echo of an outstanding set confirms it, so a value someone else sets later is left
        alone."""
        if sense is None or not self.handshake_done:
            return
        if sense == self.loiter_sense:
            if (self.loiter_sense_confirmed or t_s - self.loiter_sense_t < LOITER_SENSE_RETRY_S
                    or self.loiter_sense_tries >= LOITER_SENSE_TRIES):
                return
        else:
            self.loiter_sense_tries = 0
        self.link.send(mavlink2.MAVLink_param_set_message(
            self.cfg.uav_id, 1, b"FS_LOIT_DIR", float(sense), mavlink2.MAV_PARAM_TYPE_INT32))
        self.loiter_sense, self.loiter_sense_t = sense, t_s
        self.loiter_sense_confirmed = False
        self.loiter_sense_tries += 1
        self.stats.loiter_sense_sets += 1

    def _send_setpoint(self, t_s: float) -> None:
        if self.command is None or not self.handshake_done:
            return  # outside GUIDED the vehicle would only refuse it
        speed, heading = self.command
        self.link.send(mavlink2.MAVLink_set_position_target_local_ned_message(
            round(t_s * 1000) & 0xFFFFFFFF, self.cfg.uav_id, 1, mavlink2.MAV_FRAME_LOCAL_NED,
            MASK_VELOCITY_YAW, 0, 0, 0, speed * math.cos(heading), speed * math.sin(heading),
            0, 0, 0, 0, float(math.remainder(heading, 2 * math.pi)), 0))
        self.last_setpoint_t = t_s

    # ------------------------------------------------------------------ reporting

    def _heartbeat(self, t_s: float) -> None:
        state = self.core.view.state
        self.link.send(mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, state,
            mavlink2.MAV_STATE_ACTIVE, 3))
        self.last_heartbeat_t = t_s

    def _statustext(self, text: str, severity: int) -> None:
        self.link.send(mavlink2.MAVLink_statustext_message(severity, text.encode()[:50]))

    def _report(self, out: AgentOutput, t_s: float, solve_ms: float, ref: Any,
                heard: list[int]) -> None:
        link = self.link
        ms = round(t_s * 1000) & 0xFFFFFFFF
        view = out.view
        role = 0
        for k, key in enumerate(self.radars):
            if view.jammer_of(key) == self.cfg.uav_id:
                role |= 1 << k
        jam = 0  # every radar's jammer id, 8 bits each: the formation's roles as this UAV sees them
        for k, key in enumerate(self.radars[:4]):
            jam |= (view.jammer_of(key) or 0) << (8 * k)
        slot = view.slot_of(self.cfg.uav_id)
        ints = (view.state, view.epoch, role, jam, -1 if slot is None else slot,
                len(view.members), self.stats.deadline_misses)
        for name, value in zip(INT_NAMES, ints, strict=True):
            link.send(mavlink2.MAVLink_named_value_int_message(ms, name.encode(), int(value)))
        des = out.desired
        floats = (solve_ms, out.cost, out.violation, out.command[0], math.degrees(out.command[1]),
                  des[0], des[1], ref[0], ref[1], out.formation_cost)
        for name, value in zip(FLOAT_NAMES, floats, strict=True):
            link.send(mavlink2.MAVLink_named_value_float_message(ms, name.encode(), float(value)))
        # the plan as published (for the ground station's map) and whose plans it holds
        points = plan_points_of(out.plan)
        usec = round(t_s * 1e6)
        for name, values in ((PLAN_ARRAY, [float(x) for p in points for x in p]),
                             (HEARD_ARRAY, [float(u) for u in heard])):
            for array_id, data in array_chunks(values):
                link.send(mavlink2.MAVLink_debug_float_array_message(
                    usec, name.encode(), array_id, data))
        for st in out.steps:
            self._statustext(format_fsm_text(st.from_state, st.to_state, st.event, t_s),
                             mavlink2.MAV_SEVERITY_NOTICE)


def plan_points_of(plan: Plan) -> tuple[tuple[float, float], ...]:
    """A published plan's (north_m, east_m) points, step 0 (its own state) first."""
    return ((float(plan.state0[0]), float(plan.state0[1])),
            *((float(s[0]), float(s[1])) for s in plan.states))


def radio_model(cfg: AgentConfig) -> RadioModel:
    """The agent's receiver-side radio model (its seed: the agent's, else the scenario's)."""
    sc = cfg.scenario
    return RadioModel(sc.formation.d_com_m, cfg.latency_s, cfg.loss, cfg.blackouts,
                      seed=sc.seed if cfg.seed is None else cfg.seed)


def run_agent(cfg: AgentConfig, stop: threading.Event, hub: MeshHub | None = None,
              signing_key: bytes | None = None) -> int:
    """The agent process: UDP to its vehicle, zenoh to the others (and to the clock in
    lockstep), until the scenario's end or `stop`. Prints its summary as one JSON line.
    `hub`: the process's zenoh session, shared with its other agents (None: its own);
    `signing_key`: MAVLink 2 signing of everything it sends its vehicle."""
    sc = cfg.scenario
    warmup(sc)
    # the ~140k objects of the imports and the solver never die: out of the collector's
    # reach, a full collection costs ~0 instead of ~30 ms (at 10x, 0.3 s simulated, in
    # every agent at about the same moment)
    gc.freeze()
    radio = radio_model(cfg)
    link = VehicleLink.udp(cfg.mavlink_url, cfg.uav_id, signing_key)
    jsonl = None
    if cfg.log_jsonl is not None:
        # line-buffered: a killed agent's log still holds its last step
        jsonl = cfg.log_jsonl.open("w", encoding="utf-8", buffering=1)
    gate: ClockGate | None = None
    own_hub = hub is None
    try:
        if hub is None:
            hub = MeshHub(cfg.mesh).open()
        with Mesh(cfg.mesh, radio, transport=hub) as mesh:
            if cfg.lockstep:
                gate = ClockGate(hub, cfg.mesh.formation_id, cfg.uav_id)
            agent = OnboardAgent(cfg, link, mesh, gate)
            agent.jsonl = jsonl
            log.info("agent %d: mesh open, waiting for vehicle on %s%s", cfg.uav_id,
                     cfg.mavlink_url, " (lockstep)" if cfg.lockstep else "")
            # readiness for whoever started us: the token is declared, the link is bound
            print_line({"ready": "agent", "id": cfg.uav_id})
            while not stop.is_set():
                link.wait(0.05, mesh.wake_fd)
                mesh.clear_wake()
                agent.feed()
                if agent.pump():
                    break
            # the process's hub, shared with its other agents (the same counters in each)
            print_line({**agent.summary(), "mesh_hub": hub.snapshot()})
            if gate is not None:
                gate.close()
    finally:
        link.close()
        if jsonl is not None:
            jsonl.close()
        if own_hub and hub is not None:
            hub.close()
    return 0


def warmup(scenario: Scenario) -> None:
    """Compile (or load from numba's cache) the solver before the first control step."""
    n = scenario.dmpc.horizon
    from formation_core.vehicle import VehicleParams

    vp = VehicleParams.from_limits(scenario.limits, scenario.dt_s)
    x0 = np.array([0.0, 0.0, (vp.v_min_mps + vp.v_max_mps) / 2, 0.0])
    prob = dmpc.DmpcProblem(
        x0=x0, desired=np.tile(x0, (n, 1)), vehicle=vp,
        weights=dmpc.DmpcWeights(1e-4, 1e-3, 1.0, 1.0),
        neighbours=np.zeros((1, n, 2)) + 5000.0, neighbour_component=np.zeros((1, n), np.int64),
        d_safe_m=100.0, d_com_m=1e5, margin_m=0.0, comm_mode=2,
    )
    rng = np.random.default_rng(0)
    sol = dmpc.solve(prob, scenario.dmpc.optimizer, rng, 4, 2)
    # a warm-started solve is another specialisation of the compiled solver (every step
    # after the first): load it now too, not at t = 1 when every agent would at once
    dmpc.solve(prob, scenario.dmpc.optimizer, rng, 4, 2,
               warm_start=dmpc.shift_warm_start(sol.u, n))
