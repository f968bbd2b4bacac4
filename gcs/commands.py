"""Formation commands from the ground station to the agents (docs/WIRE.md).

Encoding: COMMAND_LONG, ``command = MAV_CMD_USER_1 (31010)``, ``target_system`` = the UAV
id, ``target_component = 191`` (the agent, routed by its vehicle), ``param1`` = the FSM
event number (1 form, 9 dissolve, 7 task start, 8 task end, 6 remove, 5 add),
``param2`` = the UAV id for remove/add (0 otherwise), ``confirmation`` = 0 on the first
transmission and +1 on each retransmission (MAVLink command protocol). The agent answers
COMMAND_ACK with ``command = 31010`` (ACCEPTED, or DENIED with a STATUSTEXT reason).

:func:`send_formation_command` sends to each target, retransmits every `retry_s` until an
ACK arrives or `timeout_s` runs out, and returns one :class:`CommandResult` per target.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from formation_core.errors import ConfigError
from formation_core.limits import MAX_UAV_ID
from gcs.link import AGENT_COMPID, AUTOPILOT_COMPID, Codec, Received, UdpLink
from gcs.model import RESULT_NAMES
from wire.commands import COMMANDS, EVENTS_WITH_ID
from wire.mavlink import MAV_CMD_FORMATION
from wire.telemetry import text_of

MAV_RESULT_ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
MAV_RESULT_IN_PROGRESS = mavlink2.MAV_RESULT_IN_PROGRESS


VALID_EVENTS = {c.event for c in COMMANDS.values()}


def command_message(
    event: int, target_system: int, uav_id: int | None = None, confirmation: int = 0
) -> mavlink2.MAVLink_command_long_message:
    """The COMMAND_LONG for a formation event (not yet packed)."""
    if event not in VALID_EVENTS:
        raise ConfigError(f"formation command: event must be one of {sorted(VALID_EVENTS)} "
                          f"(got {event})")
    if (event in EVENTS_WITH_ID) != (uav_id is not None):
        raise ConfigError(f"formation command: event I{event} "
                          f"{'needs' if event in EVENTS_WITH_ID else 'takes no'} UAV id")
    if uav_id is not None and not 1 <= uav_id <= MAX_UAV_ID:
        raise ConfigError(f"formation command: UAV id must be in 1..{MAX_UAV_ID} (got {uav_id})")
    return mavlink2.MAVLink_command_long_message(
        target_system, AGENT_COMPID, MAV_CMD_FORMATION, min(confirmation, 255),
        float(event), float(uav_id or 0), 0.0, 0.0, 0.0, 0.0, 0.0,
    )


def encode_command(
    codec: Codec, event: int, target_system: int, uav_id: int | None = None,
    confirmation: int = 0,
) -> bytes:
    return codec.encode(command_message(event, target_system, uav_id, confirmation))


def parse_command(msg: mavlink2.MAVLink_message) -> tuple[int, int | None] | None:
    """(event, uav id or None) if `msg` is a formation command, else None (agent side)."""
    if msg.get_type() not in ("COMMAND_LONG", "COMMAND_INT") or msg.command != MAV_CMD_FORMATION:
        return None
    event = round(msg.param1)
    if event not in VALID_EVENTS:
        return None
    uav = round(msg.param2) if event in EVENTS_WITH_ID else None
    return event, uav


def ack_message(
    result: int, target_system: int = 255, target_component: int = 190
) -> mavlink2.MAVLink_command_ack_message:
    """The agent's answer (for agents and test doubles)."""
    return mavlink2.MAVLink_command_ack_message(
        MAV_CMD_FORMATION, result, 0, 0, target_system, target_component
    )


@dataclass(frozen=True)
class CommandResult:
    target: int
    result: int | None  # MAV_RESULT, None = no answer before the timeout
    attempts: int
    elapsed_s: float
    reason: str = ""

    @property
    def accepted(self) -> bool:
        return self.result == MAV_RESULT_ACCEPTED

    @property
    def result_name(self) -> str:
        if self.result is None:
            return "NO_ACK"
        return RESULT_NAMES.get(self.result, str(self.result))

    def describe(self) -> str:
        extra = f" — {self.reason}" if self.reason else ""
        return (f"UAV {self.target}: {self.result_name} after {self.attempts} attempt(s), "
                f"{self.elapsed_s:.2f} s{extra}")


