"""The I/O shell: one :class:`VehicleNode` per vehicle, one selector loop for all of them.

A node wires one pure :class:`~vehicle_sim.autopilot.Autopilot` to its links (GCS = 0,
API = 1): datagrams are cut into frames, checked (signing), learned (routing and peers),
forwarded and/or handed to the autopilot; replies go back to the sender's address, streams
and announcements to every destination of every link. :func:`run` serves any number of nodes
from one thread: it integrates all plants up to the simulated now (vectorised), sends what is
due, and sleeps in `select` until the next stream is due or a datagram arrives.
"""

from __future__ import annotations

import gc
import heapq
import logging
import math
import selectors
import time
from collections.abc import Callable, Sequence

from vehicle_sim.autopilot import HANDLED_IDS, Autopilot, advance_fleet
from vehicle_sim.clock import SimClock
from vehicle_sim.messages import (
    TARGETED_IDS,
    Encoder,
    decode_frame,
    mavlink,
    scan_datagram,
    target_of,
)
from vehicle_sim.router import Router
from wire.link import Addr, UdpLink
from wire.signing import SigningVerifier, signing_timestamp

__all__ = ["API", "GCS", "DueQueue", "SendLateness", "VehicleNode", "catch_up", "run"]

log = logging.getLogger(__name__)

GCS, API = 0, 1
COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1
# with signing on, only these may arrive unsigned (mavlink.io: radio status from a modem)
UNSIGNED_OK = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS})
MAX_BATCH = 64  # datagrams per socket per loop turn: floods cannot starve the schedule
MAX_SLEEP_S = 0.2  # wall; bounds how late a stop request is noticed
MAX_CATCHUP_S = 2.0  # simulated; a loop later than this skips stream samples


# Decoded: what the autopilot handles and what carries a target to route by. Any other frame
# (a companion's NAMED_VALUE_*, DEBUG_FLOAT_ARRAY, STATUSTEXT: most of an agent's traffic)
# is routed by its header alone, as MAVLink routers do, and forwarded as its bytes.
DECODED_IDS = HANDLED_IDS | TARGETED_IDS

