"""One child process of `up`: its command line, its role and the UAVs it hosts, its log and
its readiness.

A child's stdout and stderr go into one pipe; a thread copies every byte of it into the
child's log file (DIR/logs/NAME.log, as the child wrote it) and, line by line, picks out its
readiness lines `{"ready": ROLE, ...}` (the contract every command `up` starts keeps,
docs/SITL.md) as they come. The child gets SIGTERM if `up` dies (PR_SET_PDEATHSIG).
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import signal
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

REPO = Path(__file__).resolve().parents[1]
_PR_SET_PDEATHSIG = 1
TEE_DRAIN_S = 5.0  # wall: how long a stopped child's last output may take to reach its log


# loaded here, not in the forked child: a dlopen between fork and exec can deadlock on a lock
# another thread of `up` (a tee, zenoh) held at the fork
try:
    _LIBC: ctypes.CDLL | None = ctypes.CDLL("libc.so.6", use_errno=True)
except OSError:
    _LIBC = None


def _die_with_parent() -> None:  # runs in the child between fork and exec
    if _LIBC is not None:
        with contextlib.suppress(OSError, AttributeError):
            _LIBC.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def _die_with_parent_niced() -> None:
    """For the recording ground station: it must never take CPU from the control loops
    (its socket buffer absorbs the delay), so it runs at a lower priority."""
    _die_with_parent()
    with contextlib.suppress(OSError):
        os.nice(10)


def ready_line(text: str, role: str) -> dict[str, Any] | None:
    """`text` as a readiness line of `role` (a JSON object whose "ready" is `role`), or None."""
    if not (text.startswith("{") and f'"ready": "{role}"' in text):
        return None
    with contextlib.suppress(ValueError):
        obj = json.loads(text)
        if isinstance(obj, dict) and obj.get("ready") == role:
            return obj
    return None


@dataclass(eq=False)
class Child:
    """A process `up` starts. `role` is what it is ("router", "warmup", "gcs", "clock",
    "agent", "vehicle"), and the "ready" value of its readiness lines; `uav_ids` are the
    UAVs it serves (an agent process hosting K agents: K ids, and K readiness lines)."""

    name: str
    role: str
    argv: list[str]
    log_path: Path
    uav_ids: tuple[int, ...] = ()
    background: bool = False  # lower CPU priority (the recording ground station)
    ready_count: int = 1  # readiness lines it prints before it counts as ready
    proc: subprocess.Popen[bytes] | None = None
    expected_exit: bool = False
    ready: list[dict[str, Any]] = field(default_factory=list)  # its readiness lines so far
    _cond: threading.Condition = field(default_factory=threading.Condition, init=False,
                                       repr=False)
    _tee: threading.Thread | None = field(default=None, init=False, repr=False)
    _eof: bool = field(default=False, init=False)  # its output has ended
    _terminated: bool = field(default=False, init=False)  # SIGTERM sent

    def start(self, env: dict[str, str]) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = self.log_path.open("wb")
        try:
            self.proc = subprocess.Popen(
                self.argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL, env=env, cwd=str(REPO),
                preexec_fn=_die_with_parent_niced if self.background else _die_with_parent,
            )
        except BaseException:
            log.close()
            raise
        assert self.proc.stdout is not None
        self._tee = threading.Thread(target=self._copy, args=(self.proc.stdout, log),
                                     name=f"tee-{self.name}", daemon=True)
        self._tee.start()

    def _copy(self, pipe: IO[bytes], log: IO[bytes]) -> None:
        """Every byte of the child's output into its log, at once (the log can be followed
        while it runs); each whole line looked at for readiness."""
        pending = b""
        try:
            while chunk := os.read(pipe.fileno(), 65536):
                with contextlib.suppress(OSError):  # a full disk loses log text, not the run
                    log.write(chunk)
                    log.flush()
                *lines, pending = (pending + chunk).split(b"\n")
                for raw in lines:
                    self._note(raw)
            if pending:
                self._note(pending)
        finally:
            pipe.close()
            log.close()
            with self._cond:
                self._eof = True
                self._cond.notify_all()

    def _note(self, raw: bytes) -> None:
        for part in raw.split(b"\r"):  # lines as splitlines() has them (progress uses \r)
            if not part.startswith(b"{"):
                continue
            obj = ready_line(part.decode("utf-8", errors="replace"), self.role)
            if obj is not None:
                with self._cond:
                    self.ready.append(obj)
                    self._cond.notify_all()

    @property
    def is_ready(self) -> bool:
        return len(self.ready) >= self.ready_count

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def drain(self) -> None:
        """Until the child's output is all in its log (it has exited)."""
        if self._tee is not None:
            self._tee.join(TEE_DRAIN_S)

    def wait_ready(self, deadline: float, exits: bool = False) -> bool:
        """Until its readiness lines (False if it exits first or at `deadline`, monotonic
        s); with `exits`, until it exits: True for exit status 0 after its readiness."""
        while time.monotonic() < deadline:
            rc = self.returncode
            if rc is not None:
                if exits and rc == 0:
                    self.drain()
                return exits and rc == 0 and self.is_ready
            if not exits and self.is_ready:
                return True
            with self._cond:  # woken by a readiness line or the end of its output
                if self._eof:  # only its exit status is left to come
                    self._cond.wait(0.01)
                elif exits or not self.is_ready:
                    self._cond.wait(min(0.1, max(0.0, deadline - time.monotonic())))
        return False

    def terminate(self) -> None:
        """SIGTERM, once (a second one could cut its own clean stop short), if it runs."""
        p = self.proc
        if p is None or self._terminated or p.poll() is not None:
            return
        self._terminated = True
        with contextlib.suppress(ProcessLookupError):
            p.send_signal(signal.SIGTERM)
            p.send_signal(signal.SIGCONT)  # a stopped one (--stop-agent) must see it

    def stop(self, grace_s: float = 5.0) -> int | None:
        """SIGTERM (unless sent already), then SIGKILL after `grace_s` (wall); its output
        drained into its log."""
        p = self.proc
        if p is None:
            return None
        if p.poll() is None:
            self.terminate()
            try:
                p.wait(grace_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    p.kill()
                p.wait(5.0)
        self.drain()
        return p.returncode
