"""The onboard agent process (companion computer, sysid i / compid 191).

Protocol duties, each in one place:
- `VehicleLink`: MAVLink 2 to and from the vehicle's API port (codec: pymavlink).
- `OnboardAgent._handshake`: take control as a ground station would (DO_SET_MODE GUIDED,
  ARM), retried until acknowledged.
- `OnboardAgent._on_message`: telemetry -> own state and simulated time; formation commands
  (COMMAND_LONG MAV_CMD_USER_1, docs/WIRE.md) -> acknowledged events.
- `OnboardAgent._control_step`: every dt of simulated time, poll the mesh (radio model at
  the receiver), step `formation_core.agent.FormationAgent`, send the setpoint, publish
  the plan.
- `OnboardAgent._report`: HEARTBEAT (onboard controller), NAMED_VALUE_INT/FLOAT, STATUSTEXT
  on transitions, so ground stations see the FSM.
All times are the vehicle's simulated time (from its telemetry), so `--speedup` needs no
flag here.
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
from formation_core.agent import AgentOutput, FormationAgent, radar_keys
from formation_core.plan import STATE_NAMES
from formation_core.scenario import Scenario
from onboard.mesh import Mesh, MeshConfig
from onboard.radio import RadioModel
from vehicle_sim.link import UdpLink, parse_url

log = logging.getLogger("onboard.agent")

COMPID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
MAV_CMD_FORMATION = 31010  # MAV_CMD_USER_1: formation commands (docs/WIRE.md)
GUIDED, FAILSAFE = 15, 9  # vehicle custom_mode (docs/WIRE.md)
MASK_VELOCITY_YAW = 2503
# telemetry the agent does not read, switched off on its own (API) link to save CPU:
# GLOBAL_POSITION_INT, ATTITUDE, VFR_HUD, SYS_STATUS, GPS_RAW_INT, EXTENDED_SYS_STATE,
# POSITION_TARGET_LOCAL_NED, HOME_POSITION (LOCAL_POSITION_NED and HEARTBEAT stay)
UNUSED_STREAMS = (33, 30, 74, 1, 24, 245, 85, 242)
COMMAND_BY_EVENT = {1: "form", 9: "dissolve", 7: "task_start", 8: "task_end", 6: "leave",
                    5: "join"}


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


class VehicleLink:
    """MAVLink 2 over UDP to the vehicle; malformed bytes are dropped and counted."""

    def __init__(self, url: str, sysid: int) -> None:
        self.link = UdpLink(parse_url(url), "vehicle")
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=COMPID)
        self.mav.robust_parsing = True
        self.vehicle_addr: tuple[str, int] | None = None
        self.sysid = sysid
        self.counters = {"rx": 0, "bad": 0, "tx": 0}

    def recv(self, timeout_s: float) -> list[Any]:
        r, _, _ = select.select([self.link.sock], [], [], timeout_s)
        if not r:
            return []
        out = []
        for data, addr in self.link.recv_batch(256):
            try:
                msgs = self.mav.parse_buffer(data) or []
            except Exception:  # pymavlink raises on some malformed frames: drop, count
                self.counters["bad"] += 1
                continue
            for m in msgs:
                if m.get_type() == "BAD_DATA":
                    self.counters["bad"] += 1
                    continue
                self.counters["rx"] += 1
                if m.get_srcSystem() == self.sysid and m.get_srcComponent() == 1:
                    self.vehicle_addr = addr
                out.append(m)
        return out

    def send(self, msg: Any) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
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


class OnboardAgent:
    def __init__(self, cfg: AgentConfig, *, wall: Callable[[], float] = time.monotonic) -> None:
        self.cfg = cfg
        sc = cfg.scenario
        self.core = FormationAgent(sc, cfg.uav_id, optimizer=cfg.optimizer, seed=cfg.seed)
        self.radars = radar_keys(sc)
        self.wall = wall
        self.tel = _Telemetry()
        self.stats = _Stats()
        self.pending_commands: list[str | tuple[str, int]] = []
        self.events = sorted(sc.events, key=lambda e: e.t_s)
        self.next_event = 0
        self.next_step_t: float | None = None
        self.last_setpoint_t = -math.inf
        self.last_heartbeat_t = -math.inf
        self.command = None  # (speed, heading) being flown
        self.last_out: AgentOutput | None = None
        self.handshake_done = False
        self.last_handshake_wall = -math.inf
        self.jsonl: IO[str] | None = None

    # ------------------------------------------------------------------ run

    def run(self, stop: threading.Event) -> int:
        cfg = self.cfg
        sc = cfg.scenario
        duration = cfg.duration_s if cfg.duration_s is not None else sc.duration_s
        warmup(sc)
        # the ~140k objects of the imports and the solver never die: out of the collector's
        # reach, a full collection costs ~0 instead of ~30 ms (at 10x, 0.3 s simulated, in
        # every agent at about the same moment)
        gc.freeze()
        radio = RadioModel(sc.formation.d_com_m, cfg.latency_s, cfg.loss, cfg.blackouts,
                           np.random.default_rng([sc.seed if cfg.seed is None else cfg.seed,
                                                  cfg.uav_id, 0xA9]))
        link = VehicleLink(cfg.mavlink_url, cfg.uav_id)
        if cfg.log_jsonl is not None:
            # line-buffered: a killed agent's log still holds its last step
            self.jsonl = cfg.log_jsonl.open("w", encoding="utf-8", buffering=1)
        try:
            with Mesh(cfg.mesh, radio) as mesh:
                log.info("agent %d: mesh open, waiting for vehicle on %s", cfg.uav_id,
                         cfg.mavlink_url)
                while not stop.is_set():
                    self._read(link, 0.01)
                    # take GUIDED only with a command to stream: entering it starts the
                    # vehicle's setpoint-loss clock, and the first step is the slowest
                    if not self.handshake_done and self.command is not None:
                        self._handshake(link)
                    t = self.tel.t_s
                    if t is None or self.tel.state is None:
                        continue
                    if t >= duration:
                        self._skip_past(t)  # steps due before the end that never ran
                        break
                    if self.next_step_t is None:
                        self.next_step_t = math.ceil(t / sc.dt_s - 1e-9) * sc.dt_s
                    if t >= self.next_step_t:
                        self._control_step(link, mesh, self.next_step_t, t)
                    since_sp = t - self.last_setpoint_t
                    if self.command is not None and since_sp >= 1.0 / cfg.setpoint_hz:
                        self._send_setpoint(link, t)
                    if t - self.last_heartbeat_t >= 1.0:
                        self._heartbeat(link, t)
                summary = {"agent": cfg.uav_id, "steps": self.stats.steps,
                           "deadline_misses": self.stats.deadline_misses,
                           "solve_ms_p50": float(np.median(self.stats.solve_ms))
                           if self.stats.solve_ms else None,
                           "late_s_p50": float(np.median(self.stats.late_s))
                           if self.stats.late_s else None,
                           "late_s_max": float(np.max(self.stats.late_s))
                           if self.stats.late_s else None,
                           "mesh": mesh.counters, "link": link.counters,
                           "radio": radio.counters}
                print(json.dumps(summary), flush=True)
        finally:
            link.close()
            if self.jsonl is not None:
                self.jsonl.close()
        return 0

    # ------------------------------------------------------------------ MAVLink in

    def _read(self, link: VehicleLink, timeout_s: float) -> None:
        """Handle what the vehicle link has, waiting up to `timeout_s` for the first."""
        for m in link.recv(timeout_s):
            self._on_message(link, m)

    def _on_message(self, link: VehicleLink, m: Any) -> None:
        src, comp = m.get_srcSystem(), m.get_srcComponent()
        kind = m.get_type()
        if src == self.cfg.uav_id and comp == 1:
            if kind == "HEARTBEAT":
                self.tel.mode = int(m.custom_mode)
                self.tel.armed = bool(m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
                self.tel.heartbeats += 1
                if self.handshake_done and self.tel.mode not in (GUIDED, FAILSAFE):
                    self.handshake_done = False  # someone took GUIDED away: ask again
            elif kind == "LOCAL_POSITION_NED":
                self.tel.t_s = m.time_boot_ms / 1000.0
                speed = math.hypot(m.vx, m.vy)
                heading = math.atan2(m.vy, m.vx)
                self.tel.state = np.array([m.x, m.y, speed, heading])
            elif (kind == "COMMAND_ACK" and m.command == mavlink2.MAV_CMD_DO_SET_MODE
                  and m.result == mavlink2.MAV_RESULT_ACCEPTED):
                self.handshake_done = True
                log.info("agent %d: vehicle in GUIDED", self.cfg.uav_id)
                self._send_setpoint(link, self.tel.t_s or 0.0)  # its failsafe clock runs now
                for msgid in UNUSED_STREAMS:
                    link.send(mavlink2.MAVLink_command_long_message(
                        self.cfg.uav_id, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msgid, -1,
                        0, 0, 0, 0, 0))
        if kind == "COMMAND_LONG" and m.command == MAV_CMD_FORMATION and m.target_system in (
            0, self.cfg.uav_id) and m.target_component in (0, COMPID):
            self._formation_command(link, m)

    def _formation_command(self, link: VehicleLink, m: Any) -> None:
        event = round(m.param1)
        name = COMMAND_BY_EVENT.get(event)
        result = mavlink2.MAV_RESULT_ACCEPTED
        if name is None:
            result = mavlink2.MAV_RESULT_DENIED
            self._statustext(link, f"formation command: unknown event {m.param1:g}",
                             mavlink2.MAV_SEVERITY_WARNING)
        elif name in ("leave", "join"):
            uid = round(m.param2)
            if uid not in self.cfg.scenario.ids:
                result = mavlink2.MAV_RESULT_DENIED
                self._statustext(link, f"formation command: no UAV {uid}",
                                 mavlink2.MAV_SEVERITY_WARNING)
            else:
                self.pending_commands.append((name, uid))
        else:
            self.pending_commands.append(name)
        self.stats.commands += 1
        link.send(mavlink2.MAVLink_command_ack_message(
            MAV_CMD_FORMATION, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))

    def _handshake(self, link: VehicleLink) -> None:
        now = self.wall()
        if now - self.last_handshake_wall < 0.5 or self.tel.heartbeats == 0:
            return
        self.last_handshake_wall = now
        i = self.cfg.uav_id
        link.send(mavlink2.MAVLink_command_long_message(
            i, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        link.send(mavlink2.MAVLink_command_long_message(
            i, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            GUIDED, 0, 0, 0, 0, 0))

    # ------------------------------------------------------------------ control

    def _control_step(self, link: VehicleLink, mesh: Mesh, t_step: float, t_now: float) -> None:
        sc = self.cfg.scenario
        state = self.tel.state
        if state is None:
            return
        commands = self.pending_commands
        self.pending_commands = []
        events = self.events
        while self.next_event < len(events) and events[self.next_event].t_s <= t_step + 1e-9:
            e = self.events[self.next_event]
            commands.append(e.event if e.id is None or e.event not in ("leave", "join")
                            else (e.event, e.id))
            self.next_event += 1
        # refresh the held setpoint first: the vehicle's setpoint-loss clock must not run
        # through this step's solve as well as through the wait before it
        self._send_setpoint(link, t_now)
        inbox = mesh.poll(t_step, (float(state[0]), float(state[1])))
        plans = {k: rp.plan for k, rp in inbox.plans.items()}
        w0 = self.wall()
        # liveliness gives fast leaves (a dead agent's token goes with its session); the
        # gossip table keeps members that are alive but beyond radio range
        out = self.core.step(t_step, state, plans, alive=inbox.alive, commands=commands)
        solve_ms = (self.wall() - w0) * 1000.0
        self.command = (float(out.command[0]), float(out.command[1]))
        self._send_setpoint(link, t_now)
        # CLOCK_MONOTONIC is one clock for every process of a machine, as is the mesh's
        # rx_monotonic_s: the jsonl's pub_mono_s and rx give publish -> receive latency
        pub_mono_s = time.monotonic()
        mesh.publish(out.plan)
        # deadline = one control period: step k's setpoint must leave before step k+1 is due.
        # The vehicle's clock moved on while this step ran: read what it sent meanwhile, so
        # the lateness is that of the setpoint's departure, solve time included
        self._read(link, 0.0)
        late_s = (self.tel.t_s or t_now) - t_step
        if late_s > sc.dt_s:
            self.stats.deadline_misses += 1
        self.stats.late_s.append(late_s)
        self.stats.steps += 1
        if out.solved:
            self.stats.solve_ms.append(solve_ms)
        self.last_out = out
        self._report(link, out, t_step, solve_ms)
        # next step: the following multiple of dt; skip steps that are already past
        self.next_step_t = t_step + sc.dt_s
        self._skip_past(self.tel.t_s or t_now)
        if self.jsonl is not None:
            self.jsonl.write(json.dumps({
                "t_s": t_step, "state": [float(x) for x in state],
                "command": list(self.command), "fsm": out.view.state, "epoch": out.view.epoch,
                "jammers": out.view.jammers, "solve_ms": solve_ms, "late_s": late_s,
                "heard": sorted(plans), "members": sorted(out.view.members),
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

    def _send_setpoint(self, link: VehicleLink, t_s: float) -> None:
        if self.command is None or not self.handshake_done:
            return  # outside GUIDED the vehicle would only refuse it
        speed, heading = self.command
        link.send(mavlink2.MAVLink_set_position_target_local_ned_message(
            int(t_s * 1000) & 0xFFFFFFFF, self.cfg.uav_id, 1, mavlink2.MAV_FRAME_LOCAL_NED,
            MASK_VELOCITY_YAW, 0, 0, 0, speed * math.cos(heading), speed * math.sin(heading),
            0, 0, 0, 0, float(math.remainder(heading, 2 * math.pi)), 0))
        self.last_setpoint_t = t_s

    # ------------------------------------------------------------------ reporting

    def _heartbeat(self, link: VehicleLink, t_s: float) -> None:
        state = self.core.view.state
        link.send(mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, state,
            mavlink2.MAV_STATE_ACTIVE, 3))
        self.last_heartbeat_t = t_s

    def _statustext(self, link: VehicleLink, text: str, severity: int) -> None:
        link.send(mavlink2.MAVLink_statustext_message(severity, text.encode()[:50]))

    def _report(self, link: VehicleLink, out: AgentOutput, t_s: float, solve_ms: float) -> None:
        ms = int(t_s * 1000) & 0xFFFFFFFF
        view = out.view
        role = 0
        for k, key in enumerate(self.radars):
            if view.jammer_of(key) == self.cfg.uav_id:
                role |= 1 << k
        jam = 0  # every radar's jammer id, 8 bits each: the formation's roles as this UAV sees them
        for k, key in enumerate(self.radars[:4]):
            jam |= (view.jammer_of(key) or 0) << (8 * k)
        slot = view.slot_of(self.cfg.uav_id)
        for name, value in (("FSM", view.state), ("EPOCH", view.epoch), ("ROLE", role),
                            ("JAMMERS", jam), ("SLOT", -1 if slot is None else slot),
                            ("MEMBERS", len(view.members)),
                            ("DLMISS", self.stats.deadline_misses)):
            link.send(mavlink2.MAVLink_named_value_int_message(ms, name.encode(), int(value)))
        des = out.desired
        ref = self.core.reference(view).at(t_s)  # the virtual leader, for the map figure
        for name, value in (("SOLVE_MS", solve_ms), ("COST", out.cost), ("VIOL", out.violation),
                            ("VCMD", out.command[0]), ("HDGCMD", math.degrees(out.command[1])),
                            ("DES_N", des[0]), ("DES_E", des[1]),
                            ("REF_N", ref[0]), ("REF_E", ref[1])):
            link.send(mavlink2.MAVLink_named_value_float_message(ms, name.encode(), float(value)))
        for st in out.steps:
            self._statustext(
                link, f"FSM {STATE_NAMES[st.from_state]}>{STATE_NAMES[st.to_state]} "
                f"I{st.event} t={t_s:.1f}", mavlink2.MAV_SEVERITY_NOTICE)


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
