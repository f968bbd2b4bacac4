"""The ground station at run time: links, routing, tlog, own heartbeat, model feeding.

One vehicle-facing link (``--listen``, default ``udpin:0.0.0.0:14550``) and any number of
client links, through which other MAVLink programs share the vehicles (a small MAVLink
router, so QGroundControl, MAVProxy or ``gcs send`` work beside a running monitor):

- ``--relay udpin:HOST:PORT`` serves clients that send first (``gcs send --listen
  udpout:HOST:PORT``, MAVProxy ``--master udpout:HOST:PORT``, QGC with a UDP server link);
- ``--forward udpout:HOST:PORT`` pushes to a listening ground station (QGC on 14550).

Every packet from a vehicle is copied to every client; a packet from a client goes to the
vehicle of its ``target_system`` (all vehicles when it has none or 0). Clients never hear
each other. Everything received, and everything this station sends, is written once to
the tlog.

A receiver thread only moves datagrams from the sockets into memory (a few microseconds
each, and it leaves the interpreter while it waits), so the kernel's buffers never fill
while the main loop decodes, records and draws (about 60 us a message): on a busy host the
station may lag the run, but it loses nothing. Each step handles a bounded batch, so a
backlog cannot starve the heartbeat, the view or the map.
"""

from __future__ import annotations

import gc
import json
import os
import selectors
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from gcs.link import Codec, Endpoint, Received, TlogWriter, UdpLink, raw_bytes
from gcs.model import GcsModel, ModelEvent
from wire.link import recv_datagrams

CLIENT_TTL_S = 10.0  # a relay client silent this long stops getting copies
FORWARD_CHUNK = 1400  # bytes of MAVLink per forwarded datagram (below a typical MTU)
DRAIN_S = 30.0  # at most this long reading the backlog after a stop
STEP_DATAGRAMS = 256  # handled per step