@dataclass
class _Pending:
    target: int
    attempts: int = 0
    last_send_s: float = -1e9
    result: int | None = None
    done_s: float | None = None
    reason: str = ""


def discover(
    link: UdpLink,
    *,
    want: Iterable[int] | None = None,
    window_s: float = 1.2,
    timeout_s: float = 3.0,
    clock: Callable[[], float] = time.monotonic,
    on_message: Callable[[Received], None] | None = None,
    heartbeat: Callable[[], None] | None = None,
) -> set[int]:
    """UAV ids heard by HEARTBEAT from a vehicle (compid 1) or an agent (compid 191).

    Returns when every id in `want` has been heard, or — with no `want` — `window_s` after
    the first UAV was heard (one heartbeat period), or at `timeout_s`.
    """
    wanted = set(want) if want is not None else None
    heard: set[int] = set()
    start = clock()
    first: float | None = None
    last_hb = -1e9
    while True:
        now = clock()
        if heartbeat is not None and now - last_hb >= 1.0:
            heartbeat()
            last_hb = now
        if wanted is not None and wanted <= heard:
            return heard
        if wanted is None and first is not None and now - first >= window_s:
            return heard
        if now - start >= timeout_s:
            return heard
        for rx in link.recv(0.05):
            if on_message is not None:
                on_message(rx)
            m = rx.msg
            sysid, compid = m.get_srcSystem(), m.get_srcComponent()
            if (m.get_type() == "HEARTBEAT" and m.type != mavlink2.MAV_TYPE_GCS
                    and compid in (AUTOPILOT_COMPID, AGENT_COMPID) and 1 <= sysid <= MAX_UAV_ID):
                heard.add(int(sysid))
                if first is None:
                    first = clock()


def send_formation_command(
    link: UdpLink,
    codec: Codec,
    event: int,
    targets: Iterable[int],
    uav_id: int | None = None,
    *,
    timeout_s: float = 5.0,
    retry_s: float = 1.0,
    clock: Callable[[], float] = time.monotonic,
    on_message: Callable[[Received], None] | None = None,
    on_sent: Callable[[bytes], None] | None = None,
) -> list[CommandResult]:
    """Send the command to each target agent and wait for their COMMAND_ACKs.

    An ACK counts when it comes from (target, compid 191) for command 31010 and is
    addressed to this codec's sysid (or to 0). IN_PROGRESS keeps waiting without
    retransmitting; any other result is final. A DENIED answer carries the last
    STATUSTEXT the agent sent (its reason).
    """
    command_message(event, 1, uav_id)  # validate before sending anything
    pending = {t: _Pending(t) for t in sorted(set(targets))}
    start = clock()
    last_text: dict[int, str] = {}
    while True:
        now = clock()
        open_ = [p for p in pending.values() if p.done_s is None]
        if not open_ or now - start >= timeout_s:
            break
        for p in open_:
            if p.result != MAV_RESULT_IN_PROGRESS and now - p.last_send_s >= retry_s:
                data = encode_command(codec, event, p.target, uav_id, confirmation=p.attempts)
                link.send(data, p.target)
                if on_sent is not None:
                    on_sent(data)
                p.attempts += 1
                p.last_send_s = now
        next_retry = min(p.last_send_s + retry_s for p in open_) - clock()
        wait = max(0.0, min(0.05, next_retry, timeout_s - (clock() - start)))
        for rx in link.recv(wait):
            if on_message is not None:
                on_message(rx)
            m = rx.msg
            sysid, compid = int(m.get_srcSystem()), int(m.get_srcComponent())
            if m.get_type() == "STATUSTEXT" and compid == AGENT_COMPID:
                last_text[sysid] = text_of(m.text)
                continue
            if (m.get_type() != "COMMAND_ACK" or m.command != MAV_CMD_FORMATION
                    or compid != AGENT_COMPID or sysid not in pending):
                continue
            if m.target_system not in (0, codec.src_system):
                continue
            p = pending[sysid]
            if p.done_s is not None:
                continue
            p.result = int(m.result)
            if p.result != MAV_RESULT_IN_PROGRESS:
                p.done_s = clock()
                if p.result != MAV_RESULT_ACCEPTED:
                    p.reason = last_text.get(sysid, "")
    end = clock()
    return [
        CommandResult(
            p.target,
            p.result,  # None = never answered; IN_PROGRESS = no final answer in time
            p.attempts,
            (p.done_s if p.done_s is not None else end) - start,
            p.reason,
        )
        for p in pending.values()
    ]
