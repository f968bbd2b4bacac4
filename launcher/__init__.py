"""launcher package."""

from __future__ import annotations

import contextlib
import json
import platform
import subprocess
import sys
import tempfile
from importlib import metadata, resources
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


# the report's safety counts: any of them non-zero makes `sim`, `up` and `mc` exit 4
SAFETY_KEYS = ("separation_violations", "nfz_incursions", "radar_detections",
               "comm_violations", "disconnected_steps")
EXIT_SAFETY = 4


def exit_status(report: dict) -> int:
    """0 for a clean run, 4 when any safety count is non-zero (INTERFACES: exit statuses)."""
    return EXIT_SAFETY if any(report.get(k) for k in SAFETY_KEYS) else 0


def summary_line(name: str, r: dict, out: Path) -> str:
    """The one-line safety summary `sim` and `up` end with."""
    flag = "" if not exit_status(r) else "  [SAFETY VIOLATIONS]"
    return (f"{name}: {r['vehicles']} UAVs, {r['duration_s']:.0f} s, {r['optimizer']}; "
            f"min separation {r['min_separation_m']:.0f} m, separation violations "
            f"{r['separation_violations']}, NFZ {r['nfz_incursions']}, radar "
            f"{r['radar_detections']}, comm {r['comm_violations']}, disconnected "
            f"{r['disconnected_steps']}; solve p50 {r['solve_ms']['p50']:.1f} ms"
            + (f"; wall {r['wall_s']:.1f} s" if "wall_s" in r else "")
            + f" -> {out}/report.json{flag}")


SHIPPED = resources.files("scenarios")


def shipped_scenario(name: str) -> Path:
    """The shipped scenario `name` (paper, turns, swarm, grid20) as a file path."""
    return Path(str(SHIPPED / f"{name}.toml"))


def resolve_scenario(arg: Path) -> Path:
    """A scenario argument: a file path as given, or the name of a shipped scenario
    (`paper` = scenarios/paper.toml, installed with the package)."""
    if arg.exists() or arg.suffix or len(arg.parts) > 1:
        return arg
    shipped = shipped_scenario(str(arg))
    return shipped if shipped.is_file() else arg


def provenance(argv: list[str]) -> dict:
    """What made a run: the command line, the project's version (and git revision from a
    checkout), Python and the versions of the libraries that decide its numbers."""
    def version(dist: str) -> str | None:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return None

    root = Path(__file__).resolve().parents[1]
    rev = None
    if (root / ".git").exists():
        with contextlib.suppress(OSError, subprocess.SubprocessError):
            out = subprocess.run(["git", "-C", str(root), "describe", "--always", "--dirty"],
                                 capture_output=True, text=True, timeout=5)
            rev = out.stdout.strip() or None
    return {"argv": ["formation-sitl", *argv], "formation_sitl": version("formation-sitl"),
            "git": rev, "python": platform.python_version(), "machine": platform.machine(),
            "numpy": version("numpy"), "numba": version("numba"),
            "pymavlink": version("pymavlink"), "eclipse_zenoh": version("eclipse-zenoh"),
            "executable": sys.executable}


def write_provenance(out: Path, argv: list[str]) -> None:
    (out / "provenance.json").write_text(json.dumps(provenance(argv), indent=2) + "\n")
