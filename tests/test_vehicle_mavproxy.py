"""MAVProxy, the ground station most SITL users reach for first, against a running vehicle.

Real `mavproxy.py` (from PyPI, a test dependency) on loopback, driven through its stdin as a
user would type: it must detect vehicle 3, name its modes truthfully (MAVProxy reads every
fixed-wing's custom_mode by ArduPlane's table), fetch the whole parameter list without
waiting on FTP timeouts, switch the vehicle to GUIDED, and show the setpoint-loss failsafe.
"""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from vehicle_sim.messages import FAILSAFE
from vehicle_sim.params import PARAMS
from vehicle_sim.testing import VehicleProcess, free_port_block

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
MAVPROXY = Path(sys.executable).with_name("mavproxy.py")


class Console:
    """mavproxy.py with its stdin as the keyboard and its output collected line by line."""

    def __init__(self, argv: list[str], cwd: Path) -> None:
        env = {**os.environ, "HOME": str(cwd)}  # its ~/.mavproxy state stays in tmp_path
        self.proc = subprocess.Popen(argv, cwd=cwd, env=env, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, bufsize=1, start_new_session=True)
        self.lines: list[str] = []
        self._q: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._q.put(line.rstrip("\n"))

    def type(self, command: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def expect(self, text: str, timeout_s: float = 20.0) -> str:
        """The first line (from the start) containing `text`, waiting for it if need be."""
        deadline = time.monotonic() + timeout_s
        while True:
            hit = next((ln for ln in self.lines if text in ln), None)
            if hit is not None:
                return hit
            left = deadline - time.monotonic()
            if left <= 0 or (self.proc.poll() is not None and self._q.empty()):
                raise AssertionError(f"MAVProxy never printed {text!r}:\n" +
                                     "\n".join(self.lines[-40:]))
            with contextlib.suppress(queue.Empty):
                self.lines.append(self._q.get(timeout=min(left, 0.2)))

    def stop(self) -> None:
        if self.proc.poll() is None:
            for sig, wait_s in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
                os.killpg(self.proc.pid, sig)
                try:
                    self.proc.wait(wait_s)
                    break
                except subprocess.TimeoutExpired:
                    continue


@pytest.fixture
def console(tmp_path: Path) -> Iterator[tuple[Console, VehicleProcess]]:
    assert MAVPROXY.exists(), "mavproxy is a test dependency (pip install -e '.[test]')"
    gcs_port, api_port = free_port_block(1), free_port_block(1)
    vehicle = VehicleProcess(["--id", "3", "--scenario", str(PAPER), "--gcs-url",
                              f"udpout:127.0.0.1:{gcs_port}", "--api-url",
                              f"udpout:127.0.0.1:{api_port}"])
    mp = Console([sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{gcs_port}",
                  "--state-basedir", str(tmp_path), "--logfile", str(tmp_path / "mp.tlog"),
                  "--cmd", "param fetch"], tmp_path)
    try:
        yield mp, vehicle
    finally:
        mp.stop()
        vehicle.stop()


def test_mavproxy_sees_the_vehicle_its_modes_and_parameters(console) -> None:
    mp, vehicle = console
    mp.expect("Detected vehicle 3:1")
    assert "CRUISE" in mp.expect("Mode CRUISE")  # HOLD: holds heading and speed
    got = mp.expect("Received ")
    assert got.startswith(f"Received {len(PARAMS)} parameters"), got
    assert not any("FTP: request timed out" in ln for ln in mp.lines), \
        "FTP requests must be refused at once, not left to time out"
    assert not any("fence breach" in ln for ln in mp.lines)
    # the user switches to GUIDED; with no setpoint coming, the failsafe takes over after 1 s
    mp.type("mode GUIDED")
    mp.expect("DO_SET_MODE: ACCEPTED")
    mp.expect("FAILSAFE: no setpoint")  # the vehicle's STATUSTEXT, shown by MAVProxy
    # MAVProxy saw GUIDED in the heartbeat before: a "Mode GUIDED" line, or (its prompt
    # redrawn first, as on a busy host) the prompt alone
    assert any("Mode GUIDED" in ln or "GUIDED>" in ln for ln in mp.lines), mp.lines[-20:]
    mp.expect(f"Mode Mode({FAILSAFE})")
    assert vehicle.proc.poll() is None
