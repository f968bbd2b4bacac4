"""The agent's zenoh mesh: publish own plans, hear the others', track who is there.

One :class:`Mesh` per agent, with an explicit lifetime (``with Mesh(cfg, radio) as mesh``).
It puts plans on its plan key in the cell of its position and hears the cells within radio
reach (wire/cells.py, wire/keys.py), and has a liveliness token. The transport under it is
its process's one zenoh session (onboard/mesh_hub.py: shared by every agent of the process,
each sample decoded once) or, in `sim`, a memory bus (onboard/mesh_memory.py); either hands
a mesh only what :meth:`Mesh.hears` (:func:`route_plan`, :func:`route_traffic`). Its
counters and the inbox a poll returns are onboard/mesh_inbox.py.

Two sides:

- the transport's threads hand samples to :meth:`Mesh.handle_plan_bytes` and friends, which
  validate them (every bad payload is dropped and counted, never raised) and queue the good
  plans and the liveliness changes;
- the agent's loop calls :meth:`Mesh.poll` with its simulated time and position; the poll
  applies the :class:`~formation_core.radio.RadioModel` at the receiver (blackout, range, loss,
  latency in simulated time) and returns the latest admitted plan of each present sender and
  the join/leave events since the last poll (:class:`MeshInbox`).

Presence: a sender is present while its liveliness token is alive and it has been heard
within ``plan_timeout_s`` (heard = the token appearing, or the t0_s of its latest admitted
plan; age is ``t_s - plan.t0_s``, so this compares simulated clocks of two vehicles). A lost
token or a silent sender is a leave; a token appearing or fresh plans returning is a join.
"""

from __future__ import annotations

import heapq
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from formation_core.errors import ConfigError, PayloadError
from formation_core.plan import Plan
from formation_core.radio import RadioModel
from onboard.mesh_config import MeshConfig, zenoh_config
from onboard.mesh_hub import MeshHub
from onboard.mesh_inbox import (
    COUNTER_KEYS,
    MAX_QUEUED,
    TRAFFIC_STREAM,
    MeshEvent,
    MeshInbox,
    PeerState,
    PendingPlan,
    ReceivedPlan,
    SeqState,
    sent_at,
)
from wire.cells import LEAD_STEPS, Cell, ListenPlan
from wire.keys import ALIVE, PLAN, VEHICLE_STEP, formation_of, parse_uav_key, plan_key
from wire.link import WakePipe
from wire.lockstep import VehicleStep, decode_vehicle_step
from wire.plan_codec import MAX_PAYLOAD_BYTES, PlanPayloadError, decode_plan, encode_plan

__all__ = ["Mesh", "MeshConfig", "MeshTransport", "zenoh_config"]


# --------------------------------------------------------------------------- mesh


class MeshTransport(Protocol):
    """What carries a mesh's traffic: a process's zenoh session (onboard.mesh_hub.MeshHub)
    or `sim`'s memory bus (onboard.mesh_memory.MemoryBus)."""

    def attach(self, mesh: Mesh) -> None: ...

    def detach(self, mesh: Mesh) -> None: ...

    def put_plan(self, mesh: Mesh, key: str, data: bytes) -> None: ...

    def listening_changed(self) -> None: ...


