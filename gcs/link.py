"""MAVLink over UDP for the ground station: endpoints, the codec, the socket, the tlog.

pymavlink is used as a codec only (CONTRIBUTING.md): :class:`Codec` turns one UDP datagram
into decoded messages (each keeping its raw bytes) and messages into bytes. Malformed bytes
(bad magic, bad CRC, truncated frames) are dropped and counted, never raised.

:class:`UdpLink` is one socket:

- ``udpin:HOST:PORT`` binds and serves whoever sends to it; it remembers the source address
  of each sysid (a vehicle, or a MAVLink client) and answers there, as PX4's GCS link and
  QGroundControl do.
- ``udpout:HOST:PORT`` sends to one remote (a router, another ground station) from an
  ephemeral port and takes whatever comes back.

A tlog (QGroundControl / MAVProxy telemetry log) is a sequence of records
``[8-byte big-endian uint64 wall-clock µs][one raw MAVLink packet]``; :class:`TlogWriter`
writes the bytes exactly as they were received (or sent).
"""

from __future__ import annotations

import selectors
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from pymavlink.dialects.v20 import common as mavlink2

from wire.link import LinkUrl, open_udp, parse_url, recv_datagrams
from wire.mavlink import Decoder, Encoder
from wire.signing import signing_timestamp

Address = tuple[str, int]

GCS_SYSID = 255
GCS_COMPID = mavlink2.MAV_COMP_ID_MISSIONPLANNER  # 190
AGENT_COMPID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
AUTOPILOT_COMPID = mavlink2.MAV_COMP_ID_AUTOPILOT1  # 1


Endpoint = LinkUrl  # the one URL type (wire.link), under the station's name


# --------------------------------------------------------------------------- codec


@dataclass
class CodecStats:
    packets: int = 0  # well-formed MAVLink packets decoded
    bad: int = 0  # malformed chunks dropped (bad magic/CRC/length, truncated frames)
    unknown: int = 0  # well-formed packets of a message id outside the common dialect


class Codec:
    """Bytes <-> messages: the one codec (`wire.mavlink`) as one ground-station identity.

    Decoding is per datagram: a frame cut by the end of the datagram is malformed, never glued
    to the next one. A well-formed frame of a message outside the `common` dialect is counted
    as unknown and dropped (the station can neither show nor check it).
    """

    def __init__(self, src_system: int = GCS_SYSID, src_component: int = GCS_COMPID,
                 key: bytes | None = None) -> None:
        self._tx = Encoder(src_system, src_component, key=key)  # a key: every frame signed
        self._src = (src_system, src_component)
        self._rx = Decoder()
        self.stats = CodecStats()

    @property
    def src_system(self) -> int:
        return self._src[0]

    @property
    def src_component(self) -> int:
        return self._src[1]

    def encode(self, msg: mavlink2.MAVLink_message) -> bytes:
        """Pack one message with this codec's sysid/compid and the next sequence number."""
        return bytes(self._tx.encode(msg, signing_timestamp(time.time())))

    def decode(self, data: bytes) -> list[mavlink2.MAVLink_message]:
        """All well-formed packets of one datagram; malformed bytes are dropped and counted."""
        out: list[mavlink2.MAVLink_message] = []
        for fr in self._rx.frames(data):
            if fr.msg is not None:
                self.stats.packets += 1
                out.append(fr.msg)
            elif fr.error == "unknown_msg":
                self.stats.unknown += 1
            else:
                self.stats.bad += 1
        return out


def raw_bytes(msg: mavlink2.MAVLink_message) -> bytes:
    """The packet's bytes as received (pymavlink keeps them on decode) or as last packed."""
    return bytes(msg.get_msgbuf())


# --------------------------------------------------------------------------- socket


@dataclass(frozen=True)
class Received:
    """One decoded packet with where and when (wall clock, s) it arrived."""

    t_wall_s: float
    addr: Address
    msg: mavlink2.MAVLink_message

    @property
    def raw(self) -> bytes:
        return raw_bytes(self.msg)


@dataclass
class LinkStats:
    datagrams_in: int = 0
    datagrams_out: int = 0
    send_errors: int = 0


@dataclass
class _Peer:
    addr: Address
    last_seen_s: float
    sysids: set[int] = field(default_factory=set)


RCVBUF_BYTES = 8 << 20  # a formation at 10x sends ~3,000 datagrams/s: ride out stalls


