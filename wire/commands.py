"""The formation command vocabulary, derived from the FSM's table (`formation_core.fsm`).

A formation command travels as COMMAND_LONG `MAV_CMD_FORMATION` (MAV_CMD_USER_1) with the
FSM event number in param1 and, for the membership events, the UAV id in param2
(docs/WIRE.md). The scenario names an event as `EVENT_BY_COMMAND` does; the ground station's
command line spells it with a hyphen, and the membership events as what the operator does to
the formation (`remove` for a leave, `add` for a join).
"""

from __future__ import annotations

from dataclasses import dataclass

from formation_core.fsm import EVENT_BY_COMMAND, I5, I6

__all__ = ["COMMANDS", "COMMAND_BY_EVENT", "EVENTS_WITH_ID", "FormationCommand"]

EVENTS_WITH_ID = frozenset({I5, I6})  # join / leave name the UAV that joins or leaves
COMMAND_BY_EVENT = {event: name for name, event in EVENT_BY_COMMAND.items()}
_CLI_NAME = {"leave": "remove", "join": "add"}
_HELP = {"form": "form the formation", "dissolve": "dissolve the formation",
         "task_start": "start a cooperative task", "task_end": "end the cooperative task",
         "leave": "remove UAV ID from the formation", "join": "add UAV ID to the formation"}


@dataclass(frozen=True)
class FormationCommand:
    name: str  # as typed on the ground station's command line
    scenario_name: str  # as a scenario's [[events]] names it
    event: int  # the FSM event (param1)
    needs_id: bool  # param2 carries a UAV id
    help: str


COMMANDS: dict[str, FormationCommand] = {
    cli: FormationCommand(cli, name, event, event in EVENTS_WITH_ID,
                          f"{_HELP.get(name, name)} (I{event})")
    for name, event in EVENT_BY_COMMAND.items()
    for cli in (_CLI_NAME.get(name, name.replace("_", "-")),)
}
