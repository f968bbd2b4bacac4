"""Runs shared by several test modules (each made once per session, on first use), and the
split of the suite over pytest-xdist's two workers: the modules that bind the stack's fixed
ports (UDP 14540+ and 14550, zenoh 7447, HTTP 8765), start `up` or time themselves against
the wall clock run one after another on one worker (`--dist loadgroup`); the rest, in-process
and on ephemeral ports only, share the other."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# one after another: fixed ports, real processes of the stack, or wall-clock bounds
SERIAL_MODULES = frozenset({
    "test_agents_per_process", "test_gcs_cli", "test_gcs_commands", "test_gcs_link",
    "test_gcs_sitl", "test_mesh_loopback", "test_mesh_netns", "test_mesh_router",
    "test_mission", "test_mission_upload", "test_sitl_e2e", "test_sitl_faults",
    "test_sitl_netns", "test_up_lifecycle",
    "test_vehicle_mavproxy", "test_vehicle_multi", "test_vehicle_process", "test_webmap",
})


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if item.module is not None and item.module.__name__.rsplit(".", 1)[-1] in SERIAL_MODULES:
            item.add_marker(pytest.mark.xdist_group("serial"))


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
