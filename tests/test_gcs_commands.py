"""Formation commands: the encoding, `gcs send` against fake agents, and the monitor relay."""

from __future__ import annotations

import socket
import threading
from pathlib import Path

import pytest
from gcs_fakes import FakeRouter, FakeVehicle, wait_for
from pymavlink.dialects.v20 import common as mavlink2

from formation_core.errors import ConfigError
from gcs import cli
from gcs.commands import COMMANDS, command_message, encode_command, parse_command
from gcs.link import Codec, parse_url
from gcs.model import GcsModel
from gcs.station import GroundStation

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def fakes():
    made: list[FakeVehicle] = []

    def add(v: FakeVehicle) -> FakeVehicle:
        made.append(v)
        return v.start()

    yield add
    for v in made:
        v.close()


def test_encoding_bytes_in_bytes_out() -> None:
    codec = Codec(255, 190)
    data = encode_command(codec, 6, 3, uav_id=4, confirmation=2)
    (m,) = Codec().decode(data)
    assert m.get_type() == "COMMAND_LONG"
    assert (m.get_srcSystem(), m.get_srcComponent()) == (255, 190)
    assert (m.target_system, m.target_component, m.command, m.confirmation) == (3, 191, 31010, 2)
    assert (m.param1, m.param2) == (6.0, 4.0)
    assert parse_command(m) == (6, 4)
    (m,) = Codec().decode(encode_command(codec, 9, 0))
    assert parse_command(m) == (9, None)
    assert {c.name: c.event for c in COMMANDS.values()} == {
        "form": 1, "dissolve": 9, "task-start": 7, "task-end": 8, "remove": 6, "add": 5}
    other = mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    assert parse_command(other) is None
    for bad in ((2, 1, None), (6, 1, None), (1, 1, 3), (5, 1, 300)):
        with pytest.raises(ConfigError):
            command_message(*bad)


