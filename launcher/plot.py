"""`formation-sitl plot`: gcs/plot.py, which also reads the lockstep clock's journal here
(the shells do not import each other: the command joins them)."""

from __future__ import annotations

from collections.abc import Sequence

from clock.journal import record_from_journal
from gcs.plot import main as plot_main


def main(argv: Sequence[str]) -> int:
    return plot_main(argv, journal_loader=record_from_journal)
