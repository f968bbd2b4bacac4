"""UDP links in pymavlink's URL syntax, non-blocking.

- ``udpout:HOST:PORT`` — send to HOST:PORT from an ephemeral local port (PX4's GCS/API links);
- ``udpin:HOST:PORT`` (or ``udp:``) — listen on HOST:PORT.

Either way the link also answers every address a valid packet came from ("peers", at most
:data:`MAX_PEERS`, forgotten after :data:`PEER_TIMEOUT_S` of silence): replies go to the
sender, streams and forwarded traffic to the configured remote and all live peers.
"""

from __future__ import annotations

import contextlib
import ipaddress
import os
import socket
from collections import deque
from dataclasses import dataclass, replace

from formation_core.errors import ConfigError

__all__ = ["LinkUrl", "MemoryLink", "UdpLink", "WakePipe", "open_udp", "parse_url",
           "recv_datagrams"]

MAX_PEERS = 8
PEER_TIMEOUT_S = 30.0  # wall seconds
RCVBUF_BYTES = 1 << 20
MAX_DATAGRAM = 65535

Addr = tuple[str, int]


@dataclass(frozen=True)
class LinkUrl:
    mode: str  # "udpout" | "udpin"
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.mode}:{self.host}:{self.port}"

    def with_port_offset(self, k: int) -> LinkUrl:
        return replace(self, port=self.port + k)


def parse_url(url: str) -> LinkUrl:
    """A pymavlink-style UDP URL: ``udpin:HOST:PORT`` (bind) or ``udpout:HOST:PORT`` (send);
    ``udp:`` is udpin, as in mavutil. HOST is an IPv4 address or a host name (resolved when
    the link opens; ``localhost`` is 127.0.0.1). Port 0 is allowed for ``udpin`` (the system
    picks a free port). ConfigError (one line, naming the URL) for anything else."""
    parts = url.strip().split(":")
    if len(parts) != 3 or parts[0] not in ("udpout", "udpin", "udp"):
        raise ConfigError(f"bad link URL {url!r}: want udpout:HOST:PORT or udpin:HOST:PORT")
    mode, host, port_s = parts
    mode = "udpin" if mode == "udp" else mode
    if not host:
        raise ConfigError(f"bad link URL {url!r}: missing host")
    try:
        port = int(port_s)
    except ValueError:
        raise ConfigError(f"bad link URL {url!r}: port {port_s!r} is not a number") from None
    lo = 0 if mode == "udpin" else 1
    if not lo <= port <= 65535:
        raise ConfigError(f"bad link URL {url!r}: port must be {lo}..65535")
    return LinkUrl(mode, "127.0.0.1" if host == "localhost" else host, port)


def grow_receive_buffer(sock: socket.socket, nbytes: int) -> None:
    """Ask for a large receive buffer (beyond rmem_max when allowed: SO_RCVBUFFORCE needs
    CAP_NET_ADMIN), so a busy moment of this process does not drop datagrams."""
    force = getattr(socket, "SO_RCVBUFFORCE", None)
    for opt in (force, socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, nbytes)
            return
        except OSError:
            continue