def test_send_form_acknowledged_through_a_router(fakes, capsys) -> None:
    r = fakes(FakeRouter(4, fsm=1))
    rc = cli.main(["send", "form", "--listen", f"udpout:127.0.0.1:{r.port}",
                   "--timeout", "3", "--discover", "3"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "UAV 4: ACCEPTED" in out and "acknowledged by 1/1" in out
    assert r.commands == [(1, None, 0)]
    assert r.fsm == 2


def test_send_as_the_vehicles_gcs_udpin(fakes, capsys) -> None:
    port = free_udp_port()
    a = fakes(FakeVehicle(1, ("127.0.0.1", port), fsm=3))
    b = fakes(FakeVehicle(2, ("127.0.0.1", port), fsm=3))
    rc = cli.main(["send", "remove", "2", "--listen", f"udpin:127.0.0.1:{port}",
                   "--timeout", "3"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert a.commands == [(6, 2, 0)] and b.commands == [(6, 2, 0)]
    assert "acknowledged by 2/2" in out


def test_send_to_one_target(fakes, capsys) -> None:
    port = free_udp_port()
    a = fakes(FakeVehicle(1, ("127.0.0.1", port), fsm=3))
    b = fakes(FakeVehicle(2, ("127.0.0.1", port), fsm=3))
    rc = cli.main(["send", "task-start", "--target", "2", "--listen",
                   f"udpin:127.0.0.1:{port}", "--timeout", "3"])
    assert rc == 0, capsys.readouterr().out
    assert a.commands == [] and b.commands == [(7, None, 0)]


def test_silent_agent_times_out_with_retries(fakes, capsys) -> None:
    r = fakes(FakeRouter(5, answer=False))
    rc = cli.main(["send", "dissolve", "--listen", f"udpout:127.0.0.1:{r.port}",
                   "--timeout", "1.2", "--retry", "0.5"])
    out = capsys.readouterr().out
    assert rc == 1
    assert "UAV 5: NO_ACK after 3 attempt(s)" in out
    assert [c[2] for c in r.commands] == [0, 1, 2]  # confirmation counts retransmissions


def test_denied_is_a_failure_with_its_reason(fakes, capsys) -> None:
    r = fakes(FakeRouter(6, result=mavlink2.MAV_RESULT_DENIED))
    rc = cli.main(["send", "task-end", "--listen", f"udpout:127.0.0.1:{r.port}",
                   "--timeout", "2"])
    out = capsys.readouterr().out
    assert rc == 1
    assert "UAV 6: DENIED" in out and "denied: test" in out


def test_nobody_there_is_exit_1(capsys) -> None:
    port = free_udp_port()
    rc = cli.main(["send", "form", "--listen", f"udpin:127.0.0.1:{port}", "--discover", "0.3"])
    assert rc == 1
    assert "no UAV heard" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [
    ["send"], ["send", "remove"], ["send", "form", "3"], ["send", "fly"],
    ["send", "form", "--target", "x"], ["send", "form", "--timeout", "0"],
    ["send", "add", "300"], ["send", "form", "--listen", "tcp:1:2"],
    ["--listen", "udpout:a:1"], ["--relay", "udpout:a:1"], ["--forward", "udpin:a:1"],
    ["--duration", "-1"], ["--scenario", "/nonexistent.toml"], ["--bogus"],
])
def test_bad_usage_is_exit_2(argv, capsys) -> None:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err and len(err.splitlines()) == 1, err


def test_check_validates_without_opening(capsys) -> None:
    assert cli.main(["--check", "--scenario", str(PAPER), "--forward",
                     "udpout:host.docker.internal:14550", "--relay", "udpin:0.0.0.0:14551"]) == 0
    assert cli.main(["send", "add", "3", "--check"]) == 0


def test_dissolve_then_form_through_the_monitor_relay(fakes, capsys) -> None:
    """S3 -> S1 -> S2 -> S3 with the monitor running: gcs send goes through its relay."""
    station = GroundStation(parse_url("udpin:127.0.0.1:0"), GcsModel(),
                            relay=parse_url("udpin:127.0.0.1:0"))
    stop = threading.Event()
    worker = threading.Thread(target=station.run, kwargs={"should_stop": stop.is_set},
                              daemon=True)
    try:
        uavs = [fakes(FakeVehicle(v, station.vehicles.local_address, fsm=3)) for v in (1, 2, 3)]
        worker.start()
        relay = f"udpout:127.0.0.1:{station.clients[0].local_address[1]}"
        assert wait_for(lambda: station.model.uav_ids() == [1, 2, 3])
        for u in uavs:
            u.sim_t = 100.0
        assert cli.main(["send", "dissolve", "--listen", relay, "--timeout", "3"]) == 0
        assert [u.fsm for u in uavs] == [1, 1, 1]
        for u in uavs:
            u.sim_t = 110.0
        assert cli.main(["send", "form", "--listen", relay, "--timeout", "3"]) == 0
        assert [u.fsm for u in uavs] == [2, 2, 2]
        for u in uavs:  # the agents reach their slots (I2)
            u.transition(2, t_s=125.0)
        assert wait_for(lambda: len(station.model.transitions) == 9)
        assert wait_for(lambda: len(station.model.acks) >= 6)
    finally:
        stop.set()
        worker.join(timeout=5)
        station.close()
    out = capsys.readouterr().out
    assert out.count("acknowledged by 3/3") == 2
    # each step made by all three agents (the map's timeline needs their timed FSM reports,
    # which these fakes do not send: tests/test_gcs_tlog.py checks it against a replay)
    heard = sorted(station.model.transitions, key=lambda t: (t.t_s, t.uav))
    assert [(t.from_state, t.to_state, t.event) for t in heard[::3]] == [
        (3, 1, 9), (1, 2, 1), (2, 3, 2)]
    assert all(a.result_name == "ACCEPTED" for a in station.model.acks)
