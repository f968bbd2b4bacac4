"""The ground station against the real vehicle process (skipped until vehicle_sim exists).

GCS (in process, with its relay) <-> `formation-sitl vehicle` (subprocess) <-> a fake agent
on the vehicle's API port. `gcs send` goes through the relay, the vehicle routes the
command to the agent and the ACK back; the tlog rebuilds into a RunRecord.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from gcs_fakes import FakeRouter, wait_for

from formation_core.scenario import load_scenario
from gcs import cli
from gcs.link import parse_url
from gcs.model import GcsModel
from gcs.station import GroundStation
from gcs.tlog import record_from_tlog

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"

pytestmark = pytest.mark.skipif(importlib.util.find_spec("vehicle_sim.cli") is None,
                                reason="vehicle_sim.cli not present")


def test_commands_routed_through_a_real_vehicle(tmp_path, capsys) -> None:
    scenario = load_scenario(PAPER)
    station = GroundStation(parse_url("udpin:127.0.0.1:0"), GcsModel(scenario),
                            tlog=tmp_path / "gcs.tlog", relay=parse_url("udpin:127.0.0.1:0"))
    stop = threading.Event()
    worker = threading.Thread(target=station.run, kwargs={"should_stop": stop.is_set},
                              daemon=True)
    agent = FakeRouter(1, fsm=3, as_vehicle=False).start()
    proc = None
    try:
        worker.start()
        proc = subprocess.Popen(
            [sys.executable, "-m", "formation_sitl_cli", "vehicle", "--id", "1",
             "--scenario", str(PAPER),
             "--gcs-url", f"udpout:127.0.0.1:{station.vehicles.local_address[1]}",
             "--api-url", f"udpout:127.0.0.1:{agent.port}", "--speedup", "10",
             "--duration", "120"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        # the agent's heartbeat reaches the GCS through the vehicle
        assert wait_for(lambda: any(r.agent_link == "OK" and r.link == "OK"
                                    for r in station.model.rows(station.clock())),
                        timeout_s=15), "no vehicle + agent heartbeat at the GCS"
        relay = f"udpout:127.0.0.1:{station.clients[0].local_address[1]}"
        agent.sim_t = 10.0
        assert cli.main(["send", "dissolve", "--listen", relay, "--target", "1",
                         "--timeout", "5"]) == 0
        agent.sim_t = 11.0
        assert cli.main(["send", "form", "--listen", relay, "--target", "1",
                         "--timeout", "5"]) == 0
        assert [c[0] for c in agent.commands] == [9, 1]
        assert agent.fsm == 2
        assert wait_for(lambda: len(station.model.transitions) == 2)
        assert wait_for(lambda: len(station.model.rows(station.clock())) >= 1
                        and station.model.rows(station.clock())[0].sim_time_s is not None
                        and station.model.rows(station.clock())[0].sim_time_s > 3.0)
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=10)
        agent.close()
        stop.set()
        worker.join(timeout=5)
        station.close()
    assert "acknowledged by 1/1" in capsys.readouterr().out
    rec = record_from_tlog(tmp_path / "gcs.tlog", scenario)
    assert rec.ids.tolist() == [1]
    assert len(rec.t_s) >= 3 and rec.alive.any()
    # UAV 1 starts at (8200 N, 3800 E) flying east at 152 m/s (scenario Table 3)
    k = 0
    assert abs(rec.states[k, 0, 0] - 8200.0) < 50.0
    assert abs(rec.states[k, 0, 1] - (3800.0 + 152.0 * rec.t_s[k])) < 200.0
    # the agent's transitions as it announced them (its `t=` is its own clock, not the
    # vehicle's: the formation timeline, from the held states, is not checked here)
    assert [(t.from_state, t.to_state, t.event) for t in rec.transitions] == [
        (3, 1, 9), (1, 2, 1)]
