"""launcher package."""

from __future__ import annotations

import argparse
import contextlib
import tempfile
from pathlib import Path


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr (`PROG: MESSAGE`), exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: {message}\n")  # one line, as every other command


def out_problem(out: Path) -> str | None:
    """Why a run directory cannot be made and written at `out`, or None.

    Tried, not guessed (root passes every permission check, /proc refuses anyway); what the
    try creates is removed again, so a run that cannot start leaves nothing behind.
    """
    if out.exists() and not out.is_dir():
        return "exists and is not a directory"
    missing = [d for d in (out, *out.parents) if not d.exists()]
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as exc:
        return f"cannot be written: {exc.strerror or exc}"
    finally:
        for d in missing:  # innermost first
            with contextlib.suppress(OSError):
                d.rmdir()
    return None
