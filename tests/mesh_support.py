"""Helpers shared by the mesh tests (not a test module)."""

from __future__ import annotations

import json
import queue
import socket
import subprocess
import threading
import time
import uuid
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from formation_core.plan import FormationView, Plan

T = TypeVar("T")


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """A zenoh endpoint on a port the kernel just handed out (bind port 0, then release)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


def unique_formation() -> str:
    return f"test-{uuid.uuid4().hex[:10]}"


def wait_for(predicate: Callable[[], T], timeout_s: float = 5.0, what: str = "") -> T:
    """Poll ``predicate`` until it returns something truthy; fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what or predicate}")
        time.sleep(0.005)


def make_plan(sender: int, seq: int, t0_s: float, north_m: float = 0.0,
              east_m: float = 0.0, n: int = 8, dt_s: float = 1.0) -> Plan:
    state0 = np.array([north_m, east_m, 150.0, 1.5])
    states = state0 + np.arange(1, n + 1)[:, None] * np.array([0.0, 150.0, 0.0, 0.0])
    return Plan(sender, seq, t0_s, dt_s, state0, states,
                FormationView(epoch=seq, author=sender, members=frozenset({1, 2, 3})))


class LineReader:
    """Collects a subprocess's stdout lines (JSON objects) on a thread."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.proc = proc
        self.lines: queue.Queue[dict[str, Any]] = queue.Queue()
        self.seen: list[dict[str, Any]] = []
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            line = line.strip()
            if not line:
                continue
            try:
                obj = json.loads(line)
            except ValueError:
                obj = {"event": "text", "text": line}
            self.lines.put(obj)

    def wait(self, match: Callable[[dict[str, Any]], bool], timeout_s: float,
             what: str = "") -> dict[str, Any]:
        """The first line from now on (or already queued) that matches."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}; "
                                     f"exit code {self.proc.poll()}")
            try:
                obj = self.lines.get(timeout=min(left, 0.1))
            except queue.Empty:
                continue
            self.seen.append(obj)
            if match(obj):
                return obj


def stop_process(proc: subprocess.Popen[str], timeout_s: float = 5.0) -> int | None:
    """SIGTERM, wait, then SIGKILL: the process is gone when this returns."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=timeout_s)
    return proc.returncode