class VehicleNode:
    def __init__(self, autopilot: Autopilot, links: Sequence[UdpLink], key: bytes | None = None,
                 companion_link: int | None = API,
                 wall_time: Callable[[], float] = time.time) -> None:
        self.autopilot = autopilot
        self.links = list(links)
        self.sysid = autopilot.sysid
        self._wall = wall_time
        self.encoders = [Encoder(self.sysid, COMPID, link_id=i, key=key)
                         for i in range(len(self.links))]
        self._decoder = mavlink.MAVLink(None)
        self.verifier = SigningVerifier(key) if key is not None else None
        self.router = Router(self.sysid, COMPID, len(self.links), companion_link)

    # ------------------------------------------------------------------ output

    def _encode(self, li: int, msg: mavlink.MAVLink_message) -> bytes:
        return self.encoders[li].encode(msg, signing_timestamp(self._wall()))

    def _send(self, li: int, buf: bytes, addrs: Sequence[Addr]) -> None:
        c = self.autopilot.counters
        link = self.links[li]
        for addr in addrs:
            if link.send_to(buf, addr):
                c.tx_packets += 1
            else:
                c.tx_errors += 1

    def send_on(self, li: int, msg: mavlink.MAVLink_message) -> None:
        """Encode `msg` for link `li` and send it to every destination of that link."""
        dests = self.links[li].destinations(self._wall())
        if dests:
            self._send(li, self._encode(li, msg), dests)

    def broadcast(self, msg: mavlink.MAVLink_message) -> None:
        for li in range(len(self.links)):
            self.send_on(li, msg)

    def flush_announcements(self) -> None:
        for msg in self.autopilot.take_announcements():
            self.broadcast(msg)

    def pump(self, t_s: float, fast: bool | None = None) -> None:
        """Send the streams due at `t_s` (`fast`: see StreamSchedule.due), then announcements."""
        ap = self.autopilot
        built: dict[int, mavlink.MAVLink_message] = {}
        snap = None
        now = self._wall()
        for li, link in enumerate(self.links):
            due = ap.due_ids(li, t_s, fast)
            if not due:
                continue
            dests = link.destinations(now)
            if not dests:
                continue  # nobody to send to (yet): the schedule moved on, nothing is built
            for mid in due:
                msg = built.get(mid)
                if msg is None:
                    snap = snap or ap.snapshot()
                    msg = built[mid] = ap.build(mid, snap)
                self._send(li, self._encode(li, msg), dests)
        self.flush_announcements()

    def next_due_s(self) -> float:
        return self.autopilot.next_due_s()

    # ------------------------------------------------------------------ input

    def on_datagram(self, li: int, data: bytes, addr: Addr, t_s: float) -> None:
        ap = self.autopilot
        c = ap.counters
        c.rx_datagrams += 1
        c.rx_bytes += len(data)
        now = self._wall()
        for fr in scan_datagram(data):
            if fr.error is not None:
                c.add(fr.error)
                continue
            if self.verifier is not None:
                why = self.verifier.verify(fr.raw, fr.sysid, fr.compid, signing_timestamp(now))
                if why is not None and not (why == "unsigned" and fr.msgid in UNSIGNED_OK):
                    c.add(why)
                    continue
            if fr.msgid in DECODED_IDS:
                fr = decode_frame(fr, self._decoder)
                if fr.error is not None:
                    c.add(fr.error)
                    continue
            c.rx_frames += 1
            if fr.sysid == self.sysid and fr.compid == COMPID:
                c.own_echo += 1  # our own frames coming back: a loop somewhere
                continue
            self.links[li].learn(addr, now)
            self.router.learn(li, fr.sysid, fr.compid)
            msg = fr.msg
            route = self.router.route(li, None if msg is None else target_of(msg))
            for out in route.forward:
                dests = self.links[out].destinations(now)
                if dests:
                    c.forwarded += 1
                    self._send(out, fr.raw, dests)
            if route.wrong_target:
                c.wrong_target += 1
            if not route.local:
                continue
            if msg is None:
                c.unhandled += 1  # what handle() would have said
                continue
            try:
                replies = ap.handle(msg, li, t_s)
            except Exception:  # a handler bug must not take the vehicle down: count, log once
                c.handler_error += 1
                if c.handler_error == 1:
                    log.exception("vehicle %d: error handling %s", self.sysid, msg.get_type())
                continue
            for reply in replies:
                self._send(li, self._encode(li, reply), [addr])
        self.flush_announcements()

    def close(self) -> None:
        for link in self.links:
            link.close()


class DueQueue:
    """Nodes ordered by their next due stream time (a heap with lazy invalidation)."""

    def __init__(self, nodes: Sequence[VehicleNode]) -> None:
        self.nodes = nodes
        self._queued: dict[int, float] = {}
        self._heap: list[tuple[float, int]] = []
        for i in range(len(nodes)):
            self.update(i)

    def update(self, i: int) -> None:
        due = self.nodes[i].next_due_s()
        if self._queued.get(i) != due:
            self._queued[i] = due
            heapq.heappush(self._heap, (due, i))

    def peek(self) -> float:
        while self._heap:
            due, i = self._heap[0]
            if self._queued.get(i) == due:
                return due
            heapq.heappop(self._heap)  # stale entry
        return math.inf

    def pop_due(self, t_s: float) -> list[int]:
        """Nodes due at or before `t_s` (their entries are removed)."""
        out = []
        while self.peek() <= t_s + 1e-9:
            _, i = heapq.heappop(self._heap)
            del self._queued[i]
            out.append(i)
        return out


