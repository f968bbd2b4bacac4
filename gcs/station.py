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
"""

from __future__ import annotations

import gc
import json
import os
import selectors
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from gcs.link import Codec, Endpoint, Received, TlogWriter, UdpLink, raw_bytes
from gcs.model import GcsModel, ModelEvent

CLIENT_TTL_S = 10.0  # a relay client silent this long stops getting copies
FORWARD_CHUNK = 1400  # bytes of MAVLink per forwarded datagram (below a typical MTU)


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
        relay: Endpoint | None = None,
        forwards: tuple[Endpoint, ...] = (),
        sysid: int = 255,
        compid: int = 190,
        heartbeat_period_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
    ) -> None:
        self.model = model
        self.codec = Codec(sysid, compid)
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
            self.tlog = TlogWriter(tlog) if tlog is not None else None
        except Exception:
            self.close()
            raise
        self._sel = selectors.DefaultSelector()
        self._sel.register(self.vehicles.sock, selectors.EVENT_READ, self.vehicles)
        for c in self.clients:
            self._sel.register(c.sock, selectors.EVENT_READ, c)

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

    def _log(self, raw: bytes) -> None:
        if self.tlog is not None:
            self.tlog.write(raw, self.wall())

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
        for key, _ in self._sel.select(max(0.0, timeout_s)):
            link: UdpLink = key.data
            rxs = link.recv_ready(self.wall)
            if link is self.vehicles:
                self._from_vehicles(rxs)
            else:
                self._from_client(rxs)
            t = self.clock()
            for rx in rxs:
                self._log(rx.raw)
                events.extend(self.model.feed(rx.msg, t))
        events.extend(self.model.tick(self.clock()))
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
        sel = getattr(self, "_sel", None)
        if sel is not None:
            sel.close()
        for link in [getattr(self, "vehicles", None), *getattr(self, "clients", [])]:
            if link is not None:
                link.close()
        if getattr(self, "tlog", None) is not None:
            self.tlog.close()

    def __enter__(self) -> GroundStation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
