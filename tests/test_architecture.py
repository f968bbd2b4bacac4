"""The house: formation_core stands alone and pure; the shells (vehicle, agent, clock, ground
station) stand on it and on `wire` and import nothing of each other; only the launcher on top
imports them. Walks every import statement of the tree (function-level ones included)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = {"formation_core", "wire", "vehicle_sim", "onboard", "clock", "gcs", "launcher",
           "formation_sitl_cli"}
SHELLS = ("vehicle_sim", "onboard", "clock", "gcs")
# what the pure core must never touch: sockets, transports, codecs, clocks, processes
IMPURE = {"socket", "select", "selectors", "zenoh", "pymavlink", "time", "subprocess",
          "threading", "asyncio", "multiprocessing", "signal"}


def imports_of(package: str) -> dict[str, set[str]]:
    """{file: top-level modules it imports}."""
    out: dict[str, set[str]] = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        names: set[str] = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names.update(a.name.split(".")[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
        out[str(path.relative_to(ROOT))] = names
    return out


def test_formation_core_imports_no_shell_and_no_io() -> None:
    for path, names in imports_of("formation_core").items():
        assert not (names & (PROJECT - {"formation_core"})), (path, names & PROJECT)
        assert not (names & IMPURE), (path, names & IMPURE)


def test_wire_stands_on_the_core_only() -> None:
    for path, names in imports_of("wire").items():
        assert names & PROJECT <= {"wire", "formation_core"}, (path, names & PROJECT)


@pytest.mark.parametrize("shell", SHELLS)
def test_a_shell_imports_no_other_shell_nor_the_launcher(shell: str) -> None:
    allowed = {shell, "wire", "formation_core"}
    for path, names in imports_of(shell).items():
        assert names & PROJECT <= allowed, (path, (names & PROJECT) - allowed)


def test_the_walk_sees_the_imports_it_judges() -> None:
    # the launcher (through engine/) starts every shell: if the walk saw nothing there, it
    # would see nothing
    seen = set().union(*imports_of("launcher").values(), *imports_of("engine").values())
    assert {"onboard", "vehicle_sim", "clock", "gcs", "wire", "formation_core"} <= seen
