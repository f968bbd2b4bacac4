"""`formation-sitl gcs` as a process: snapshot, log lines, tlog, SIGTERM."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

from gcs_fakes import FakeVehicle, wait_for
from pymavlink import mavutil

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"


def _snapshot(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def test_monitor_process_lists_every_uav_and_stops_on_sigterm(tmp_path) -> None:
    snap, tlog = tmp_path / "snap.json", tmp_path / "gcs.tlog"
    proc = subprocess.Popen(
        [sys.executable, "-m", "formation_sitl_cli", "gcs", "--listen", "udpin:127.0.0.1:0",
         "--relay", "udpin:127.0.0.1:0", "--scenario", str(PAPER), "--snapshot", str(snap),
         "--tlog", str(tlog), "--log-interval", "0.5"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    fakes: list[FakeVehicle] = []
    try:
        assert wait_for(lambda: (_snapshot(snap) or {}).get("listen"), timeout_s=15)
        port = int(_snapshot(snap)["listen"].rsplit(":", 1)[1])
        assert _snapshot(snap)["clients"][0].startswith("udpin:127.0.0.1:")
        states = {1: 3, 2: 3, 3: 4, 4: 2, 5: 1}
        for vid, fsm in states.items():
            fakes.append(FakeVehicle(vid, ("127.0.0.1", port), fsm=fsm).start())

        def listed() -> bool:
            s = _snapshot(snap) or {}
            got = {u["id"]: u["fsm"] for u in s.get("uavs", []) if u["link"] == "OK"}
            return got == {v: f"S{f}" for v, f in states.items()}

        assert wait_for(listed, timeout_s=10), _snapshot(snap)
        fakes[0].statustext("FSM S2>S3 I2 t=12.0")
        assert wait_for(lambda: (_snapshot(snap) or {}).get("transitions"), timeout_s=5)
    finally:
        for f in fakes:
            f.close()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert "UAV 3: agent discovered" in out and "UAV 1: FSM S2>S3 I2 t=12.0" in out
    assert "5 UAV(s) 1:S3/OK 2:S3/OK 3:S4/OK 4:S2/OK 5:S1/OK" in out
    final = _snapshot(snap)
    assert final["transitions"][0]["to_state"] == 3
    conn = mavutil.mavlink_connection(str(tlog))
    sysids = set()
    while (m := conn.recv_match(type="HEARTBEAT")) is not None:
        sysids.add((m.get_srcSystem(), m.get_srcComponent()))
    conn.close()
    assert {(v, c) for v in range(1, 6) for c in (1, 191)} <= sysids
