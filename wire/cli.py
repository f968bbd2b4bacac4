"""The command line's one convention: a usage error is one line, ``PROG: MESSAGE``, exit 2.

Every `formation-sitl` command builds its parser on :class:`OneLineParser`. A command that
validates further before it answers (and so wants the error as a value) passes
``raise_usage=True``: the parser then raises :class:`UsageError`, which the command prints
and turns into exit status 2 as it does its own validation errors.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from typing import IO, Any, NoReturn

__all__ = ["OneLineParser", "UsageError", "print_line", "write_line"]

_LINE_LOCK = threading.Lock()


def print_line(obj: Any, *, file: IO[str] | None = None, compact: bool = False) -> None:
    """One JSON line (a readiness line, an exit summary) in ONE write, then flushed.

    `up` runs its children unbuffered with stdout and stderr in one log file and reads
    these lines back from it; `print` writes the text and its newline separately, so a
    log record from another thread could land between them and split the line (seen:
    `agent --count 5` lost a readiness line and `up` waited 122 s for it)."""
    write_line(json.dumps(obj, separators=(",", ":") if compact else None), file=file)


def write_line(text: str, *, file: IO[str] | None = None) -> None:
    """`text` and its newline in one write, then flushed (see `print_line`)."""
    out = sys.stdout if file is None else file
    with _LINE_LOCK:
        out.write(text + "\n")
        out.flush()


class UsageError(Exception):
    """A bad flag or value: one line for stderr; the command exits 2."""


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr (`PROG: MESSAGE`), exit status 2."""

    def __init__(self, *args: Any, raise_usage: bool = False, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.raise_usage = raise_usage

    def error(self, message: str) -> NoReturn:
        if self.raise_usage:
            raise UsageError(f"{self.prog}: {message}")
        self.exit(2, f"{self.prog}: {message}\n")
