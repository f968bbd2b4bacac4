"""launcher package."""

from __future__ import annotations

import contextlib
import tempfile
from importlib import resources
from pathlib import Path

from wire.cli import OneLineParser as _OneLineParser

OneLineParser = _OneLineParser  # the one parser base (wire.cli)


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


SHIPPED = resources.files("scenarios")


SHIPPED_NAMES = ("paper", "turns", "swarm", "grid20", "grid100")
SCENARIO_HELP = f"scenario TOML file, or a shipped one by name ({', '.join(SHIPPED_NAMES)})"


def shipped_scenario(name: str) -> Path:
    """The shipped scenario `name` (one of SHIPPED_NAMES) as a file path."""
    return Path(str(SHIPPED / f"{name}.toml"))


def resolve_scenario(arg: Path) -> Path:
    """A scenario argument: a file path as given, or the name of a shipped scenario
    (`paper` = scenarios/paper.toml, installed with the package)."""
    if arg.exists() or arg.suffix or len(arg.parts) > 1:
        return arg
    shipped = shipped_scenario(str(arg))
    return shipped if shipped.is_file() else arg
