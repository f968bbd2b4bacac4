"""The agent's side of the lockstep clock (wire/lockstep.py): ticks in, step reports out.

:class:`ClockGate` rides on the agent's zenoh session; `sim` hands ticks to a
:class:`MemoryGate` directly. Either way the agent asks ``tick(k)`` before it acts on step k
and calls ``report(step)`` after its setpoint left and its plan was put.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import zenoh

from wire.keys import agent_step_key, tick_key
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
    """Over zenoh: subscribes to the tick key, publishes step reports (Block: none may be
    lost, the clock waits for each). `wake` is called when a tick arrives."""

    def __init__(self, session: zenoh.Session, formation_id: str, uav_id: int,
                 wake: Callable[[], None]) -> None:
        super().__init__()
        self._wake = wake
        self._entities: list[Any] = []
        self._entities.append(session.declare_subscriber(tick_key(formation_id), self._on_tick))
        self._publisher = declare_publisher(session, agent_step_key(formation_id, uav_id))
        self._entities.append(self._publisher)

    def _on_tick(self, sample: zenoh.Sample) -> None:
        try:
            self.add_bytes(sample.payload.to_bytes())
        except Exception:  # never let a payload take the agent down
            self.counters["dropped_tick"] += 1
        self._wake()

    def report(self, step: AgentStep) -> None:
        self._publisher.put(encode(step))
        self.counters["reports"] += 1

    def close(self) -> None:
        undeclare_all(self._entities)
        self._entities = []
