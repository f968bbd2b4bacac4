"""Formation patterns (issue 12): generated slots against their geometry, generated starts,
validation naming the key, `mc` and `check` on a generated formation."""

from __future__ import annotations

import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from formation_core.errors import ScenarioError
from formation_core.montecarlo import perturb_document, run_seed
from formation_core.patterns import PATTERNS, pattern_offsets
from formation_core.scenario import parse_scenario

ROOT = Path(__file__).resolve().parents[1]
GRID20 = ROOT / "scenarios" / "grid20.toml"


def pair_distances(xy: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=-1)
    return d[np.triu_indices(len(xy), 1)]


@pytest.mark.parametrize("pattern", PATTERNS)
@pytest.mark.parametrize("count", [2, 5, 20, 100])
def test_patterns_keep_their_spacing_and_are_centred(pattern: str, count: int) -> None:
    xy = pattern_offsets(pattern, count, 600.0)
    assert xy.shape == (count, 2)
    assert np.allclose(xy.mean(axis=0), 0.0, atol=1e-6)
    assert pair_distances(xy).min() == pytest.approx(600.0)


def test_patterns_against_their_closed_forms() -> None:
    n, s = 12, 500.0
    circle = pattern_offsets("circle", n, s)
    assert np.allclose(np.hypot(*circle.T), s / (2 * math.sin(math.pi / n)))
    assert circle[0, 0] == pytest.approx(0.0) and circle[0, 1] > 0  # the first in front
    assert circle[1, 0] > 0  # then clockwise: to the right
    grid = pattern_offsets("grid", 20, s)
    assert len(np.unique(grid[:, 1].round(6))) == 4  # 5 columns, 4 rows
    assert np.ptp(grid[:, 0]) == pytest.approx(4 * s)
    line = pattern_offsets("line", 4, s)
    assert np.allclose(line, [[-750, 0], [-250, 0], [250, 0], [750, 0]])
    wedge = pattern_offsets("wedge", 3, s)
    lead, left, right = wedge
    assert lead[1] > left[1] == right[1] and left[0] < 0 < right[0]
    assert np.hypot(*(left - lead)) == pytest.approx(s)
    assert math.degrees(math.atan2(right[0] - lead[0], lead[1] - right[1])) == pytest.approx(45)
    with pytest.raises(ValueError, match="pattern must be one of"):
        pattern_offsets("vee", 3, s)


def doc_with(**formation: object) -> dict:
    doc = tomllib.loads(GRID20.read_text())
    doc["formation"].pop("slots")
    doc["formation"].update(formation)
    doc.pop("vehicles")
    return doc


def test_a_pattern_places_the_uavs_at_their_slots_about_the_reference() -> None:
    sc = parse_scenario(doc_with(pattern="grid", count=9, spacing_m=700.0))
    assert [v.id for v in sc.vehicles] == list(range(1, 10)) and len(sc.formation.slots) == 9
    ref = sc.reference
    h = math.radians(ref.heading_deg)
    for v, s in zip(sc.vehicles, sc.formation.slots, strict=True):
        want_n = ref.north_m + s.forward_m * math.cos(h) - s.right_m * math.sin(h)
        want_e = ref.east_m + s.forward_m * math.sin(h) + s.right_m * math.cos(h)
        assert (v.north_m, v.east_m) == pytest.approx((want_n, want_e))
        assert v.speed_mps == ref.segments[0].speed_mps and v.heading_deg == ref.heading_deg
        assert v.loiter_direction == (-1 if s.right_m < 0 else 1)
    a = parse_scenario(doc_with(pattern="grid", count=9, spacing_m=700.0, start_scatter_m=50.0))
    b = parse_scenario(doc_with(pattern="grid", count=9, spacing_m=700.0, start_scatter_m=50.0))
    moved = [math.hypot(x.north_m - v.north_m, x.east_m - v.east_m)
             for x, v in zip(a.vehicles, sc.vehicles, strict=True)]
    assert a == b and 0 < max(moved) < 300  # the same scenario, the same scatter


