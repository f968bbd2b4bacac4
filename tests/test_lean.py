"""Lean processes: a vehicle, clock or router process imports only what it uses.

Each check is a fresh interpreter importing the command's module, as `formation-sitl
vehicle|clock|router` does: the solver's numba, scipy, matplotlib and dask must not be loaded
(each costs import time and tens of MB per process, and `up` starts one vehicle process per
UAV).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numba", "scipy", "matplotlib", "dask")


def loaded_heavy(module: str) -> list[str]:
    code = (f"import sys, json, {module}; "
            f"print(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, check=True,
                         capture_output=True, text=True).stdout
    return list(json.loads(out.splitlines()[-1]))


@pytest.mark.parametrize("module", ["vehicle_sim.cli", "clock.cli", "onboard.router"])
def test_process_imports_no_heavy_library(module: str) -> None:
    assert loaded_heavy(module) == []


def test_the_solver_still_loads_numba() -> None:
    # the check above sees an import: the agent's solver module does load numba
    assert "numba" in loaded_heavy("formation_core.dmpc")


def test_noted_formulas_compile_once_registered() -> None:
    code = ("from formation_core.threats import ewr_violation\n"
            "import formation_core.dmpc, numba\n"
            "f = numba.njit(lambda d: ewr_violation(d, 10.0, 0.0))\n"
            "print(f(4.0))")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, check=True,
                         capture_output=True, text=True).stdout
    assert float(out.split()[-1]) == 6.0
