"""Finite state machine formation manager (paper Section 5, MODEL.md §7).

The transition function is data (`TRANSITIONS`); a test walks every cell. Events raised in
the same control step are applied one after another in `PRIORITY` order (I9 first), each
through the table (a blank cell ignores the event), so S5 -I4-> S2 -I2-> S3 can happen in
one step as in the paper's Table 5 at 73 s.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from formation_core.plan import I1, I2, I3, I4, I5, I6, I7, I8, I9, S1, S2, S3, S4, S5

STATES = (S1, S2, S3, S4, S5)
EVENTS = (I1, I2, I3, I4, I5, I6, I7, I8, I9)

# state -> {event: next state}; a missing event is a blank cell (ignored)
TRANSITIONS: dict[int, dict[int, int]] = {
    S1: {I1: S2},
    S2: {I2: S3, I3: S5, I5: S2, I6: S2, I7: S4, I9: S1},
    S3: {I3: S5, I5: S4, I6: S4, I7: S4, I8: S4, I9: S1},
    S4: {I2: S3, I3: S5, I5: S4, I6: S4, I7: S4, I8: S4, I9: S1},
    S5: {I4: S2, I5: S5, I6: S5, I7: S5, I8: S5, I9: S1},
}

# dissolve first; then safety (zones), membership, tasks, and the formation events last
PRIORITY: tuple[int, ...] = (I9, I3, I4, I6, I5, I7, I8, I1, I2)

EVENT_BY_COMMAND = {
    "form": I1,
    "dissolve": I9,
    "task_start": I7,
    "task_end": I8,
    "leave": I6,
    "join": I5,
}


def next_state(state: int, event: int) -> int | None:
    """The table's cell: the next state, or None for a blank cell."""
    if state not in TRANSITIONS:
        raise ValueError(f"unknown FSM state {state!r}")
    if event not in EVENTS:
        raise ValueError(f"unknown FSM event {event!r}")
    return TRANSITIONS[state].get(event)


@dataclass(frozen=True)
class Step:
    from_state: int
    to_state: int
    event: int


def apply_events(state: int, events: Iterable[int]) -> tuple[int, list[Step]]:
    """Apply the raised events in PRIORITY order; returns the final state and the steps taken.

    Self-loops (e.g. S2 -I5-> S2) count as steps: the manager re-plans slots on them.
    """
    if state not in TRANSITIONS:
        raise ValueError(f"unknown FSM state {state!r}")
    raised = set(events)
    unknown = raised - set(EVENTS)
    if unknown:
        raise ValueError(f"unknown FSM events {sorted(unknown)}")
    steps: list[Step] = []
    for ev in PRIORITY:
        if ev not in raised:
            continue
        nxt = next_state(state, ev)
        if nxt is None:
            continue
        steps.append(Step(state, nxt, ev))
        state = nxt
    return state, steps
