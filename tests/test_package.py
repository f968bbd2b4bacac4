"""The project as a package: the shipped scenarios travel with it, a run records what made it.

(The wheel installed into a fresh venv and run from an empty directory - `formation-sitl
demo`, `formation-sitl sim paper` - was checked by hand; docs/SITL.md. Here: what the wheel
holds, and the name lookup it relies on.)
"""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

from launcher import resolve_scenario, shipped_scenario
from wire.rundir import provenance

ROOT = Path(__file__).resolve().parents[1]


def test_a_shipped_scenario_is_found_by_name_and_a_path_stays_a_path(tmp_path: Path) -> None:
    paper = resolve_scenario(Path("paper"))
    assert paper.is_file() and paper.read_bytes() == (ROOT / "scenarios/paper.toml").read_bytes()
    assert shipped_scenario("grid20").is_file()
    assert resolve_scenario(Path("nosuch")) == Path("nosuch")  # load_scenario says why
    own = tmp_path / "paper"  # a file of that name wins over the shipped one
    own.write_text("x")
    assert resolve_scenario(own) == own
    assert resolve_scenario(Path("dir/paper")) == Path("dir/paper")


def test_the_wheel_holds_every_package_and_the_scenarios(tmp_path: Path) -> None:
    p = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q",
                        "-w", str(tmp_path), str(ROOT)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    (wheel,) = tmp_path.glob("formation_sitl-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for want in ("formation_sitl_cli.py", "scenarios/paper.toml", "scenarios/grid20.toml",
                 "wire/lockstep.py", "clock/cli.py", "clock/core.py", "onboard/gate.py",
                 "vehicle_sim/lockstep.py", "launcher/live.py", "formation_core/agent.py",
                 "gcs/web.py", "gcs/static/map.html", "gcs/static/map.js", "gcs/static/map.css"):
        assert want in names, want


def test_provenance_names_the_command_and_the_versions() -> None:
    prov = provenance(["sim", "paper"])
    assert prov["argv"] == ["formation-sitl", "sim", "paper"]
    for key in ("formation_sitl", "python", "numpy", "numba", "pymavlink", "eclipse_zenoh"):
        assert prov[key], key
    assert prov["git"]  # run from a checkout
