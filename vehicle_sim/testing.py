"""Helpers for tests and benchmarks: a minimal MAVLink peer and a vehicle subprocess.

:class:`MavClient` stands in for a ground station or an onboard agent: one UDP socket, the
project's codec (optionally signing), blocking waits with deadlines. :class:`VehicleProcess`
runs ``formation-sitl vehicle`` and returns its exit JSON. Nothing here is used at run time.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vehicle_sim.messages import Encoder, mavlink, split_datagram
from wire.signing import signing_timestamp

__all__ = [
    "MavClient",
    "Received",
    "VehicleProcess",
    "arrival_times",
    "free_port_block",
    "free_tcp_port",
    "free_udp_port",
    "period_stats",
    "write_scenario",
]

Addr = tuple[str, int]
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux; Python does not export it


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago (bind to port 0)."""
    return _free_port(socket.SOCK_DGRAM)


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind to port 0)."""
    return _free_port(socket.SOCK_STREAM)


@dataclass(frozen=True)
class Received:
    msg: mavlink.MAVLink_message
    raw: bytes
    addr: Addr
    wall_s: float

    @property
    def sysid(self) -> int:
        return int(self.msg.get_srcSystem())

    @property
    def compid(self) -> int:
        return int(self.msg.get_srcComponent())

    @property
    def type(self) -> str:
        return str(self.msg.get_type())


class MavClient:
    """A MAVLink peer on 127.0.0.1:`port` (0 = any free port)."""

    def __init__(self, port: int = 0, sysid: int = 255, compid: int = 190,
                 key: bytes | None = None, rcvbuf: int = 4 << 20) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.encoder = Encoder(sysid, compid, link_id=0, key=key)
        self._decoder = mavlink.MAVLink(None)
        self.addrs: dict[tuple[int, int], Addr] = {}
        self.pending: list[Received] = []

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> MavClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- sending
    def encode(self, msg: mavlink.MAVLink_message) -> bytes:
        return self.encoder.encode(msg, signing_timestamp(time.time()))

    def send(self, msg: mavlink.MAVLink_message, addr: Addr) -> bytes:
        raw = self.encode(msg)
        self.sock.sendto(raw, addr)
        return raw

    def send_raw(self, raw: bytes, addr: Addr) -> None:
        self.sock.sendto(raw, addr)

    # -- receiving
    def poll(self, timeout_s: float = 0.0) -> list[Received]:
        """Everything that arrives within `timeout_s` (at least what is queued now)."""
        out: list[Received] = []
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            ready, _, _ = select.select([self.sock], [], [], max(left, 0.0))
            if not ready:
                break
            while True:
                try:
                    data, addr = self.sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                now = time.monotonic()
                for fr in split_datagram(data, self._decoder):
                    if fr.msg is not None:
                        a = (str(addr[0]), int(addr[1]))
                        self.addrs[(fr.sysid, fr.compid)] = a
                        out.append(Received(fr.msg, fr.raw, a, now))
            if left <= 0:
                break
        return out

    def wait(self, pred: Callable[[Received], bool], timeout_s: float = 5.0,
             keep: list[Received] | None = None) -> Received:
        """First message (queued or arriving) for which `pred` holds; TimeoutError if none."""
        deadline = time.monotonic() + timeout_s
        while True:
            batch, self.pending = self.pending, []
            for i, r in enumerate(batch):
                if keep is not None:
                    keep.append(r)
                if pred(r):
                    self.pending = batch[i + 1:] + self.pending
                    return r
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("no matching MAVLink message")
            self.pending.extend(self.poll(min(left, 0.1)))

    def collect(self, duration_s: float) -> list[Received]:
        out, self.pending = self.pending, []
        out.extend(self.poll(duration_s))
        return out

    def drain(self) -> None:
        self.pending = []
        self.poll(0.0)

    def vehicle(self, sysid: int, timeout_s: float = 10.0) -> Addr:
        """Address of vehicle `sysid` (waits for its HEARTBEAT)."""
        r = self.wait(lambda r: r.type == "HEARTBEAT" and r.sysid == sysid
                      and r.compid == 1, timeout_s)
        return r.addr

    def command(self, addr: Addr, target: tuple[int, int], command: int,
                params: Sequence[float] = (), timeout_s: float = 5.0,
                ) -> mavlink.MAVLink_command_ack_message:
        p = [*params, 0, 0, 0, 0, 0, 0, 0][:7]
        self.send(mavlink.MAVLink_command_long_message(target[0], target[1], command, 0, *p),
                  addr)
        r = self.wait(lambda r: r.type == "COMMAND_ACK" and r.msg.command == command
                      and r.sysid == target[0], timeout_s)
        return r.msg


class VehicleProcess:
    """``python -m formation_sitl_cli vehicle ARGS`` with stdout captured and stderr in a file."""

    def __init__(self, args: Sequence[str], env: dict[str, str] | None = None) -> None:
        self._err = tempfile.TemporaryFile()  # noqa: SIM115 - lives as long as the process
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "formation_sitl_cli", "vehicle", *args],
            stdout=subprocess.PIPE, stderr=self._err, stdin=subprocess.DEVNULL,
            env={**os.environ, **(env or {})},
        )
        self.result: dict[str, Any] | None = None
        self.returncode: int | None = None

    @property
    def pid(self) -> int:
        return int(self.proc.pid)

    def stderr(self) -> str:
        self._err.seek(0)
        return self._err.read().decode("utf-8", "replace")

    def stop(self, timeout_s: float = 10.0) -> dict[str, Any] | None:
        """SIGTERM, wait, parse the exit JSON line (None if there was none)."""
        if self.returncode is None:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
            try:
                out, _ = self.proc.communicate(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                out, _ = self.proc.communicate()
            self.returncode = self.proc.returncode
            for line in reversed(out.decode("utf-8", "replace").splitlines()):
                if line.startswith("{"):
                    self.result = json.loads(line)
                    break
        return self.result

    def wait_exit(self, timeout_s: float) -> dict[str, Any] | None:
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=timeout_s)
        return self.stop()


def write_scenario(path: Path, n_vehicles: int, name: str = "bench") -> Path:
    """A scenario with `n_vehicles` in a grid (500 m apart), no threats, no heading bounds."""
    slots = ",\n".join(f"  {{ right_m = {500.0 * (k % 10)}, forward_m = {-500.0 * (k // 10)} }}"
                       for k in range(n_vehicles))
    vehicles = "\n".join(
        f"[[vehicles]]\nid = {k + 1}\neast_m = {500.0 * (k % 10)}\n"
        f"north_m = {-500.0 * (k // 10)}\nspeed_mps = 150.0\nheading_deg = 90.0\n"
        for k in range(n_vehicles))
    text = f"""[scenario]
