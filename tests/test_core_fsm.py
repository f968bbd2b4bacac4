"""formation_core.fsm: the transition table of MODEL.md §7, cell by cell, and event priority."""

from __future__ import annotations

import itertools

import pytest

from formation_core import fsm
from formation_core.fsm import EVENTS, PRIORITY, STATES, TRANSITIONS, apply_events, next_state
from formation_core.plan import I1, I2, I3, I4, I5, I6, I7, I8, I9, S1, S2, S3, S4, S5

# Copied verbatim from MODEL.md §7 ("Transition function (blank = event ignored in that state)")
MODEL_TABLE = """
| state | I1 | I2 | I3 | I4 | I5 | I6 | I7 | I8 | I9 |
|---|---|---|---|---|---|---|---|---|---|
| S1 | S2 | | | | | | | | |
| S2 | | S3 | S5 | | S2 | S2 | S4 | | S1 |
| S3 | | | S5 | | S4 | S4 | S4 | S4 | S1 |
| S4 | | S3 | S5 | | S4 | S4 | S4 | S4 | S1 |
| S5 | | | | S2 | S5 | S5 | S5 | S5 | S1 |
"""

STATE_OF = {"S1": S1, "S2": S2, "S3": S3, "S4": S4, "S5": S5}
EVENT_OF = {f"I{k}": ev for k, ev in enumerate((I1, I2, I3, I4, I5, I6, I7, I8, I9), start=1)}


def parse_table(text: str) -> dict[tuple[int, int], int | None]:
    rows = [ln.strip() for ln in text.strip().splitlines()]
    header = [c.strip() for c in rows[0].strip("|").split("|")]
    assert header[0] == "state"
    events = [EVENT_OF[h] for h in header[1:]]
    cells: dict[tuple[int, int], int | None] = {}
    for row in rows[2:]:
        cols = [c.strip() for c in row.strip("|").split("|")]
        assert len(cols) == 10, row
        state = STATE_OF[cols[0]]
        for ev, cell in zip(events, cols[1:], strict=True):
            cells[(state, ev)] = STATE_OF[cell] if cell else None
    return cells


CELLS = parse_table(MODEL_TABLE)


def test_parsed_model_table_is_complete() -> None:
    assert len(CELLS) == 5 * 9
    # the paper's Table 5 transitions (MODEL.md §7)
    for s, e, t in ((S1, I1, S2), (S2, I2, S3), (S3, I7, S4), (S3, I8, S4), (S4, I2, S3),
                    (S3, I3, S5), (S5, I4, S2)):
        assert CELLS[(s, e)] == t


def test_states_and_events() -> None:
    assert set(STATES) == {S1, S2, S3, S4, S5}
    assert set(EVENTS) == {I1, I2, I3, I4, I5, I6, I7, I8, I9}
    assert (S1, S5, I1, I9) == (1, 5, 1, 9)


@pytest.mark.parametrize("state, event", sorted(CELLS))
def test_every_cell(state: int, event: int) -> None:
    assert next_state(state, event) == CELLS[(state, event)]


def test_transitions_data_equals_model_table() -> None:
    derived = {s: {e: t for (s2, e), t in CELLS.items() if s2 == s and t is not None}
               for s in STATE_OF.values()}
    assert derived == TRANSITIONS


@pytest.mark.parametrize("bad", [0, 6, 99, -1, None, "S1"])
def test_unknown_state(bad: object) -> None:
    with pytest.raises(ValueError):
        next_state(bad, I1)  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", [0, 10, -1, None, "I1"])
def test_unknown_event(bad: object) -> None:
    with pytest.raises(ValueError):
        next_state(S1, bad)  # type: ignore[arg-type]


def test_apply_events_unknown_event() -> None:
    with pytest.raises(ValueError):
        apply_events(S3, [I2, 42])


def test_apply_events_unknown_state_with_an_event() -> None:
    with pytest.raises(ValueError):
        apply_events(42, [I1])


def test_apply_events_unknown_state_without_events() -> None:
    with pytest.raises(ValueError):
        apply_events(42, [])


# --------------------------------------------------------------------------- priority


def test_priority_is_a_permutation_with_i9_first() -> None:
    assert sorted(PRIORITY) == sorted(EVENTS)
    assert PRIORITY[0] == I9


def test_s5_i4_then_i2_in_one_call() -> None:
    # paper Table 5 at 73 s: S5 -I4-> S2 -I2-> S3 in one step
    state, steps = apply_events(S5, {I2, I4})
    assert state == S3
    assert [(s.from_state, s.to_state, s.event) for s in steps] == [(S5, S2, I4), (S2, S3, I2)]


def test_i9_first_dissolves() -> None:
    # I9 is applied first; the other events then go through S1's row
    state, steps = apply_events(S3, [I3, I9, I7])
    assert steps[0].event == I9 and steps[0].to_state == S1
    # I3 and I7 are blank in S1; nothing else applies
    assert state == S1 and len(steps) == 1
    state, steps = apply_events(S4, [I2, I9])
    assert state == S1 and [s.event for s in steps] == [I9]
    # dissolve and form in the same step: S3 -I9-> S1 -I1-> S2
    state, steps = apply_events(S3, [I1, I9])
    assert state == S2 and [s.event for s in steps] == [I9, I1]


def test_blank_cells_are_ignored() -> None:
    state, steps = apply_events(S1, [I2, I3, I4, I5, I6, I7, I8, I9])
    assert state == S1 and steps == []
    state, steps = apply_events(S3, [I1, I2, I4])
    assert state == S3 and steps == []


def test_self_loops_count_as_steps() -> None:
    state, steps = apply_events(S2, [I5])
    assert state == S2 and [(s.from_state, s.to_state, s.event) for s in steps] == [
        (S2, S2, I5)]


def test_apply_events_matches_sequential_table_walk() -> None:
    # for every state and every subset of events, apply_events = walking the MODEL table in
    # PRIORITY order, each event through its cell, blanks skipped
    for state in STATE_OF.values():
        for r in range(0, 4):
            for subset in itertools.combinations(sorted(EVENT_OF.values()), r):
                s = state
                expect = []
                for ev in PRIORITY:
                    if ev in subset and CELLS[(s, ev)] is not None:
                        expect.append((s, CELLS[(s, ev)], ev))
                        s = CELLS[(s, ev)]  # type: ignore[assignment]
                got_state, got = apply_events(state, subset)
                assert got_state == s
                assert [(x.from_state, x.to_state, x.event) for x in got] == expect


def test_duplicate_events_apply_once() -> None:
    state, steps = apply_events(S1, [I1, I1, I1])
    assert state == S2 and len(steps) == 1


def test_command_events() -> None:
    assert fsm.EVENT_BY_COMMAND == {"form": I1, "dissolve": I9, "task_start": I7,
                                    "task_end": I8, "leave": I6, "join": I5}
