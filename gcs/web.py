"""The browser map's server: one page, its assets, the scene, and frames as server-sent events.

Standard library only (`http.server`, threads): nothing to fetch, no CDN, no map tiles.

- ``GET /`` the page; ``/map.js``, ``/map.css`` its assets;
- ``GET /scene.json`` the scene (`gcs.livemap.scene_of`);
- ``GET /frame.json`` the latest frame; ``GET /frames.json`` every frame (replay only);
- ``GET /events`` server-sent events, one ``data:`` line per frame (live only).

The ground station never waits for a browser: :meth:`MapServer.publish` stores the latest
frame and wakes the event streams, each served by its own thread. A stream sends the newest
frame it has not sent; a slow browser skips frames, and one that reads nothing blocks only
its own thread until the socket's timeout closes it.
"""

from __future__ import annotations

import json
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any

__all__ = ["MapServer", "parse_http_address"]

STREAM_TIMEOUT_S = 10.0  # a socket that takes nothing this long is closed
KEEPALIVE_S = 5.0
_ASSETS = {"/": ("map.html", "text/html; charset=utf-8"),
           "/map.js": ("map.js", "text/javascript; charset=utf-8"),
           "/map.css": ("map.css", "text/css; charset=utf-8")}


def parse_http_address(flag: str, text: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); ValueError with one line naming the flag."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"{flag}: must be HOST:PORT, e.g. 127.0.0.1:8765 (got {text!r})")
    return host.strip("[]"), int(port)


def _asset(name: str) -> bytes:
    return resources.files("gcs").joinpath("static", name).read_bytes()


class MapServer:
    """Serves the map on (host, port) from a daemon thread until :meth:`close`.

    Live: call :meth:`publish` with each frame. Replay: pass every frame as `frames`.
    """

    def __init__(self, host: str, port: int, scene: dict[str, Any],
                 frames: list[dict[str, Any]] | None = None) -> None:
        self._scene = json.dumps(scene, allow_nan=False).encode()
        self._frames = None if frames is None else json.dumps(frames, allow_nan=False).encode()
        self._latest = b"null" if not frames else json.dumps(frames[-1]).encode()
        self._seq = 0
        self._cond = threading.Condition()
        self._closed = False
        self.streams = 0  # event streams opened (for tests and the log)
        self.assets = {path: (_asset(name), ctype) for path, (name, ctype) in _ASSETS.items()}
        self._httpd = ThreadingHTTPServer((host, port), self._handler())
        self._httpd.daemon_threads = True
        self._thread = threading.Thread(target=self._httpd.serve_forever, name="map-http",
                                        kwargs={"poll_interval": 0.2}, daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        host, port = self._httpd.server_address[:2]
        return f"http://{host}:{port}/"

    def publish(self, frame: dict[str, Any]) -> None:
        """The newest frame; never blocks on a browser."""
        data = json.dumps(frame, allow_nan=False).encode()
        with self._cond:
            self._latest = data
            self._seq += 1
            self._cond.notify_all()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(timeout=5.0)

    def __enter__(self) -> MapServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ serving
    def _next(self, seen: int) -> tuple[int, bytes] | None:
        """Wait for a frame newer than `seen`: (seq, frame), (seen, b"") on keep-alive,
        None once closed."""
        with self._cond:
            self._cond.wait_for(lambda: self._seq != seen or self._closed, KEEPALIVE_S)
            if self._closed:
                return None
            if self._seq == seen:
                return seen, b""
            return self._seq, self._latest

    def _handler(self) -> type[BaseHTTPRequestHandler]:
        server = self

        class Handler(BaseHTTPRequestHandler):
            timeout = STREAM_TIMEOUT_S
            protocol_version = "HTTP/1.1"

            def log_message(self, format: str, *args: Any) -> None:
                pass  # the ground station's log is its own

            def _send(self, body: bytes, ctype: str) -> None:
                self.send_response(HTTPStatus.OK)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

            def do_GET(self) -> None:
                path = self.path.split("?", 1)[0]
                if path in server.assets:
                    self._send(*server.assets[path])
                elif path == "/scene.json":
                    self._send(server._scene, "application/json")
                elif path == "/frame.json":
                    with server._cond:
                        latest = server._latest
                    self._send(latest, "application/json")
                elif path == "/frames.json" and server._frames is not None:
                    self._send(server._frames, "application/json")
                elif path == "/events" and server._frames is None:
                    self._stream()
                else:
                    self.send_error(HTTPStatus.NOT_FOUND)

            def _stream(self) -> None:
                self.send_response(HTTPStatus.OK)
                self.send_header("Content-Type", "text/event-stream")
                self.send_header("Cache-Control", "no-store")
                self.send_header("Connection", "close")
                self.end_headers()
                self.close_connection = True
                with server._cond:
                    server.streams += 1
                    seen = -1 if server._seq else 0
                try:
                    while True:
                        got = server._next(seen)
                        if got is None:
                            return
                        seen, data = got
                        msg = b"data: " + data + b"\n\n" if data else b": keep-alive\n\n"
                        self.wfile.write(msg)
                        self.wfile.flush()
                except OSError:  # gone, or took nothing for STREAM_TIMEOUT_S
                    return

        return Handler