def open_udp(url: LinkUrl, rcvbuf_bytes: int = RCVBUF_BYTES, reuse_addr: bool = True
             ) -> tuple[socket.socket, Addr | None]:
    """The non-blocking socket of a link and its fixed remote (udpout) or None (udpin).

    udpin binds HOST:PORT; udpout resolves HOST and binds an ephemeral port on loopback for a
    loopback remote, else on every interface. Raises OSError (address in use, unknown host)
    with the socket closed.
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        grow_receive_buffer(sock, rcvbuf_bytes)
        if url.mode == "udpin":
            if reuse_addr:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((url.host, url.port))
            remote = None
        else:
            host = socket.gethostbyname(url.host)
            sock.bind(("127.0.0.1" if ipaddress.IPv4Address(host).is_loopback else "0.0.0.0", 0))
            remote = (host, url.port)
    except OSError:
        sock.close()
        raise
    sock.setblocking(False)
    return sock, remote


def recv_datagrams(sock: socket.socket, max_n: int) -> list[tuple[bytes, Addr]]:
    """Up to `max_n` datagrams already queued on a non-blocking socket (never blocks)."""
    out: list[tuple[bytes, Addr]] = []
    for _ in range(max_n):
        try:
            data, addr = sock.recvfrom(MAX_DATAGRAM)
        except (BlockingIOError, InterruptedError):
            break
        except OSError:  # e.g. ICMP port unreachable reported on the socket
            continue
        out.append((data, (str(addr[0]), int(addr[1]))))
    return out


class UdpLink:
    def __init__(self, url: LinkUrl, name: str) -> None:
        self.url = url
        self.name = name
        try:
            self.sock, self.remote = open_udp(url)
        except OSError as exc:
            raise ConfigError(f"{name} link {url}: {exc.strerror or exc}") from None
        self._peers: dict[Addr, float] = {}
        self.tx_errors = 0

    @property
    def local_addr(self) -> Addr:
        host, port = self.sock.getsockname()[:2]
        return str(host), int(port)

    def learn(self, addr: Addr, now_wall_s: float) -> None:
        if addr == self.remote:
            return
        if addr not in self._peers and len(self._peers) >= MAX_PEERS:
            oldest = min(self._peers, key=self._peers.__getitem__)
            del self._peers[oldest]
        self._peers[addr] = now_wall_s

    def destinations(self, now_wall_s: float) -> list[Addr]:
        stale = [a for a, t in self._peers.items() if now_wall_s - t > PEER_TIMEOUT_S]
        for a in stale:
            del self._peers[a]
        out = list(self._peers)
        if self.remote is not None:
            out.insert(0, self.remote)
        return out

    def send_to(self, buf: bytes, addr: Addr) -> bool:
        try:
            self.sock.sendto(buf, addr)
            return True
        except OSError:  # full buffer, unreachable, ...: drop and count
            self.tx_errors += 1
            return False

    def recv_batch(self, max_n: int) -> list[tuple[bytes, Addr]]:
        return recv_datagrams(self.sock, max_n)

    def close(self) -> None:
        self.sock.close()


class MemoryLink:
    """One end of an in-process datagram pipe, with :class:`UdpLink`'s interface.

    `sim` joins each vehicle to its agent with a pair of these, so both shells run their own
    MAVLink code on the same bytes as over UDP, without a socket. Lossless and in order.
    """

    def __init__(self, name: str, local_addr: Addr) -> None:
        self.name = name
        self.remote: Addr | None = None
        self.peer: MemoryLink | None = None
        self.tx_errors = 0
        self._local = local_addr
        self._inbox: deque[tuple[bytes, Addr]] = deque()

    @classmethod
    def pair(cls, a: str, b: str, port: int) -> tuple[MemoryLink, MemoryLink]:
        """Two joined ends; `port` only tells pairs apart in addresses."""
        end_a, end_b = cls(a, ("memory", 2 * port)), cls(b, ("memory", 2 * port + 1))
        end_a.peer, end_b.peer = end_b, end_a
        end_a.remote, end_b.remote = end_b.local_addr, end_a.local_addr
        return end_a, end_b

    @property
    def local_addr(self) -> Addr:
        return self._local

    @property
    def pending(self) -> int:
        return len(self._inbox)

    def learn(self, addr: Addr, now_wall_s: float) -> None:
        pass  # one fixed peer

    def destinations(self, now_wall_s: float) -> list[Addr]:
        return [] if self.remote is None else [self.remote]

    def send_to(self, buf: bytes, addr: Addr) -> bool:
        if self.peer is None or addr != self.peer.local_addr:
            self.tx_errors += 1
            return False
        self.peer._inbox.append((bytes(buf), self._local))
        return True

    def recv_batch(self, max_n: int) -> list[tuple[bytes, Addr]]:
        out = []
        while self._inbox and len(out) < max_n:
            out.append(self._inbox.popleft())
        return out

    def close(self) -> None:
        self._inbox.clear()


class WakePipe:
    """A self-pipe: zenoh's callback threads `set()` it, a select loop waits on `fileno()`
    beside its sockets and `clear()`s it, instead of polling on a timer."""

    def __init__(self) -> None:
        self._r, self._w = os.pipe()
        os.set_blocking(self._r, False)
        os.set_blocking(self._w, False)

    def fileno(self) -> int:
        return self._r

    def set(self) -> None:
        with contextlib.suppress(OSError):  # full: a wake-up is pending anyway
            os.write(self._w, b"x")

    def clear(self) -> None:
        with contextlib.suppress(OSError):
            while os.read(self._r, 4096):
                pass

    def close(self) -> None:
        for fd in (self._r, self._w):
            with contextlib.suppress(OSError):
                os.close(fd)
