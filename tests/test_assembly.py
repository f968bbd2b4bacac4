"""One derivation of a UAV's configuration (onboard.config, vehicle_sim.config) for `sim` and
the processes of `up`, and one writer of a run directory (wire.rundir)."""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path

import pytest

from engine.assembly import sim_agent_options
from formation_core.errors import ConfigError
from formation_core.scenario import load_scenario, parse_scenario
from onboard.cli import build_parser, config_from_args
from onboard.config import AgentOptions, agent_config
from vehicle_sim.autopilot import AutopilotConfig
from vehicle_sim.config import vehicle_config
from wire.rundir import RunFacts, RunResult, write_run

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "scenarios" / "paper.toml"


def test_sim_and_the_agent_command_derive_the_same_config() -> None:
    """What `sim` builds for an agent is what `agent --lockstep` builds from the same choices,
    but for the transports (memory link, no zenoh session fields)."""
    sc = load_scenario(PAPER)
    sim = agent_config(sc, 2, sim_agent_options("rqpso", 7))
    args = build_parser().parse_args(["--id", "2", "--scenario", str(PAPER), "--lockstep",
                                      "--seed", "7", "--optimizer", "rqpso"])
    cli = config_from_args(args)
    assert dataclasses.replace(cli, mavlink_url="memory", scenario=sim.scenario) == sim
    assert (sim.latency_s, sim.loss, sim.blackouts) == (
        sc.network.latency_ms / 1000.0, sc.network.loss, sc.network.blackouts)


def test_a_name_that_is_no_key_chunk_keys_sims_mesh_sim() -> None:
    doc = tomllib.loads(PAPER.read_text(encoding="utf-8"))
    doc["scenario"]["name"] = "paper run"  # a space: no zenoh key chunk
    sc = parse_scenario(doc)
    assert agent_config(sc, 1, sim_agent_options("rqpso", 1)).mesh.formation_id == "sim"
    with pytest.raises(ConfigError, match="formation_id"):  # the agent command: exit 2
        agent_config(sc, 1, AgentOptions())
    assert agent_config(sc, 1, AgentOptions(formation_id="f")).mesh.formation_id == "f"


def test_network_flags_merge_over_the_scenario() -> None:
    sc = load_scenario(PAPER)
    cfg = agent_config(sc, 1, AgentOptions(loss=0.25, latency_ms=40.0))
    assert (cfg.loss, cfg.latency_s) == (0.25, 0.04)
    with pytest.raises(ValueError, match="--loss"):
        agent_config(sc, 1, AgentOptions(loss=2.0))


def test_vehicle_config_spreads_hosted_vehicles() -> None:
    sc = load_scenario(PAPER)
    assert vehicle_config(sc, 1) == AutopilotConfig.from_scenario(sc, 1)
    assert vehicle_config(sc, 2, n_links=3, index=1, hosted=4) == \
        AutopilotConfig.from_scenario(sc, 2, n_links=3, stream_phase_s=0.1 * 1 / 4)


def test_the_writer_keeps_the_safety_keys_in_place(tmp_path: Path) -> None:
    """Facts follow the safety report in their order; one the report has keeps its place
    (lockstep up: the clock's "deaths"); an unset fact is left out."""
    safety = {"scenario": "s", "deaths": [], "seed": 3}
    facts = RunFacts(mode="sitl", wall_s=1.5, deaths=[{"process": "agent1"}], speedup=None)
    report = write_run(tmp_path, RunResult(safety=safety, facts=facts))
    assert list(report or {}) == ["scenario", "deaths", "seed", "mode", "speedup", "wall_s"]
    on_disk = json.loads((tmp_path / "report.json").read_text(encoding="utf-8"))
    assert on_disk == report and on_disk["deaths"] == [{"process": "agent1"}]
    assert not (tmp_path / "provenance.json").exists()
    assert write_run(tmp_path / "none", RunResult(safety=None)) is None
    assert not (tmp_path / "none" / "report.json").exists()
