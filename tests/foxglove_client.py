"""A Foxglove WebSocket client for the tests, written against the protocol's spec
(foxglove/ws-protocol docs/spec.md), not the SDK: JSON `serverInfo` and `advertise` from the
server, `subscribe` from the client, binary Message Data (opcode 0x01: uint32 subscription
id, uint64 log time in ns, payload) and Time (0x02: uint64 ns), little-endian.

It offers the spec's subprotocol `foxglove.websocket.v1` and `foxglove.sdk.v1`: the SDK's
server (foxglove-sdk 0.30) accepts only the latter (a bare `foxglove.websocket.v1` handshake
is refused with HTTP 400), and speaks the same messages under it."""

from __future__ import annotations

import json
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
OP_MESSAGE_DATA, OP_TIME = 0x01, 0x02


@dataclass
class Received:
    server_info: dict[str, Any] | None = None
    subprotocol: str | None = None
    channels: dict[str, dict[str, Any]] = field(default_factory=dict)  # by topic
    messages: list[tuple[str, int, bytes]] = field(default_factory=list)  # topic, ns, payload
    times_ns: list[int] = field(default_factory=list)
    error: str | None = None
    closed: bool = False  # by the server


class FoxgloveClient:
    """Connects, waits for the channels it wants, subscribes to them and records what comes,
    in a thread of its own (`start`), until `stop`. `stalled=True`: subscribes, then never
    reads again (its receive buffer and the library's queue kept tiny)."""

    def __init__(self, url: str, topics: list[str], stalled: bool = False) -> None:
        self.url = url
        self.topics = topics
        self.stalled = stalled
        self.got = Received()
        self._subs: dict[int, str] = {}
        self._stop = threading.Event()
        self._ws: ClientConnection | None = None
        self.subscribed = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> FoxgloveClient:
        self._thread.start()
        return self

    def stop(self) -> Received:
        self._stop.set()
        if self._ws is not None:
            self._ws.close()
        self._thread.join(timeout=30)
        return self.got

    def wait_for(self, done: Callable[[Received], bool], timeout_s: float) -> None:
        """Poll `done(received)` until it holds (AssertionError after `timeout_s`)."""
        deadline = time.monotonic() + timeout_s
        while not done(self.got):
            assert self.got.error is None, self.got.error
            assert time.monotonic() < deadline, f"{self.url}: not within {timeout_s} s"
            time.sleep(0.1)

    def _connect(self) -> ClientConnection:
        deadline = time.monotonic() + 300
        while True:
            try:
                if self.stalled:
                    sock = socket.create_connection(_hostport(self.url), timeout=10)
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
                    return connect(self.url, sock=sock, subprotocols=SUBPROTOCOLS,
                                   max_size=None, max_queue=1, open_timeout=10, proxy=None)
                return connect(self.url, subprotocols=SUBPROTOCOLS, max_size=None, proxy=None,
                               open_timeout=10)
            except OSError:
                if time.monotonic() > deadline or self._stop.is_set():
                    raise
                time.sleep(0.2)

    def _run(self) -> None:
        try:
            with self._connect() as ws:
                self._ws = ws
                self.got.subprotocol = ws.subprotocol
                self._read(ws)
        except ConnectionClosed:  # the server went (the run ended): what came is kept
            self.got.closed = True
        except Exception as exc:  # the test reads it; a closed socket at stop is no error
            if not self._stop.is_set():
                self.got.error = repr(exc)

    def _read(self, ws: ClientConnection) -> None:
        while not self._stop.is_set():
            try:
                frame = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            self._take(ws, frame)
            if self.stalled and self.subscribed.is_set():
                self._stop.wait()  # never reads again

    def _take(self, ws: ClientConnection, frame: str | bytes) -> None:
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg.get("op") == "serverInfo":
                self.got.server_info = msg
            elif msg.get("op") == "advertise":
                for ch in msg["channels"]:
                    self.got.channels[ch["topic"]] = ch
                self._subscribe(ws)
            return
        if frame[0] == OP_MESSAGE_DATA:
            sub, log_ns = struct.unpack_from("<IQ", frame, 1)
            self.got.messages.append((self._subs.get(sub, "?"), log_ns, bytes(frame[13:])))
        elif frame[0] == OP_TIME:
            self.got.times_ns.append(struct.unpack_from("<Q", frame, 1)[0])

    def _subscribe(self, ws: ClientConnection) -> None:
        want = [t for t in self.topics if t in self.got.channels and t not in
                self._subs.values()]
        if not want:
            return
        subs = []
        for topic in want:
            sid = len(self._subs) + 1
            self._subs[sid] = topic
            subs.append({"id": sid, "channelId": self.got.channels[topic]["id"]})
        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        if set(self.topics) <= set(self._subs.values()):
            self.subscribed.set()


def _hostport(url: str) -> tuple[str, int]:
    host, port = url.split("://", 1)[1].rstrip("/").rsplit(":", 1)
    return host, int(port)


def read_mcap(path: Path) -> tuple[dict[str, tuple[str, str, str]],
                                   list[tuple[str, int, bytes]]]:
    """An MCAP file read with the `mcap` package: {topic: (schema name, schema encoding,
    message encoding)} and every message as (topic, log time ns, payload), in file order."""
    from mcap.reader import make_reader

    channels: dict[str, tuple[str, str, str]] = {}
    messages: list[tuple[str, int, bytes]] = []
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            channels[channel.topic] = (schema.name if schema else "", schema.encoding
                                       if schema else "", channel.message_encoding)
            messages.append((channel.topic, message.log_time, bytes(message.data)))
    return channels, messages