class SendLateness:
    """How late (wall ms) each due stream sample went out: the host's own account of its
    schedule, so a reader of its telemetry can tell a late host from a wrong schedule.
    A histogram (0.5 ms bins to 1 s), so an hour-long run keeps a few kB."""

    LATE_MS = 10.0  # a 10 Hz stream's ±10 % tolerance
    BIN_MS = 0.5
    N_BINS = 2000  # the last bin holds everything later than 1 s

    def __init__(self, clock: SimClock) -> None:
        self.clock = clock
        self.counts = [0] * (self.N_BINS + 1)
        self.max_ms = 0.0

    def record(self, due_s: float, n_nodes: int) -> None:
        late_ms = max(-self.clock.wall_until(due_s), 0.0) * 1000.0
        self.counts[min(int(late_ms / self.BIN_MS), self.N_BINS)] += n_nodes
        self.max_ms = max(self.max_ms, late_ms)

    def _quantile_ms(self, q: float) -> float:
        """Upper edge of the bin holding quantile `q` (an upper bound, within 0.5 ms)."""
        need, seen = q * sum(self.counts), 0
        for i, c in enumerate(self.counts):
            seen += c
            if seen >= need:
                return min((i + 1) * self.BIN_MS, self.max_ms)
        return self.max_ms

    def summary(self) -> dict[str, float | int]:
        n = sum(self.counts)
        if n == 0:
            return {"sends": 0}
        late = sum(self.counts[int(self.LATE_MS / self.BIN_MS):])  # bins starting at >= 10 ms
        return {"sends": n, "p50_ms": round(self._quantile_ms(0.5), 3),
                "p95_ms": round(self._quantile_ms(0.95), 3), "max_ms": round(self.max_ms, 3),
                "late_share": round(late / n, 4)}


def catch_up(nodes: Sequence[VehicleNode], queue: DueQueue, t_s: float,
             lateness: SendLateness | None = None) -> None:
    """Send every stream sample due up to `t_s`, each with the state at its own due time
    (far behind, at most MAX_CATCHUP_S of them), then integrate every plant up to `t_s`."""
    aps = [n.autopilot for n in nodes]
    while (due := queue.peek()) <= t_s:
        due = max(due, t_s - MAX_CATCHUP_S)
        batch = queue.pop_due(due)
        if lateness is not None:
            lateness.record(due, len(batch))
        advance_fleet(aps, due)
        for i in batch:  # fast streams first: they set the jitter
            nodes[i].pump(due, fast=True)
        for i in batch:
            nodes[i].pump(due, fast=False)
            queue.update(i)
    advance_fleet(aps, t_s)
    for node in nodes:
        if node.autopilot.has_announcements:
            node.flush_announcements()


def run(nodes: Sequence[VehicleNode], clock: SimClock, duration_s: float | None = None,
        should_stop: Callable[[], bool] = lambda: False,
        lateness: SendLateness | None = None) -> float:
    """Serve `nodes` until `should_stop()` or simulated `duration_s`; returns the final time.

    Each turn sends what fell due since the last one at its own simulated time (state and
    stamp on the grid even when the loop wakes late; far behind, it collapses into one send
    now), integrates every plant up to now, then sleeps until the next due time or a datagram.
    Only the nodes that are due are visited, so a host's cost grows with its traffic, not
    with the number of wake-ups times the number of vehicles. `lateness`, if given, records
    how late each due sample went out after the first turn (start-up is not the schedule's).
    """
    gc.freeze()  # start-up objects out of the collector's reach: no full-collection stalls
    aps = [n.autopilot for n in nodes]
    queue = DueQueue(nodes)
    sel = selectors.DefaultSelector()
    for i, node in enumerate(nodes):
        for li, link in enumerate(node.links):
            sel.register(link.sock, selectors.EVENT_READ, (i, li))
    end = math.inf if duration_s is None else duration_s
    t = 0.0
    first = True
    try:
        while not should_stop():
            t = min(clock.now_s(), end)
            catch_up(nodes, queue, t, None if first else lateness)
            first = False
            if t >= end:
                break
            timeout = min(max(clock.wall_until(min(queue.peek(), end)), 0.0), MAX_SLEEP_S)
            events = sel.select(timeout)
            if not events:
                continue
            t = min(clock.now_s(), end)
            advance_fleet(aps, t)
            for key, _ in events:
                i, li = key.data
                node = nodes[i]
                for data, addr in node.links[li].recv_batch(MAX_BATCH):
                    node.on_datagram(li, data, addr, t)
                queue.update(i)  # a SET_MESSAGE_INTERVAL may have moved its next due time
    finally:
        sel.close()
    return t
