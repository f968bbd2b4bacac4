"""Test doubles for the ground station tests: fake vehicles with fake agents behind them.

A :class:`FakeVehicle` is one UDP socket on 127.0.0.1 (free port) that sends MAVLink to the
ground station as vehicle `sysid` (compid 1) and, when it has an agent, as its agent
(compid 191) — which is what a vehicle routing its agent's traffic looks like from the
ground station. The agent answers formation commands with COMMAND_ACK and moves its FSM
by MODEL.md §7's table, announcing each transition with the WIRE.md STATUSTEXT.
"""

from __future__ import annotations

import math
import socket
import threading
import time

from pymavlink.dialects.v20 import common as mavlink2

from formation_core.geometry import ned_to_geodetic
from gcs.commands import ack_message, parse_command
from gcs.link import Codec
from wire.telemetry import format_fsm_text

# MODEL.md §7 transition table: (state, event) -> next state
FSM_TABLE = {
    (1, 1): 2,
    (2, 2): 3, (2, 3): 5, (2, 5): 2, (2, 6): 2, (2, 7): 4, (2, 9): 1,
    (3, 3): 5, (3, 5): 4, (3, 6): 4, (3, 7): 4, (3, 8): 4, (3, 9): 1,
    (4, 2): 3, (4, 3): 5, (4, 5): 4, (4, 6): 4, (4, 7): 4, (4, 8): 4, (4, 9): 1,
    (5, 4): 2, (5, 5): 5, (5, 6): 5, (5, 7): 5, (5, 8): 5, (5, 9): 1,
}
ORIGIN = (47.397742, 8.545594)


class FakeVehicle:
    def __init__(self, sysid: int, gcs_addr: tuple[str, int], *, agent: bool = True,
                 answer: bool = True, fsm: int = 1, result: int = 0,
                 as_vehicle: bool = True) -> None:
        self.sysid = sysid
        self.as_vehicle = as_vehicle
        self.gcs_addr = gcs_addr
        self.has_agent = agent
        self.answer = answer
        self.result = result
        self.fsm = fsm
        self.sim_t = 0.0
        self.vehicle = Codec(sysid, 1)
        self.agent = Codec(sysid, 191)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.commands: list[tuple[int, int | None, int]] = []  # (event, uav, confirmation)
        self._replies: set[tuple[str, int]] = set()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    # -- sending
    def _send(self, data: bytes) -> None:
        for addr in {self.gcs_addr, *self._replies}:
            self.sock.sendto(data, addr)

    def send_vehicle(self, msg: mavlink2.MAVLink_message) -> bytes:
        data = self.vehicle.encode(msg)
        self._send(data)
        return data

    def send_agent(self, msg: mavlink2.MAVLink_message) -> bytes:
        data = self.agent.encode(msg)
        self._send(data)
        return data

    def heartbeat(self) -> None:
        if self.as_vehicle:
            self.send_vehicle(mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_GENERIC, 1 | 128 | 8, 2,
                mavlink2.MAV_STATE_ACTIVE, 3))
        if self.has_agent:
            self.send_agent(mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0,
                self.fsm, mavlink2.MAV_STATE_ACTIVE, 3))

    def position(self, t_s: float, north_m: float, east_m: float, speed_mps: float,
                 heading_deg: float) -> None:
        lat, lon = ned_to_geodetic(ORIGIN[0], ORIGIN[1], north_m, east_m)
        h = math.radians(heading_deg)
        vn, ve = speed_mps * math.cos(h), speed_mps * math.sin(h)
        ms = round(t_s * 1000)
        self.sim_t = t_s
        self.send_vehicle(mavlink2.MAVLink_global_position_int_message(
            ms, round(float(lat) * 1e7), round(float(lon) * 1e7), 1000000, 1000000,
            round(vn * 100), round(ve * 100), 0, round(heading_deg * 100) % 36000))
        self.send_vehicle(mavlink2.MAVLink_local_position_ned_message(
            ms, north_m, east_m, -1000.0, vn, ve, 0.0))

    def target(self, t_s: float, speed_mps: float, heading_deg: float) -> None:
        h = math.radians(heading_deg)
        self.send_vehicle(mavlink2.MAVLink_position_target_local_ned_message(
            int(t_s * 1000), mavlink2.MAV_FRAME_LOCAL_NED, 2503, 0, 0, 0,
            speed_mps * math.cos(h), speed_mps * math.sin(h), 0, 0, 0, 0, h, 0))

    def agent_values(self, t_s: float, *, role: int = 0, vcmd: float | None = None,
                     hdgcmd_deg: float | None = None, des: tuple[float, float] | None = None,
                     solve_ms: float | None = None) -> None:
        ms = int(t_s * 1000)
        self.send_agent(mavlink2.MAVLink_named_value_int_message(ms, b"FSM", self.fsm))
        self.send_agent(mavlink2.MAVLink_named_value_int_message(ms, b"ROLE", role))
        for name, value in (("VCMD", vcmd), ("HDGCMD", hdgcmd_deg), ("SOLVE_MS", solve_ms),
                            ("DES_N", des[0] if des else None),
                            ("DES_E", des[1] if des else None)):
            if value is not None:
                self.send_agent(mavlink2.MAVLink_named_value_float_message(
                    ms, name.encode(), float(value)))

    def statustext(self, text: str, severity: int = 5, agent: bool = True) -> None:
        msg = mavlink2.MAVLink_statustext_message(severity, text.encode())
        (self.send_agent if agent else self.send_vehicle)(msg)

    def transition(self, event: int, t_s: float | None = None) -> bool:
        nxt = FSM_TABLE.get((self.fsm, event))
        if nxt is None:
            return False
        t = self.sim_t if t_s is None else t_s
        self.statustext(format_fsm_text(self.fsm, nxt, event, t))
        self.fsm = nxt
        return True

    # -- serving commands (in a thread)
    def _serve(self) -> None:
        rx = Codec()
        last_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now - last_hb >= 0.2:
                self.heartbeat()
                last_hb = now
            try:
                data, addr = self.sock.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            for m in rx.decode(data):
                if m.get_type() == "HEARTBEAT":
                    self._replies.add(addr)
                cmd = parse_command(m)
                if cmd is None or not self.has_agent or m.target_system not in (0, self.sysid):
                    continue
                self.commands.append((cmd[0], cmd[1], int(m.confirmation)))
                if not self.answer:
                    continue
                if self.result == 0:
                    self.transition(cmd[0])
                else:
                    self.statustext("formation command denied: test", severity=4)
                self.sock.sendto(self.agent.encode(ack_message(
                    self.result, m.get_srcSystem(), m.get_srcComponent())), addr)

    def start(self) -> FakeVehicle:
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        self.sock.close()


class FakeRouter(FakeVehicle):
    """Sends only to whoever it heard from: a MAVLink router (for `gcs send --listen
    udpout:`), or, with ``as_vehicle=False``, an agent on a vehicle's API port."""

    def __init__(self, sysid: int, **kw: object) -> None:
        super().__init__(sysid, ("127.0.0.1", 9), **kw)  # type: ignore[arg-type]

    def _send(self, data: bytes) -> None:
        for addr in list(self._replies):
            self.sock.sendto(data, addr)


def wait_for(predicate, timeout_s: float = 5.0, step=None) -> bool:  # type: ignore[no-untyped-def]
    """Poll `predicate` (calling `step()` between polls) until true or the deadline."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        if step is not None:
            step()
        else:
            time.sleep(0.01)
    return bool(predicate())