@pytest.mark.parametrize(("formation", "key"), [
    ({"pattern": "line", "count": 5, "spacing_m": 300.0}, "formation.spacing_m: slots 300 m"),
    ({"pattern": "line", "count": 5, "spacing_m": 2100.0}, "formation.spacing_m: slots out"),
    ({"pattern": "line", "count": 0, "spacing_m": 600.0}, "formation.count: must be >= 1"),
    ({"pattern": "blob", "count": 5, "spacing_m": 600.0}, "formation.pattern: must be one of"),
    ({"count": 5}, "formation.count: only with pattern"),
    ({"pattern": "line", "count": 300, "spacing_m": 600.0}, "formation.count: must be <= 254"),
])
def test_a_bad_pattern_names_its_key(formation: dict, key: str) -> None:
    with pytest.raises(ScenarioError, match=key):
        parse_scenario(doc_with(**formation), source="x.toml")


def test_pattern_with_slots_or_all_pairs_too_wide_is_refused() -> None:
    doc = doc_with(pattern="line", count=3, spacing_m=600.0)
    doc["formation"]["slots"] = [{"right_m": 0.0, "forward_m": 0.0}]
    with pytest.raises(ScenarioError, match=r"formation\.slots: give either slots or pattern"):
        parse_scenario(doc)
    doc = doc_with(pattern="line", count=5, spacing_m=600.0, comm="all_pairs")
    with pytest.raises(ScenarioError, match=r"formation\.count: the formation spans 2400 m"):
        parse_scenario(doc)
    doc = tomllib.loads(GRID20.read_text())
    doc["formation"].pop("slots")
    doc["formation"].update(pattern="grid", count=20, spacing_m=700.0, start_scatter_m=5.0)
    with pytest.raises(ScenarioError, match=r"formation\.start_scatter_m: only when the pattern"):
        parse_scenario(doc)  # its own [[vehicles]] and a scatter: which wins?


def test_mc_runs_of_a_generated_formation_list_and_move_their_vehicles() -> None:
    doc = doc_with(pattern="wedge", count=7, spacing_m=700.0, start_scatter_m=20.0)
    sc = parse_scenario(doc)
    run = perturb_document(doc, sc, run_seed(sc.seed, 3))
    assert len(run["vehicles"]) == 7 and "start_scatter_m" not in run["formation"]
    again = parse_scenario(tomllib.loads(tomli_w.dumps(run)))  # a valid standalone replay file
    assert again.formation.slots == sc.formation.slots
    moved = [math.hypot(v.north_m - w.north_m, v.east_m - w.east_m)
             for v, w in zip(again.vehicles, sc.vehicles, strict=True)]
    assert 0 < max(moved) < 1000


def test_check_prints_uavs_slots_ports_and_the_layout(tmp_path: Path) -> None:
    path = tmp_path / "wedge12.toml"
    path.write_text(tomli_w.dumps(doc_with(pattern="wedge", count=12, spacing_m=600.0)))
    pic = tmp_path / "layout.png"
    p = subprocess.run([sys.executable, "-m", "formation_sitl_cli", "check", str(path),
                        "--picture", str(pic)], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr
    out = p.stdout
    assert "wedge of 12, spacing 600 m (generated)" in out
    rows = [ln.split() for ln in out.splitlines() if ln.strip().endswith("/udp")
            and ln.split()[0].isdigit()]
    assert [int(r[0]) for r in rows] == list(range(1, 13))
    assert rows[9][-1] == "14549/udp" and rows[10][-1] == "14600/udp"  # PX4's 10, then ours
    assert "14540-14549, 14600-14601/udp" in out and "14550/udp" in out and "7447/tcp" in out
    layout = out[out.index("starting layout"):].splitlines()[1:]
    assert sum(ch == "R" for ln in layout for ch in ln) == 1
    assert pic.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = tmp_path / "bad.toml"
    bad.write_text(tomli_w.dumps(doc_with(pattern="line", count=5, spacing_m=100.0)))
    p = subprocess.run([sys.executable, "-m", "formation_sitl_cli", "check", str(bad)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
    assert "formation.spacing_m" in p.stderr
