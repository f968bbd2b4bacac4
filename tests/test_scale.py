"""Scale (issue 12): `sim` on several cores gives the same run, the memory bus decodes a
payload once for every receiver, range links found without the all-pairs matrix agree."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from formation_core import constraints
from formation_core.geometry import pairwise_distances
from formation_core.plan import FormationView, Plan
from formation_core.radio import RadioModel
from formation_core.scenario import load_scenario
from launcher.sim import run_sim
from onboard.mesh import MemoryBus, MemoryMesh, MeshConfig
from onboard.payload import encode_plan

ROOT = Path(__file__).resolve().parents[1]


def _per_step(points: np.ndarray, d_com_m: float) -> np.ndarray:
    return np.stack([constraints.components(pairwise_distances(points[:, s, 0], points[:, s, 1])
                                            <= d_com_m) for s in range(points.shape[1])], axis=1)


@pytest.mark.parametrize("k", [1, 7, constraints.KD_TREE_FROM - 1, constraints.KD_TREE_FROM,
                               150])
def test_link_components_are_each_steps_components(k: int) -> None:
    rng = np.random.default_rng(k)
    for trial in range(20):
        n = int(rng.integers(1, 9))
        pts = rng.random((k, n, 2)) * rng.uniform(2000.0, 40000.0)
        if trial % 2:  # on a 1 km lattice: pairs exactly d_com apart must link as before
            pts = np.round(pts / 1000.0) * 1000.0
        got = constraints.link_components(pts, 2000.0)
        assert got.shape == (k, n) and got.dtype == np.int64
        assert np.array_equal(got, _per_step(pts, 2000.0)), (k, trial)


def test_link_components_of_nothing() -> None:
    assert constraints.link_components(np.zeros((0, 8, 2)), 1.0).shape == (0, 8)


def _run_key(result) -> tuple:  # type: ignore[no-untyped-def]
    rec = result.record
    arrays = tuple(
        (f.name, getattr(rec, f.name).tobytes() if isinstance(getattr(rec, f.name), np.ndarray)
         else repr(getattr(rec, f.name)))
        for f in dataclasses.fields(rec) if f.name != "solve_ms")
    report = {k: v for k, v in result.report.items() if k not in ("solve_ms", "wall_s")}
    return arrays, repr(report)


def test_sim_on_three_threads_is_the_serial_run_bit_for_bit() -> None:
    """20 agents, a loss model and a turn: the agents' solves of each step run side by side
    and the run (every recorded array, the report but its timings) is unchanged."""
    sc = dataclasses.replace(load_scenario(ROOT / "scenarios" / "grid20.toml"), duration_s=18.0)
    sc = dataclasses.replace(sc, network=dataclasses.replace(sc.network, loss=0.1))
    serial = run_sim(sc, threads=1)
    threaded = run_sim(sc, threads=3)
    assert serial.record.states.shape[1] == 20  # (steps, UAVs, 4)
    assert any(t["to"] == "S2" for t in serial.report["fsm_timeline"])  # it did solve
    assert _run_key(threaded) == _run_key(serial)


def test_threads_below_one_are_refused() -> None:
    sc = load_scenario(ROOT / "scenarios" / "paper.toml")
    with pytest.raises(ValueError, match="threads"):
        run_sim(sc, threads=0)
    proc = subprocess.run([sys.executable, "-m", "formation_sitl_cli", "sim", "paper",
                           "--threads", "0", "--out", "/nonexistent/never"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == ["formation-sitl sim: --threads: must be >= 1"]


def _plan(sender: int) -> Plan:
    x = np.array([0.0, 0.0, 150.0, 0.0])
    return Plan(sender=sender, seq=1, t0_s=1.0, dt_s=1.0, state0=x, states=np.tile(x, (8, 1)),
                view=FormationView())


def test_the_bus_decodes_a_put_once_and_receivers_cannot_change_it() -> None:
    bus = MemoryBus()
    meshes = [MemoryMesh(MeshConfig(formation_id="f", uav_id=i, lockstep=True), RadioModel(),
                         bus).open() for i in (1, 2, 3)]
    for m in meshes:
        m.set_alive([1, 2, 3])
    calls = []
    inner = bus.decode_plan._decode
    bus.decode_plan._decode = lambda data: calls.append(1) or inner(data)
    meshes[0].publish(_plan(1))
    assert len(calls) == 1
    got = [m.poll(2.0, (0.0, 0.0)).plans[1].plan for m in meshes[1:]]
    assert got[0] is got[1]
    with pytest.raises(ValueError, match="read-only"):
        got[0].states[0, 0] = 1.0
    bad = encode_plan(_plan(1))[:-3]  # truncated: every receiver counts its drop
    bus.put("formation/f/uav/1/plan", bad, meshes[0])
    assert len(calls) == 2
    for m in meshes[1:]:
        assert m.counters["dropped_malformed"] == 1
    for m in meshes:
        m.close()
