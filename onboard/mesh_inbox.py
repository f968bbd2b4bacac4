"""What the agent's mesh counts and hands its agent: the counters, the inbox of a poll, and
the records of what it knows of each sender (onboard/mesh.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from formation_core.plan import Plan
from wire.lockstep import VehicleStep

__all__ = [
    "COUNTER_KEYS",
    "MAX_QUEUED",
    "TRAFFIC_STREAM",
    "MeshEvent",
    "MeshInbox",
    "PeerState",
    "PendingPlan",
    "ReceivedPlan",
    "SeqState",
    "sent_at",
]

MAX_QUEUED = 4096  # samples waiting for a poll; beyond this the oldest plan is dropped

COUNTER_KEYS = (
    "published",  # plans this mesh put
    "received",  # samples on a plan key, before any check
    "decoded",  # of which decoded to a valid plan
    "dropped_oversize",  # > 4096 bytes
    "dropped_malformed",  # any other decode failure (or a DELETE on a plan key)
    "dropped_version",  # another payload version
    "dropped_formation",  # key of another formation
    "dropped_key_mismatch",  # key id not an id, or not the payload's sender
    "dropped_self",  # another session publishing under this mesh's own id
    "dropped_old_seq",  # not newer than the last plan accepted from that sender
    "dropped_range",  # radio model: sender farther than d_com_m
    "dropped_loss",  # radio model: random loss
    "dropped_blackout",  # radio model: blackout on the link
    "delayed",  # admitted with a delivery time after the poll that admitted it
    "delivered",  # became visible to the agent
    "liveliness_put",
    "liveliness_delete",
    "joins",
    "leaves",
    "timeouts",  # leaves because the latest plan grew older than plan_timeout_s
    "restarts",  # sender seq went back with a newer t0_s: taken as a restarted sender
    "dropped_overflow",  # more than MAX_QUEUED samples waiting for a poll
    "callback_errors",  # unexpected exceptions inside a zenoh callback (should stay 0)
    "traffic_received",  # position broadcasts of vehicles (lockstep: their step messages),
    # one a vehicle and step (its repeat of the step, once the setpoint is applied, aside)
    "traffic_dropped_malformed",  # not a valid broadcast, or not its key's vehicle
    "traffic_dropped_radio",  # the radio model: blackout, range or loss
    "traffic_delivered",
)
TRAFFIC_STREAM = 1  # the radio model's loss draws for broadcasts, apart from the plans' draws


@dataclass(frozen=True)
class ReceivedPlan:
    """A sender's latest admitted plan as seen at one poll."""

    plan: Plan
    age_s: float  # t_s - plan.t0_s at this poll (simulated)
    delivered_t_s: float  # receiver's simulated time at which it became visible
    rx_monotonic_s: float  # time.monotonic() when zenoh handed the sample over


@dataclass(frozen=True)
class MeshEvent:
    """A sender joined or left (I5 / I6 material for the agent's FSM)."""

    kind: str  # "join" | "leave"
    uav_id: int
    t_s: float  # the poll's simulated time
    reason: str  # join: "liveliness" | "plan"; leave: "liveliness" | "timeout"
    rx_monotonic_s: float | None = None  # when the liveliness sample arrived, if any


@dataclass(frozen=True)
class MeshInbox:
    """What one poll returns."""

    t_s: float
    plans: dict[int, ReceivedPlan]  # latest admitted plan of each present sender
    events: tuple[MeshEvent, ...]  # joins/leaves since the previous poll, in order
    members: frozenset[int]  # senders present now (never this mesh's own id)
    updated: frozenset[int] = frozenset()  # senders with a plan delivered in this poll
    alive: frozenset[int] = frozenset()  # senders whose liveliness token is alive now
    # newest position broadcast heard of each vehicle (lockstep), member or not
    traffic: dict[int, VehicleStep] = field(default_factory=dict)


@dataclass
class PeerState:
    """What a mesh knows of one sender."""

    alive: bool = False
    alive_since_t_s: float = -math.inf
    alive_rx_s: float | None = None
    latest: Plan | None = None
    delivered_t_s: float = -math.inf
    rx_monotonic_s: float = 0.0
    present: bool = False


@dataclass
class SeqState:
    """The last plan accepted from a sender (its restart detection)."""

    seq: int
    t0_s: float


@dataclass(order=True)
class PendingPlan:
    """An admitted plan waiting for its delivery time (ordered by it, then sender, seq)."""

    delivery_t_s: float
    order: tuple[int, int]
    plan: Plan = field(compare=False)
    rx_monotonic_s: float = field(compare=False)


def sent_at(item: tuple[Any, ...]) -> float:
    """Simulated time a queued plan or broadcast was sent (-inf for liveliness changes)."""
    if item[0] == "plan":
        return item[1].t0_s
    if item[0] == "traffic":
        return item[1].t_s
    return -math.inf
