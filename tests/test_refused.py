"""report.json's "refused" and the summary line's note (engine/refused.py), from summaries
as the processes print them: no run, no socket."""

from __future__ import annotations

from pathlib import Path

from engine.refused import refused_input
from wire.rundir import summary_line

REPORT = {"vehicles": 2, "duration_s": 10.0, "optimizer": "rqpso", "min_separation_m": 500.0,
          "separation_violations": 0, "nfz_incursions": 0, "radar_detections": 0,
          "comm_violations": 0, "disconnected_steps": 0, "solve_ms": {"p50": 1.0}}


def test_a_clean_run_refused_nothing_and_its_line_says_nothing() -> None:
    agents = {"1": {"mesh": {"dropped_range": 9, "dropped_key_mismatch": 0}},
              "2": {"mesh": {"dropped_loss": 3}}}
    vehicles = {"1": {"rx_frames": 100, "unsigned": 0}, "2": {"rx_frames": 90}}
    refused = refused_input(agents, vehicles, [[1, 2]])
    assert refused == {"total": 0, "mesh": {}, "mavlink": {}}  # range and loss are the radio
    assert "REFUSED" not in summary_line("x", {**REPORT, "refused": refused}, Path("/o"))


def test_forged_payloads_and_unsigned_frames_are_summed_and_named() -> None:
    hub = {"callback_errors": 2, "plan_samples": 10}
    agents = {"1": {"mesh": {"dropped_key_mismatch": 3}, "mesh_hub": hub},
              "2": {"mesh": {"dropped_malformed": 1, "dropped_key_mismatch": 1},
                    "mesh_hub": {**hub, "callback_errors": 1}},  # the same hub, earlier
              "3": {"mesh": {}, "mesh_hub": {"callback_errors": 4}}}
    vehicles = {"1": {"unsigned": 5, "bad_crc": 1}, "2": {"unsigned": 7}}
    refused = refused_input(agents, vehicles, [[1, 2], [3]])
    assert refused["mesh"] == {"dropped_malformed": 1, "dropped_key_mismatch": 4,
                               "hub_callback_errors": 6}  # 2 (hub of 1-2, once) + 4
    assert refused["mavlink"] == {"bad_crc": 1, "unsigned": 12}
    assert refused["total"] == 24
    line = summary_line("x", {**REPORT, "refused": refused}, Path("/o"))
    assert ("; REFUSED 24 (mesh: dropped_malformed 1, dropped_key_mismatch 4, "
            "hub_callback_errors 6; MAVLink: bad_crc 1, unsigned 12) -> /o/report.json") in line


def test_an_insecure_mesh_is_named_on_the_line_a_secure_one_is_not() -> None:
    insecure = {"mode": "insecure", "tls": False, "access_control": False}
    line = summary_line("x", {**REPORT, "mesh_security": insecure}, Path("/o"))
    assert line.endswith("; INSECURE MESH (plain TCP, no access control) -> /o/report.json")
    secure = {"mode": "mtls", "tls": True, "keys": "/o/keys", "access_control": "embedded router"}
    assert "INSECURE" not in summary_line("x", {**REPORT, "mesh_security": secure}, Path("/o"))
