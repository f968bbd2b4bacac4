"""The agent's side of the lockstep clock (wire/lockstep.py): ticks in, step reports out.

:class:`ClockGate` rides on the process's zenoh session (its MeshHub, which decodes each
tick once for every agent of the process); `sim` hands ticks to a
:class:`MemoryGate` directly. Either way the agent asks ``tick(k)`` before it acts on step k
and calls ``report(step)`` after its setpoint left and its plan was put.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from onboard.mesh_hub import MeshHub
from wire.keys import agent_step_key
from wire.lockstep import AgentStep, TickBox, encode
from wire.session import declare_publisher, undeclare_all

__all__ = ["ClockGate", "MemoryGate"]


class MemoryGate(TickBox):
    """In-process: the driver calls :meth:`add`; reports go to `on_report`."""

    def __init__(self, on_report: Callable[[AgentStep], None]) -> None:
        super().__init__()
        self._on_report = on_report

    def report(self, step: AgentStep) -> None:
        self.counters["reports"] += 1
        self._on_report(step)


class ClockGate(TickBox):
    """Over zenoh: the hub's ticks in (it wakes the agents' meshes), step reports out on
    the agent's step key (Block: none may be lost, the clock waits for each)."""

    def __init__(self, hub: MeshHub, formation_id: str, uav_id: int) -> None:
        super().__init__()
        self._hub = hub
        self._publisher: Any = declare_publisher(hub.session, agent_step_key(formation_id,
                                                                             uav_id))
        self._last: bytes | None = None  # the last report, put again on a tick's request
        hub.add_tick_listener(self.add)
        hub.add_resend_listener(self.say_again)

    def report(self, step: AgentStep) -> None:
        self._last = encode(step)
        self._publisher.put(self._last)
        self.counters["reports"] += 1

    def say_again(self) -> None:
        """The last report again (Tick.resend: a router outage or a clock restart may have
        lost it in flight; the clock keeps one per step)."""
        last, publisher = self._last, self._publisher
        if last is not None and publisher is not None:
            publisher.put(last)
            self.counters["resends"] += 1

    def close(self) -> None:
        self._hub.remove_resend_listener(self.say_again)
        self._hub.remove_tick_listener(self.add)
        undeclare_all([self._publisher])
        self._publisher = None
