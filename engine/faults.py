"""Faults `up` injects on purpose, at simulated times, for dropout and recovery tests.

    --kill-router T   SIGKILL the embedded zenoh router (up restarts it)
    --kill-clock T    SIGKILL the lockstep clock (up restarts it from its journal)
    --kill-gcs T      SIGKILL the recording ground station (up restarts it; the tlog goes on)
    --stop-agent ID@T SIGSTOP agent ID (a hang: the clock gives it up by its lease)

`--kill-agent ID@T` (launcher.up) is the fifth. Each is repeatable; T is simulated seconds,
enacted at the first tick at or after T (lockstep only: simulated time is the ticks').
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from formation_core.errors import ConfigError

__all__ = ["FAULT_KINDS", "Fault", "parse_fault"]

# kind -> the role of the child it hits; each is a flag of `up` (--KIND)
FAULT_KINDS = {"kill-router": "router", "kill-clock": "clock", "kill-gcs": "gcs",
               "stop-agent": "agent"}


@dataclass(frozen=True)
class Fault:
    kind: str  # a key of FAULT_KINDS
    t_s: float  # simulated s
    uav: int | None = None  # stop-agent: the agent

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"fault: unknown kind {self.kind!r}")
        if not (math.isfinite(self.t_s) and self.t_s >= 0):
            raise ValueError(f"fault: t_s must be >= 0 (got {self.t_s!r})")
        if (self.kind == "stop-agent") != (self.uav is not None):
            raise ValueError("fault: an agent for stop-agent, and only for it")

    @property
    def role(self) -> str:
        return FAULT_KINDS[self.kind]

    @property
    def flag(self) -> str:
        """As the user wrote it."""
        at = f"{self.uav}@{self.t_s:g}" if self.uav is not None else f"{self.t_s:g}"
        return f"--{self.kind} {at}"


def parse_fault(kind: str, text: str, ids: tuple[int, ...], duration_s: float) -> Fault:
    """`--KIND TEXT` as a Fault (ConfigError naming the flag when it is not one)."""
    flag = f"--{kind} {text!r}"
    want = "ID@SIM_SECONDS, e.g. 3@60" if kind == "stop-agent" else "SIM_SECONDS, e.g. 60"
    try:
        if kind == "stop-agent":
            uav_s, t_text = text.split("@")
            uav: int | None = int(uav_s)
        else:
            uav, t_text = None, text
        fault = Fault(kind, float(t_text), uav)
    except ValueError:
        raise ConfigError(f"{flag}: expected {want}") from None
    if uav is not None and uav not in ids:
        raise ConfigError(f"{flag}: {uav} is not a vehicle of the scenario "
                          f"(vehicles {', '.join(map(str, ids))})")
    if fault.t_s >= duration_s:
        raise ConfigError(f"{flag}: {fault.t_s:g} s is not before the scenario's end "
                          f"({duration_s:g} s)")
    return fault
