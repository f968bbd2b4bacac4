"""Several vehicles at one ground station, an off-the-shelf SDK, and --count 50 on schedule."""

from __future__ import annotations

import math
import socket
import threading
from pathlib import Path

import pytest

from formation_core.geometry import ned_to_geodetic
from formation_core.scenario import load_scenario
from vehicle_sim.messages import mavlink
from vehicle_sim.testing import (
    MavClient,
    VehicleProcess,
    arrival_times,
    free_port_block,
    free_udp_port,
    period_stats,
    write_scenario,
)

M = mavlink
ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
SCENARIO = load_scenario(PAPER)


def test_telemetry_from_several_vehicles_under_their_own_sysids() -> None:
    gcs = MavClient()
    api_base = free_port_block(2)
    agents = [MavClient(port=api_base + k, sysid=1 + k, compid=191) for k in range(2)]
    procs = [
        VehicleProcess(["--id", "1", "--count", "2", "--scenario", str(PAPER), "--speedup", "4",
                        "--gcs-url", f"udpout:127.0.0.1:{gcs.port}",
                        "--api-url", f"udpout:127.0.0.1:{api_base}"]),
        VehicleProcess(["--id", "4", "--scenario", str(PAPER), "--speedup", "4",
                        "--gcs-url", f"udpout:127.0.0.1:{gcs.port}",
                        "--api-url", f"udpout:127.0.0.1:{free_udp_port()}"]),
    ]
    try:
        addrs = {vid: gcs.vehicle(vid) for vid in (1, 2, 4)}
        assert len(set(addrs.values())) == 3  # each vehicle its own socket
        for vid in (1, 2, 4):
            r = gcs.wait(lambda r, vid=vid: r.type == "GLOBAL_POSITION_INT" and r.sysid == vid)
            init = SCENARIO.vehicle(vid)
            t = r.msg.time_boot_ms / 1000.0
            lat, lon = ned_to_geodetic(SCENARIO.origin.lat_deg, SCENARIO.origin.lon_deg,
                                       init.north_m, init.east_m + init.speed_mps * t)
            assert abs(r.msg.lat - float(lat) * 1e7) <= 2
            assert abs(r.msg.lon - float(lon) * 1e7) <= 2
            assert r.addr == addrs[vid] and r.compid == 1
            ack = gcs.command(addrs[vid], (vid, 1), M.MAV_CMD_REQUEST_MESSAGE, [148])
            assert ack.result == M.MAV_RESULT_ACCEPTED
        # each agent port hears its own vehicle only
        for k, agent in enumerate(agents):
            heard = {r.sysid for r in agent.collect(0.5) if r.type == "HEARTBEAT"}
            assert heard == {1 + k}
    finally:
        for p in procs:
            p.stop()
        gcs.close()
        for a in agents:
            a.close()


def test_mavsdk_connects_and_reads_position_and_heading() -> None:
    mavsdk = pytest.importorskip("mavsdk", reason="mavsdk (PyPI) is not installed")
    if not hasattr(mavsdk, "Mavsdk"):
        pytest.skip("needs the native mavsdk binding (mavsdk>=4)")
    from mavsdk.plugins.telemetry import Telemetry

    port = free_udp_port()
    proc = VehicleProcess(["--id", "3", "--scenario", str(PAPER), "--speedup", "2",
                           "--gcs-url", f"udpout:127.0.0.1:{port}",
                           "--api-url", f"udpout:127.0.0.1:{free_udp_port()}"])
    sdk = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(
        mavsdk.ComponentType.GROUND_STATION))
    try:
        assert sdk.add_any_connection(f"udpin://127.0.0.1:{port}") == \
            mavsdk.ConnectionResult.SUCCESS
        system = sdk.first_autopilot(15.0)
        assert system is not None and system.has_autopilot()
        telemetry = Telemetry(system)
        got = []
        done = threading.Event()

        def on_position(pos, _user):  # type: ignore[no-untyped-def]
            got.append(pos)
            if len(got) >= 5:
                done.set()

        handle = telemetry.subscribe_position(on_position)
        assert done.wait(15.0)
        telemetry.unsubscribe_position(handle)
        pos, heading = got[-1], telemetry.heading()
        init = SCENARIO.vehicle(3)
        lat, lon = ned_to_geodetic(SCENARIO.origin.lat_deg, SCENARIO.origin.lon_deg,
                                   init.north_m, init.east_m)
        assert pos.latitude_deg == pytest.approx(float(lat), abs=1e-6)  # flies east
        assert float(lon) <= pos.longitude_deg < float(lon) + 0.05
        assert pos.absolute_altitude_m == pytest.approx(SCENARIO.origin.alt_m, abs=0.01)
        assert heading.heading_deg == pytest.approx(90.0, abs=0.01)
        assert not math.isnan(pos.longitude_deg)
    finally:
        sdk.destroy()
        proc.stop()


@pytest.mark.slow
def test_count_50_keeps_heartbeat_and_streams_on_schedule(tmp_path: Path) -> None:
    scenario = write_scenario(tmp_path / "fifty.toml", 50)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    sock.bind(("127.0.0.1", 0))
    proc = VehicleProcess(["--id", "1", "--count", "50", "--scenario", str(scenario),
                           "--gcs-url", f"udpout:127.0.0.1:{sock.getsockname()[1]}",
                           "--api-url", f"udpout:127.0.0.1:{free_port_block(50)}"])
    try:
        arrival_times(sock, 2.0)  # start-up
        times = arrival_times(sock, 5.0)
    finally:
        result = proc.stop()
        sock.close()
    assert result is not None, proc.stderr()
    late = result["send_lateness"]  # the host's own account of how late it sent
    # every position sample heard was one due turn the host accounted for
    assert late["sends"] >= period_stats(times, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0.1)["n"]
    for mid, nominal in ((M.MAVLINK_MSG_ID_HEARTBEAT, 1.0),
                         (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0.1),
                         (M.MAVLINK_MSG_ID_ATTITUDE, 0.1), (M.MAVLINK_MSG_ID_SYS_STATUS, 0.5)):
        st = period_stats(times, mid, nominal)
        assert st["senders"] == 50, (mid, st)
        # no drift and no lost samples: the schedule itself, whatever the host's load
        assert abs(st["mean"] - 1) <= 0.1 and abs(st["median"] - 1) <= 0.1, (mid, st)
        # Tails are the machine's scheduling latency. Lateness is >= 0, so a period is off
        # by more than 10 ms only when one of its two sends went out >= 10 ms late: the tails
        # may not exceed what the host says of itself (slack: its account spans start-up
        # and stop, the window does not). Idle, late_share ~0 and this is within10 >= 0.9.
        assert 1 - st["within10"] <= 2 * late["late_share"] * 1.2 + 0.1, (mid, st, late)