class Mesh:
    """One agent's end of the zenoh mesh (see the module docstring).

    ``poll`` is meant to be called from one thread (the agent's loop); ``publish`` and
    ``counters`` may be used from any thread. With a `transport` (the process's MeshHub, or
    a memory bus) the mesh rides on it; without, ``open`` opens a MeshHub of its own (one
    zenoh session) and ``close`` closes it. Close it before the program ends (``with``):
    with zenoh-python 1.10 a session left open at interpreter exit hangs the process.
    """

    def __init__(
        self,
        config: MeshConfig,
        radio: RadioModel | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
        transport: MeshTransport | None = None,
    ) -> None:
        self.config = config
        self.radio = radio if radio is not None else RadioModel()
        self._clock = clock
        self._decode_plan: Callable[[bytes], Plan] = decode_plan
        self._decode_traffic: Callable[[bytes], VehicleStep] = decode_vehicle_step
        self._lock = threading.Lock()
        self._queue: list[tuple[Any, ...]] = []
        self._counts: dict[str, int] = dict.fromkeys(COUNTER_KEYS, 0)
        self._last_seq: dict[int, SeqState] = {}
        self._peers: dict[int, PeerState] = {}
        self._pending: list[PendingPlan] = []
        self._transport = transport
        self._own_transport: Any = None  # the MeshHub `open` opened for this mesh alone
        self._attached = False
        self._clock_alive: frozenset[int] | None = None
        self._traffic_k: dict[int, int] = {}  # newest broadcast step received per vehicle
        self._traffic_pending: list[tuple[float, int, int, VehicleStep]] = []
        self._traffic: dict[int, VehicleStep] = {}  # newest delivered per vehicle
        self._wake = WakePipe()
        self.listening = ListenPlan(config.cells.around(0.0, 0.0))
        self.end_step: int | None = None  # the agent's last step: see `hears`

    # ------------------------------------------------------------------ wake-up

    @property
    def wake_fd(self) -> int:
        """Readable when a plan (or anything :meth:`wake` is called for) arrived: the
        agent's loop waits on it beside its MAVLink socket instead of polling."""
        return self._wake.fileno()

    def wake(self) -> None:
        self._wake.set()

    def clear_wake(self) -> None:
        self._wake.clear()

    # ------------------------------------------------------------------ cells

    def listen_from_start(self, north_m: float, east_m: float) -> None:
        """Hear the cells around a position (the UAV's start) in every step until
        :meth:`listen` says otherwise."""
        self.listening = ListenPlan(self.config.cells.around(north_m, east_m))
        self._listening_changed()

    def listen(self, step: int, north_m: float, east_m: float) -> None:
        """At step `step`, from the UAV's position then: the cells heard from step
        step + LEAD_STEPS on (wire/cells.py)."""
        self.listening.listen(step + LEAD_STEPS, self.config.cells.around(north_m, east_m))
        self._listening_changed()

    def _listening_changed(self) -> None:
        if self._transport is not None and self._attached:
            self._transport.listening_changed()

    def hears(self, cell: Cell, step: int | None) -> bool:
        """Whether what was put in `cell` in `step` reaches this mesh (None: the newest):
        never what was sent in or after :attr:`end_step`, which no poll of its run takes
        (whether it arrives before the mesh closes is a race; ignored, it counts alike in
        `sim` and `up`)."""
        if step is not None and self.end_step is not None and step >= self.end_step:
            return False
        return self.listening.hears(cell, step)

    def plan_cell(self, plan: Plan) -> Cell:
        """The cell a plan is put in: its sender's position (the one range is judged by)."""
        return self.config.cells.cell(float(plan.state0[0]), float(plan.state0[1]))

    # ------------------------------------------------------------------ lockstep

    def set_alive(self, ids: Sequence[int]) -> None:
        """Lockstep: the senders present from the next poll on are the clock's alive set
        (a tick's), not what liveliness samples said and when they happened to arrive."""
        new = frozenset(ids) - {self.config.uav_id}
        old = self._clock_alive or frozenset()
        self._clock_alive = new
        with self._lock:
            for uav in sorted(old - new):
                self._last_seq.pop(uav, None)
                self._queue.append(("alive", uav, False, self._clock()))
            for uav in sorted(new - old):
                self._queue.append(("alive", uav, True, self._clock()))

    def missing_traffic(self, vehicles: Sequence[int], k: int) -> list[int]:
        """Of the vehicles, those whose broadcast of step `k` (or later) has not arrived."""
        with self._lock:
            return [v for v in vehicles if v != self.config.uav_id
                    and self._traffic_k.get(v, -1) < k]

    def handle_traffic_bytes(self, key: str, data: bytes,
                             decode: Callable[[bytes], VehicleStep] | None = None,
                             ) -> VehicleStep | None:
        """A vehicle's position broadcast (its lockstep step message): checked, queued.
        `decode` (default the mesh's): a transport's, decoding a payload once for all. A
        vehicle says each step twice (reached, applied): the repeat is not counted."""
        try:
            vs = (decode or self._decode_traffic)(data)
        except PayloadError:
            self._count("traffic_received")
            self._count("traffic_dropped_malformed")
            return None
        with self._lock:
            if vs.k <= self._traffic_k.get(vs.uav, -1):
                return None  # the same step again (reached, then applied): one broadcast
            self._counts["traffic_received"] += 1
        parsed = parse_uav_key(key)
        if (parsed is None or parsed.formation_id != self.config.formation_id
                or parsed.uav_id != vs.uav or parsed.leaf != VEHICLE_STEP):
            self._count("traffic_dropped_malformed")
            return None
        with self._lock:
            self._traffic_k[vs.uav] = vs.k
            if vs.uav == self.config.uav_id:
                return None  # its own vehicle: it has that over MAVLink
            self._queue.append(("traffic", vs, self._clock()))
        self.wake()
        return vs

    def missing(self, plans: Sequence[tuple[int, int]]) -> list[tuple[int, int]]:
        """Of (sender, seq) pairs, those whose plan (or a newer one) has not arrived yet."""
        with self._lock:
            return [(s, q) for s, q in plans if s != self.config.uav_id and (
                s not in self._last_seq or self._last_seq[s].seq < q)]

    # ------------------------------------------------------------------ lifetime

    def open(self) -> Mesh:
        if self._attached:
            raise RuntimeError("mesh already open")
        if self._transport is None:
            self._own_transport = MeshHub(self.config).open()
            self._transport = self._own_transport
        try:
            self._transport.attach(self)
        except BaseException:
            self._close_own()
            raise
        self._attached = True
        return self

    def close(self) -> None:
        """Leave the transport (the others see this UAV's token go at once); close the
        session if it was this mesh's own."""
        if self._attached and self._transport is not None:
            self._attached = False
            self._transport.detach(self)
        self._close_own()

    def _close_own(self) -> None:
        own, self._own_transport = self._own_transport, None
        if own is not None:
            self._transport = None
            own.close()

    @property
    def is_open(self) -> bool:
        return self._attached

    def linked(self) -> bool:
        """Whether the transport reaches the others now (a zenoh session: a router or a
        peer; a memory bus: always)."""
        linked = getattr(self._transport, "linked", None)
        return True if linked is None else bool(linked())

    @property
    def transport(self) -> MeshTransport:
        if self._transport is None:
            raise RuntimeError("mesh is not open")
        return self._transport

    def __enter__(self) -> Mesh:
        return self if self.is_open else self.open()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        wake = getattr(self, "_wake", None)
        if wake is not None:
            wake.close()

    # ------------------------------------------------------------------ publish

    def publish(self, plan: Plan) -> Cell:
        """Encode and put this agent's plan (PlanPayloadError if it cannot be encoded) in
        the cell of its sender's position; that cell."""
        if plan.sender != self.config.uav_id:
            raise ConfigError(f"mesh: plan sender {plan.sender} is not this mesh's uav "
                              f"{self.config.uav_id}")
        if not self._attached or self._transport is None:
            raise RuntimeError("mesh is not open")
        cell = self.plan_cell(plan)
        self._transport.put_plan(self, plan_key(self.config.formation_id, plan.sender, cell),
                                 encode_plan(plan))
        self._count("published")
        return cell

    # ------------------------------------------------------------------ counters

    @property
    def counters(self) -> dict[str, int]:
        """A snapshot of every counter (:data:`COUNTER_KEYS`)."""
        with self._lock:
            return dict(self._counts)

    def _count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self._counts[key] += n

    def handle_plan_bytes(self, key: str, data: bytes | None,
                          decode: Callable[[bytes], Plan] | None = None) -> Plan | None:
        """Validate one sample on a plan key; queue and return the plan, or count the drop.

        The transport calls this (`decode`: its own, decoding a payload once for all its
        meshes); it is public so that tests can feed it keys and bytes no well-behaved
        publisher would produce.
        """
        rx = self._clock()
        with self._lock:
            self._counts["received"] += 1
        reason = self._check_key(key)
        if reason is not None or data is None:
            self._count(reason or "dropped_malformed")
            return None
        if len(data) > MAX_PAYLOAD_BYTES:
            self._count("dropped_oversize")
            return None
        try:
            plan = (decode or self._decode_plan)(data)
        except PlanPayloadError as exc:
            self._count({"version": "dropped_version", "oversize": "dropped_oversize"}.get(
                exc.reason, "dropped_malformed"))
            return None
        parsed = parse_uav_key(key)
        with self._lock:
            self._counts["decoded"] += 1
            if parsed is None or plan.sender != parsed.uav_id:
                self._counts["dropped_key_mismatch"] += 1
                return None
            if plan.sender == self.config.uav_id:
                self._counts["dropped_self"] += 1
                return None
            last = self._last_seq.get(plan.sender)
            if last is not None and plan.seq <= last.seq:
                if plan.t0_s <= last.t0_s:
                    self._counts["dropped_old_seq"] += 1
                    return None
                self._counts["restarts"] += 1
            self._last_seq[plan.sender] = SeqState(plan.seq, plan.t0_s)
            if len(self._queue) >= MAX_QUEUED:
                # nobody polls (a stalled agent) or a flood: the oldest plan goes first
                for i, item in enumerate(self._queue):
                    if item[0] == "plan":
                        del self._queue[i]
                        self._counts["dropped_overflow"] += 1
                        break
            self._queue.append(("plan", plan, rx))
        self.wake()
        return plan

    def _check_key(self, key: str) -> str | None:
        """Why a sample on `key` is no plan of this formation's UAVs, or None."""
        fid = formation_of(key)
        if fid is not None and fid != self.config.formation_id:
            return "dropped_formation"
        parsed = parse_uav_key(key)
        if parsed is None or parsed.leaf != PLAN:
            return "dropped_key_mismatch"
        return None

    def handle_liveliness(self, key: str, put: bool) -> int | None:
        """Queue one liveliness change (PUT: token appeared); returns the uav id or None.

        The zenoh callback calls this; public so that tests can drive presence without a
        network. Own token and keys of other formations are ignored.
        """
        parsed = parse_uav_key(key)
        if (parsed is None or parsed.leaf != ALIVE
                or parsed.formation_id != self.config.formation_id):
            return None
        uav = parsed.uav_id
        if uav == self.config.uav_id:
            return None
        with self._lock:
            self._counts["liveliness_put" if put else "liveliness_delete"] += 1
            if self.config.lockstep:
                return uav  # counted; presence follows the clock (set_alive)
            if not put:
                # a sender that comes back starts its sequence afresh
                self._last_seq.pop(uav, None)
            self._queue.append(("alive", uav, put, self._clock()))
        return uav

    # ------------------------------------------------------------------ agent side

    def poll(
        self,
        t_s: float,
        own_pos_ne: Sequence[float],
        positions_of: Callable[[int, Plan], Sequence[float]] | None = None,
    ) -> MeshInbox:
        """Apply the radio model to what arrived, update presence, return the inbox.

        ``t_s`` is this agent's simulated time, ``own_pos_ne`` its (north_m, east_m).
        A plan that arrived since the last poll is admitted at t_s (blackout at t_s, range
        from the sender's position - ``positions_of(sender, plan)``, by default the plan's
        state0 north/east - to own_pos_ne, loss) and becomes visible once its delivery time
        t_s + latency is <= the t_s of a poll. Joins and leaves are reported in order.
        """
        with self._lock:
            items, self._queue = self._queue, []
            if self.config.lockstep:
                # a plan of this step or later (a faster agent's) waits for a later poll:
                # what is heard at t_s is exactly what was put before t_s, whatever the timing
                later = [it for it in items if sent_at(it) >= t_s - 1e-9]
                self._queue = later
                items = [it for it in items if sent_at(it) < t_s - 1e-9]
        counts: dict[str, int] = dict.fromkeys(COUNTER_KEYS, 0)
        changes = _Liveliness()
        for item in items:
            if item[0] == "traffic":
                self._admit_traffic(item[1], t_s, own_pos_ne, counts)
            elif item[0] == "alive":
                self._apply_liveliness(item, t_s, changes)
            else:
                self._admit_plan(item[1], item[2], t_s, own_pos_ne, positions_of, counts)
        updated = self._deliver(t_s, counts)
        events, plans = self._presence(t_s, changes, counts)
        counts["joins"] = sum(e.kind == "join" for e in events)
        counts["leaves"] = sum(e.kind == "leave" for e in events)
        with self._lock:
            for key, n in counts.items():
                self._counts[key] += n
        return MeshInbox(
            t_s=t_s,
            plans=plans,
            events=tuple(events),
            members=frozenset(uav for uav, p in self._peers.items() if p.present),
            updated=frozenset(updated & set(plans)),
            alive=frozenset(uav for uav, p in self._peers.items() if p.alive),
            traffic=dict(self._traffic),
        )

    def _admit_traffic(self, vs: VehicleStep, t_s: float, own_pos_ne: Sequence[float],
                       counts: dict[str, int]) -> None:
        """The radio model on one position broadcast: dropped, or pending its delivery."""
        delivery, _outcome = self.radio.decide(
            t_s, vs.uav, self.config.uav_id, vs.state[:2], own_pos_ne, vs.k, TRAFFIC_STREAM)
        if delivery is None:
            counts["traffic_dropped_radio"] += 1
        else:
            self._traffic_pending.append((delivery, vs.uav, vs.k, vs))

    def _apply_liveliness(self, item: tuple[Any, ...], t_s: float, changes: _Liveliness,
                          ) -> None:
        """One queued token change: a sender's token appeared (put) or went."""
        _, uav, put, rx = item
        peer = self._peers.setdefault(uav, PeerState())
        if put and not peer.alive:
            peer.alive = True
            peer.alive_since_t_s = t_s
            peer.alive_rx_s = rx
            changes.put[uav] = rx
        elif not put and peer.alive:
            peer.alive = False
            peer.alive_rx_s = rx
            peer.latest = None
            self._pending = [p for p in self._pending if p.plan.sender != uav]
            heapq.heapify(self._pending)
            changes.bounced[uav] = rx

    def _admit_plan(self, plan: Plan, rx: float, t_s: float, own_pos_ne: Sequence[float],
                    positions_of: Callable[[int, Plan], Sequence[float]] | None,
                    counts: dict[str, int]) -> None:
        """The radio model on one plan: dropped (counted by cause), or pending its delivery."""
        if positions_of is None:
            sender_pos: Sequence[float] = (float(plan.state0[0]), float(plan.state0[1]))
        else:
            sender_pos = positions_of(plan.sender, plan)
        delivery, outcome = self.radio.decide(t_s, plan.sender, self.config.uav_id, sender_pos,
                                              own_pos_ne, plan.seq)
        if delivery is None:
            counts[f"dropped_{outcome}"] += 1
            return
        if delivery > t_s:
            counts["delayed"] += 1
        # ordered by delivery time, then sender and seq: never by arrival
        heapq.heappush(self._pending, PendingPlan(delivery, (plan.sender, plan.seq), plan, rx))

    def _deliver(self, t_s: float, counts: dict[str, int]) -> set[int]:
        """Make visible what is due by t_s (plans, then broadcasts); the plans' senders."""
        updated: set[int] = set()
        while self._pending and self._pending[0].delivery_t_s <= t_s:
            p = heapq.heappop(self._pending)
            peer = self._peers.setdefault(p.plan.sender, PeerState())
            peer.latest = p.plan
            peer.delivered_t_s = t_s
            peer.rx_monotonic_s = p.rx_monotonic_s
            updated.add(p.plan.sender)
            counts["delivered"] += 1

        due = [p for p in self._traffic_pending if p[0] <= t_s]
        self._traffic_pending = [p for p in self._traffic_pending if p[0] > t_s]
        for _, uav, k, vs in sorted(due, key=lambda p: (p[1], p[2])):
            old = self._traffic.get(uav)
            if old is None or k > old.k:
                self._traffic[uav] = vs
                counts["traffic_delivered"] += 1
        return updated

    def _presence(self, t_s: float, changes: _Liveliness, counts: dict[str, int],
                  ) -> tuple[list[MeshEvent], dict[int, ReceivedPlan]]:
        """Who is present at t_s: the joins and leaves, and each present sender's plan."""
        timeout = self.config.plan_timeout_s
        put_now, bounced = changes.put, changes.bounced
        events: list[MeshEvent] = []
        plans: dict[int, ReceivedPlan] = {}
        for uav in sorted(self._peers):
            peer = self._peers[uav]
            heard = peer.alive_since_t_s
            if peer.latest is not None:
                heard = max(heard, peer.latest.t0_s)
            now = peer.alive and t_s - heard <= timeout
            was = peer.present
            if was and uav in bounced:
                events.append(MeshEvent("leave", uav, t_s, "liveliness", bounced[uav]))
                was = False
            if was and not now:
                if peer.alive:
                    events.append(MeshEvent("leave", uav, t_s, "timeout"))
                    counts["timeouts"] += 1
                else:
                    events.append(MeshEvent("leave", uav, t_s, "liveliness", peer.alive_rx_s))
            elif now and not was:
                if uav in put_now:
                    events.append(MeshEvent("join", uav, t_s, "liveliness", put_now[uav]))
                else:
                    events.append(MeshEvent("join", uav, t_s, "plan"))
            peer.present = now
            if now and peer.latest is not None:
                plans[uav] = ReceivedPlan(
                    plan=peer.latest,
                    age_s=t_s - peer.latest.t0_s,
                    delivered_t_s=peer.delivered_t_s,
                    rx_monotonic_s=peer.rx_monotonic_s,
                )
        return events, plans


@dataclass
class _Liveliness:
    """The token changes one poll applied: uav -> when its sample arrived (monotonic s)."""

    put: dict[int, float] = field(default_factory=dict)  # tokens that appeared
    bounced: dict[int, float] = field(default_factory=dict)  # tokens that went
