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

import errno
import selectors
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from pymavlink.dialects.v20 import common as mavlink2

from formation_core.errors import ConfigError

Address = tuple[str, int]

GCS_SYSID = 255
GCS_COMPID = mavlink2.MAV_COMP_ID_MISSIONPLANNER  # 190
AGENT_COMPID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
AUTOPILOT_COMPID = mavlink2.MAV_COMP_ID_AUTOPILOT1  # 1
MAX_DATAGRAM = 65535


@dataclass(frozen=True)
class Endpoint:
    """A pymavlink-style UDP URL: ``udpin:HOST:PORT`` (bind) or ``udpout:HOST:PORT`` (send)."""

    mode: str  # "udpin" | "udpout"
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.mode}:{self.host}:{self.port}"


def parse_url(url: str) -> Endpoint:
    """Parse ``udpin:HOST:PORT`` / ``udpout:HOST:PORT`` (``udp:`` is udpin, as in mavutil).

    Raises :class:`ConfigError` with a one-line message naming the URL. Port 0 is allowed
    for ``udpin`` (the system picks a free port; read :attr:`UdpLink.local_address`).
    """
    parts = url.strip().split(":")
    if len(parts) != 3:
        raise ConfigError(f"{url!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
    mode, host, port_s = parts
    mode = {"udp": "udpin"}.get(mode, mode)
    if mode not in ("udpin", "udpout"):
        raise ConfigError(f"{url!r}: scheme must be udpin or udpout (got {mode!r})")
    if not host:
        raise ConfigError(f"{url!r}: missing host")
    try:
        port = int(port_s)
    except ValueError:
        raise ConfigError(f"{url!r}: port must be an integer (got {port_s!r})") from None
    lo = 0 if mode == "udpin" else 1
    if not lo <= port <= 65535:
        raise ConfigError(f"{url!r}: port must be in {lo}..65535 (got {port})")
    return Endpoint(mode, host, port)


# --------------------------------------------------------------------------- codec


@dataclass
class CodecStats:
    packets: int = 0  # well-formed MAVLink packets decoded
    bad: int = 0  # malformed chunks dropped (bad magic/CRC/length, truncated frames)
    unknown: int = 0  # well-formed packets of a message id outside the common dialect


class Codec:
    """Bytes <-> messages with the MAVLink 2 `common` dialect; no sockets.

    Decoding is per datagram: a frame cut by the end of the datagram is malformed, so the
    parser's buffer is reset after each datagram rather than glued to the next one.
    """

    def __init__(self, src_system: int = GCS_SYSID, src_component: int = GCS_COMPID) -> None:
        self._tx = mavlink2.MAVLink(None, src_system, src_component)
        self._rx = mavlink2.MAVLink(None)
        self._rx.robust_parsing = True
        self.stats = CodecStats()

    @property
    def src_system(self) -> int:
        return int(self._tx.srcSystem)

    @property
    def src_component(self) -> int:
        return int(self._tx.srcComponent)

    def encode(self, msg: mavlink2.MAVLink_message) -> bytes:
        """Pack one message with this codec's sysid/compid and the next sequence number."""
        buf = bytes(msg.pack(self._tx))
        self._tx.seq = (self._tx.seq + 1) % 256
        return buf

    def decode(self, data: bytes) -> list[mavlink2.MAVLink_message]:
        """All well-formed packets of one datagram; malformed bytes are dropped and counted."""
        out: list[mavlink2.MAVLink_message] = []
        try:
            msgs = self._rx.parse_buffer(data) or []
        except Exception:  # pymavlink raises a few non-MAVError types on odd input
            msgs = []
            self.stats.bad += 1
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.stats.bad += 1
                continue
            if isinstance(m, mavlink2.MAVLink_unknown):
                self.stats.unknown += 1
            self.stats.packets += 1
            out.append(m)
        if self._rx.buf_len() > 0:  # a truncated frame at the end of the datagram
            self.stats.bad += 1
        self._rx.buf = bytearray()
        self._rx.buf_index = 0
        self._rx.expected_length = mavlink2.HEADER_LEN_V1 + 2
        self._rx.have_prefix_error = False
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


def _grow_receive_buffer(sock: socket.socket) -> None:
    """Ask for a large receive buffer (beyond rmem_max when allowed: SO_RCVBUFFORCE needs
    CAP_NET_ADMIN), so a busy moment of this process does not drop telemetry."""
    force = getattr(socket, "SO_RCVBUFFORCE", None)
    for opt in (force, socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, RCVBUF_BYTES)
            return
        except OSError:
            continue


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
        self._remote: Address | None = None
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        _grow_receive_buffer(self.sock)
        try:
            if endpoint.mode == "udpin":
                self.sock.bind((endpoint.host, endpoint.port))
            else:
                self._remote = (socket.gethostbyname(endpoint.host), endpoint.port)
                self.sock.bind(("0.0.0.0", 0))
        except OSError:
            self.sock.close()
            raise
        self.sock.setblocking(False)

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
        while True:
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # ICMP port unreachable after a send, etc.
                if exc.errno in (errno.ECONNREFUSED, errno.ECONNRESET):
                    continue
                raise
            self.stats.datagrams_in += 1
            t = wall()
            addr = (str(addr[0]), int(addr[1]))
            msgs = self.codec.decode(data)
            if msgs:
                peer = self._peers.get(addr)
                if peer is None:
                    peer = self._peers[addr] = _Peer(addr, self._clock())
                peer.last_seen_s = self._clock()
                for m in msgs:
                    sysid = int(m.get_srcSystem())
                    peer.sysids.add(sysid)
                    self._sysid_addr[sysid] = addr
                    out.append(Received(t, addr, m))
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


class TlogWriter:
    """Appends ``[uint64 BE µs][raw packet]`` records; flushed at least once a second."""

    def __init__(self, path: str | Path, flush_s: float = 1.0) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: BinaryIO = open(self.path, "wb")  # noqa: SIM115 (closed in close())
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
