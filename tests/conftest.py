"""Runs shared by several test modules: each is made once per session, on first use."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def sim_paper_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`formation-sitl sim paper` with its figures: test_sim checks the mission and its
    outputs, test_sitl_e2e holds `up` to it bit for bit (the figures change nothing of the
    run: capture only records the solvers' traces)."""
    out = tmp_path_factory.mktemp("sim_paper")
    proc = subprocess.run([sys.executable, "-m", "formation_sitl_cli", "sim",
                           str(REPO / "scenarios" / "paper.toml"), "--out", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=900, check=False)
    assert proc.returncode == 0, proc.stderr
    return out