class UdpLink:
    """One UDP socket speaking MAVLink (see the module docstring for the two modes)."""

    def __init__(self, endpoint: Endpoint, codec: Codec | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.endpoint = endpoint
        self.codec = codec or Codec()
        self.stats = LinkStats()
        self._clock = clock
        self._sysid_addr: dict[int, Address] = {}
        self._peers: dict[Address, _Peer] = {}
        # the socket as every link opens it (wire.link); no SO_REUSEADDR, so a second station
        # on the port fails with "address in use" rather than sharing it
        self.sock, self._remote = open_udp(endpoint, RCVBUF_BYTES, reuse_addr=False)

    # -- addresses
    @property
    def local_address(self) -> Address:
        host, port = self.sock.getsockname()[:2]
        return (str(host), int(port))

    @property
    def local_url(self) -> str:
        host, port = self.local_address
        return f"udpin:{host}:{port}"

    def address_of(self, sysid: int) -> Address | None:
        if self._remote is not None:
            return self._remote
        return self._sysid_addr.get(sysid)

    def known_sysids(self) -> list[int]:
        return sorted(self._sysid_addr)

    def peers(self, max_age_s: float | None = None) -> list[Address]:
        """Addresses heard from (udpin), newest first; the remote for udpout."""
        if self._remote is not None:
            return [self._remote]
        now = self._clock()
        items = sorted(self._peers.values(), key=lambda p: -p.last_seen_s)
        return [p.addr for p in items if max_age_s is None or now - p.last_seen_s <= max_age_s]

    # -- I/O
    def fileno(self) -> int:
        return self.sock.fileno()

    def recv_ready(self, wall: Callable[[], float] = time.time) -> list[Received]:
        """Drain every datagram already queued (non-blocking) and decode it."""
        out: list[Received] = []
        while batch := recv_datagrams(self.sock, 256):
            for data, addr in batch:
                out.extend(self.accept(data, addr, wall()))
        return out

    def accept(self, data: bytes, addr: Address, wall_s: float) -> list[Received]:
        """One datagram received from `addr` at wall time `wall_s`: its messages (bad bytes
        dropped and counted by the codec), and the peer and sysid it came from learnt."""
        self.stats.datagrams_in += 1
        msgs = self.codec.decode(data)
        if not msgs:
            return []
        peer = self._peers.get(addr)
        if peer is None:
            peer = self._peers[addr] = _Peer(addr, self._clock())
        peer.last_seen_s = self._clock()
        out = []
        for m in msgs:
            sysid = int(m.get_srcSystem())
            peer.sysids.add(sysid)
            self._sysid_addr[sysid] = addr
            out.append(Received(wall_s, addr, m))
        return out

    def recv(self, timeout_s: float, wall: Callable[[], float] = time.time) -> list[Received]:
        """Wait up to `timeout_s` for traffic, then drain it."""
        with selectors.DefaultSelector() as sel:
            sel.register(self.sock, selectors.EVENT_READ)
            sel.select(max(0.0, timeout_s))
        return self.recv_ready(wall)

    def send_to(self, data: bytes, addr: Address) -> bool:
        try:
            self.sock.sendto(data, addr)
        except OSError:
            self.stats.send_errors += 1
            return False
        self.stats.datagrams_out += 1
        return True

    def send(self, data: bytes, sysid: int | None = None) -> int:
        """Send to the address of `sysid`, or to every known address (sysid None or 0).

        Returns the number of datagrams sent (0 if the sysid was never heard).
        """
        if self._remote is not None:
            return int(self.send_to(data, self._remote))
        if sysid:
            addr = self._sysid_addr.get(sysid)
            return int(self.send_to(data, addr)) if addr else 0
        addrs = {a for a in self._sysid_addr.values()}
        return sum(self.send_to(data, a) for a in sorted(addrs))

    def send_to_sysids(self, data: bytes, sysids: set[int]) -> int:
        """Send once to each distinct address that serves any of `sysids`."""
        if self._remote is not None:
            return int(self.send_to(data, self._remote))
        addrs = {self._sysid_addr[s] for s in sysids if s in self._sysid_addr}
        return sum(self.send_to(data, a) for a in sorted(addrs))

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> UdpLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_link(url: str, codec: Codec | None = None) -> UdpLink:
    """Parse and open; an address in use or unresolvable host raises OSError."""
    return UdpLink(parse_url(url), codec)


# --------------------------------------------------------------------------- tlog

_TS = struct.Struct(">Q")


def whole_records(data: bytes) -> int:
    """The length of `data`'s leading whole tlog records: where a record cut short (a
    station killed while writing it) begins, or the end. Framing only (marker and length),
    as far as it is well formed."""
    pos, n = 0, len(data)
    while pos + 8 + 2 <= n:
        marker, length = data[pos + 8], data[pos + 9]
        if marker == 0xFD:  # MAVLink 2: signed when incompat_flags says so
            if pos + 11 > n:
                return pos
            size = 12 + length + (13 if data[pos + 10] & 0x01 else 0)
        elif marker == 0xFE:
            size = 8 + length
        else:
            return n  # not framing it knows: left as it is, the reader resynchronises
        if pos + 8 + size > n:
            return pos
        pos += 8 + size
    return pos


class TlogWriter:
    """Writes ``[uint64 BE µs][raw packet]`` records; flushed at least once a second. With
    `append`, after the whole records of an existing tlog (a restarted station: one record
    cut short by its predecessor's death is dropped); `start_offset` is where this
    writer's records begin."""

    def __init__(self, path: str | Path, flush_s: float = 1.0, append: bool = False) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.start_offset = 0
        if append and self.path.exists():
            with open(self.path, "r+b") as f:
                self.start_offset = whole_records(f.read())
                f.truncate(self.start_offset)
        self._f: BinaryIO = open(self.path, "ab" if append else "wb")  # noqa: SIM115
        self._flush_s = flush_s
        self._last_flush = time.monotonic()
        self.records = 0

    def write(self, raw: bytes, t_wall_s: float) -> None:
        self._f.write(_TS.pack(int(t_wall_s * 1e6)))
        self._f.write(raw)
        self.records += 1
        now = time.monotonic()
        if now - self._last_flush >= self._flush_s:
            self._f.flush()
            self._last_flush = now

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            self._f.close()

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
