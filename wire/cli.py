"""The command line's one convention: a usage error is one line, ``PROG: MESSAGE``, exit 2.

Every `formation-sitl` command builds its parser on :class:`OneLineParser`. A command that
validates further before it answers (and so wants the error as a value) passes
``raise_usage=True``: the parser then raises :class:`UsageError`, which the command prints
and turns into exit status 2 as it does its own validation errors.
"""

from __future__ import annotations

import argparse
from typing import Any, NoReturn

__all__ = ["OneLineParser", "UsageError"]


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