name = "{name}"
duration_s = 600.0
dt_s = 1.0
seed = 1

[origin]
lat_deg = 47.397742
lon_deg = 8.545594
alt_m = 500.0

[limits]
v_min_mps = 100.0
v_max_mps = 200.0
dv_max_mps2 = 20.0
dheading_max_dps = 5.0
alpha_v = 2.0
alpha_heading = 2.0

[formation]
d_safe_m = 100.0
d_com_m = 20000.0
comm = "connected"
slots = [
{slots}
]

[reference]
east_m = 0.0
north_m = 0.0
heading_deg = 90.0
segments = [{{ until_s = 600.0, speed_mps = 150.0, turn_rate_dps = 0.0 }}]

{vehicles}
"""
    path.write_text(text, encoding="utf-8")
    return path


def free_port_block(n: int, tries: int = 200) -> int:
    """First port of `n` consecutive UDP ports on 127.0.0.1 that were all free a moment ago.

    Chosen below Linux's ephemeral range (32768-60999), so that ports the kernel hands out
    meanwhile (bind to port 0) cannot land in the block.
    """
    import random

    rng = random.Random()
    for _ in range(tries):
        base = rng.randrange(20000, 32700 - n)
        socks: list[socket.socket] = []
        try:
            for p in range(base, base + n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", p))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no block of {n} free UDP ports found")


def arrival_times(sock: socket.socket, duration_s: float,
                  ) -> dict[tuple[int, int], list[float]]:
    """Kernel receive times (SO_TIMESTAMPNS, s) of each (sysid, msgid) for `duration_s`.

    Reads only the frame header of each datagram (one frame per datagram, as the vehicle
    sends), so the listener itself keeps up with thousands of messages per second.
    """
    import struct

    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    sock.setblocking(False)
    out: dict[tuple[int, int], list[float]] = {}
    deadline = time.monotonic() + duration_s
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            return out
        ready, _, _ = select.select([sock], [], [], left)
        if not ready:
            continue
        while True:
            try:
                data, anc, _flags, _addr = sock.recvmsg(2048, 64)
            except (BlockingIOError, InterruptedError):
                break
            if len(data) < 10 or data[0] != 0xFD:
                continue
            t = time.time()
            for level, kind, blob in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                    sec, nsec = struct.unpack("qq", blob[:16])
                    t = sec + nsec * 1e-9
            msgid = data[7] | (data[8] << 8) | (data[9] << 16)
            out.setdefault((data[5], msgid), []).append(t)


def period_stats(times: dict[tuple[int, int], list[float]], msgid: int, nominal_s: float,
                 ) -> dict[str, float]:
    """Mean, median, p5, p95 of the periods of `msgid` over all senders, relative to nominal,
    and the share of periods within ±10% of nominal."""
    import numpy as np

    periods = [np.diff(ts) for (s, m), ts in times.items() if m == msgid and len(ts) > 1]
    if not periods:
        nan = float("nan")
        return {"n": 0, "senders": 0, "mean": nan, "median": nan, "p5": nan, "p95": nan,
                "within10": nan}
    allp = np.concatenate(periods) / nominal_s
    return {"n": int(allp.size), "senders": len(periods), "mean": float(allp.mean()),
            "median": float(np.median(allp)), "p5": float(np.percentile(allp, 5)),
            "p95": float(np.percentile(allp, 95)),
            "within10": float(np.mean(np.abs(allp - 1.0) <= 0.1))}