class _Receiver:
    """Sockets -> memory, in its own thread: (link, datagram, address, wall s) in order."""

    def __init__(self, links: list[UdpLink], wall: Callable[[], float]) -> None:
        self.queue: deque[tuple[UdpLink, bytes, tuple[str, int], float]] = deque()
        self.ready = threading.Event()
        self._links = links
        self._wall = wall
        self._stop = threading.Event()
        self._sel = selectors.DefaultSelector()
        for link in links:
            self._sel.register(link.sock, selectors.EVENT_READ, link)
        self._thread = threading.Thread(target=self._run, name="gcs-rx", daemon=True)
        self._thread.start()

    def _sweep(self, link: UdpLink) -> int:
        batch = recv_datagrams(link.sock, 256)
        if batch:
            t = self._wall()
            self.queue.extend((link, data, addr, t) for data, addr in batch)
            self.ready.set()
        return len(batch)

    def _run(self) -> None:
        while not self._stop.is_set():
            for key, _ in self._sel.select(0.1):
                self._sweep(key.data)

    def stop(self) -> None:
        """Stop the thread, then read what the sockets still hold (once)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=5.0)
        for link in self._links:
            while self._sweep(link):
                pass
        self._sel.close()


@dataclass
class StationStats:
    routed_to_clients: int = 0
    routed_to_vehicles: int = 0


class GroundStation:
    """Owns the sockets and the tlog; :meth:`step` does one poll-route-feed round."""

    def __init__(
        self,
        listen: Endpoint,
        model: GcsModel,
        *,
        tlog: Path | None = None,
        tlog_append: bool = False,
        relay: Endpoint | None = None,
        forwards: tuple[Endpoint, ...] = (),
        sysid: int = 255,
        compid: int = 190,
        signing_key: bytes | None = None,
        heartbeat_period_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
    ) -> None:
        self.model = model
        self.codec = Codec(sysid, compid, signing_key)  # what the station itself sends
        self.clock = clock
        self.wall = wall
        self.heartbeat_period_s = heartbeat_period_s
        self.stats = StationStats()
        self._last_hb = -1e9
        self.vehicles = UdpLink(listen, Codec(sysid, compid), clock)
        self.clients: list[UdpLink] = []
        self.tlog: TlogWriter | None = None
        try:
            if relay is not None:
                self.clients.append(UdpLink(relay, Codec(sysid, compid), clock))
            for f in forwards:
                self.clients.append(UdpLink(f, Codec(sysid, compid), clock))
            self.tlog = TlogWriter(tlog, append=tlog_append) if tlog is not None else None
        except Exception:
            self.close()
            raise
        self._rx = _Receiver([self.vehicles, *self.clients], wall)

    # ------------------------------------------------------------------ sending
    def heartbeat_bytes(self) -> bytes:
        return self.codec.encode(mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
            mavlink2.MAV_STATE_ACTIVE, 3,
        ))

    def send_to_vehicles(self, data: bytes, sysid: int | None = None) -> int:
        """Send own bytes (logged) to one vehicle or to all known."""
        n = self.vehicles.send(data, sysid)
        self._log(data)
        return n

    def _log(self, raw: bytes, wall_s: float | None = None) -> None:
        if self.tlog is not None:
            self.tlog.write(raw, self.wall() if wall_s is None else wall_s)

    # ------------------------------------------------------------------ loop
    def step(self, timeout_s: float = 0.05) -> list[ModelEvent]:
        """Wait up to `timeout_s` for traffic, route and record it, feed the model."""
        now = self.clock()
        if now - self._last_hb >= self.heartbeat_period_s:
            self._last_hb = now
            hb = self.heartbeat_bytes()
            self.send_to_vehicles(hb)
            for c in self.clients:  # udpout clients must hear us to answer; relay clients not
                if c.endpoint.mode == "udpout":
                    c.send(hb)
        events: list[ModelEvent] = []
        rx = self._rx
        if not rx.queue:
            rx.ready.wait(max(0.0, timeout_s))
        rx.ready.clear()
        # a bounded batch, in arrival order, grouped in runs of one link
        run: list[Received] = []
        run_link: UdpLink | None = None
        for _ in range(min(STEP_DATAGRAMS, len(rx.queue))):
            link, data, addr, wall_s = rx.queue.popleft()
            if link is not run_link and run_link is not None:
                events.extend(self._handle(run_link, run))
                run = []
            run_link = link
            run.extend(link.accept(data, addr, wall_s))
        if run_link is not None:
            events.extend(self._handle(run_link, run))
        events.extend(self.model.tick(self.clock()))
        return events

    def _handle(self, link: UdpLink, rxs: list[Received]) -> list[ModelEvent]:
        if link is self.vehicles:
            self._from_vehicles(rxs)
        else:
            self._from_client(rxs)
        t = self.clock()
        events: list[ModelEvent] = []
        for r in rxs:
            self._log(r.raw, r.t_wall_s)
            events.extend(self.model.feed(r.msg, t))
        return events

    def _from_vehicles(self, rxs: list[Received]) -> None:
        if not rxs or not self.clients:
            return
        # re-pack per source address, at most FORWARD_CHUNK bytes per datagram (one
        # datagram carries one sender's packets, and never exceeds a safe UDP size)
        chunks: list[bytes] = []
        pending: dict[tuple[str, int], bytearray] = {}
        for rx in rxs:
            buf = pending.setdefault(rx.addr, bytearray())
            if buf and len(buf) + len(rx.raw) > FORWARD_CHUNK:
                chunks.append(bytes(buf))
                buf.clear()
            buf.extend(rx.raw)
        chunks.extend(bytes(b) for b in pending.values() if b)
        targets = [(c, addr) for c in self.clients for addr in c.peers(CLIENT_TTL_S)]
        for data in chunks:
            for c, addr in targets:
                if c.send_to(data, addr):
                    self.stats.routed_to_clients += 1

    def _from_client(self, rxs: list[Received]) -> None:
        for rx in rxs:
            target = int(getattr(rx.msg, "target_system", 0) or 0)
            sent = self.vehicles.send(raw_bytes(rx.msg), target if target else None)
            if target and not sent:  # unknown target: let every vehicle see it
                sent = self.vehicles.send(raw_bytes(rx.msg))
            self.stats.routed_to_vehicles += sent

    def run(
        self,
        duration_s: float | None = None,
        on_tick: Callable[[list[ModelEvent]], None] | None = None,
        should_stop: Callable[[], bool] | None = None,
        tick_s: float = 0.05,
    ) -> None:
        gc.freeze()  # start-up objects out of the collector's reach: no full-collection stalls
        end = None if duration_s is None else self.clock() + duration_s
        while (end is None or self.clock() < end) and not (should_stop and should_stop()):
            wait = tick_s if end is None else max(0.0, min(tick_s, end - self.clock()))
            events = self.step(wait)
            if on_tick is not None:
                on_tick(events)
        self.drain(on_tick)

    def drain(self, on_tick: Callable[[list[ModelEvent]], None] | None = None,
              max_s: float = DRAIN_S) -> None:
        """Handle what is still queued when the station stops (the end of a run finds it
        behind on a busy host), so that the tlog holds it."""
        self._rx.stop()
        end = self.clock() + max_s
        while self._rx.queue and self.clock() < end:
            events = self.step(0.0)
            if on_tick is not None:
                on_tick(events)

    # ------------------------------------------------------------------ status
    def write_snapshot(self, path: Path) -> None:
        """The model as JSON, replaced atomically (readers never see half a file)."""
        snap = self.model.snapshot(self.clock())
        snap["listen"] = self.vehicles.local_url
        snap["clients"] = [
            c.local_url if c.endpoint.mode == "udpin" else str(c.endpoint) for c in self.clients
        ]
        snap["bad_packets"] = self.bad_packets
        snap["tlog_records"] = self.tlog.records if self.tlog else 0
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(snap, indent=1, default=str), encoding="utf-8")
        os.replace(tmp, path)

    @property
    def bad_packets(self) -> int:
        return self.vehicles.codec.stats.bad + sum(c.codec.stats.bad for c in self.clients)

    def close(self) -> None:
        rx = getattr(self, "_rx", None)
        if rx is not None:
            rx.stop()
        for link in [getattr(self, "vehicles", None), *getattr(self, "clients", [])]:
            if link is not None:
                link.close()
        if getattr(self, "tlog", None) is not None:
            self.tlog.close()

    def __enter__(self) -> GroundStation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
