"""Codec, UDP link, the running ground station (routing, relay) and its tlog."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest
from gcs_fakes import FakeVehicle, wait_for
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from formation_core.errors import ConfigError
from gcs.link import Codec, UdpLink, parse_url
from gcs.model import GcsModel
from gcs.station import GroundStation

MAVLOGDUMP = Path(sys.executable).with_name("mavlogdump.py")


def hb(sysid: int, compid: int = 1) -> bytes:
    return Codec(sysid, compid).encode(mavlink2.MAVLink_heartbeat_message(1, 0, 0, 1, 4, 3))


def test_parse_url() -> None:
    assert str(parse_url("udpin:0.0.0.0:14550")) == "udpin:0.0.0.0:14550"
    assert parse_url("udp:127.0.0.1:0").mode == "udpin"
    assert parse_url("udpout:gcs:14550").host == "gcs"
    for bad in ("tcp:1.2.3.4:5", "udpin:1.2.3.4", "udpout:h:0", "udpin:h:x", "udpin::5"):
        with pytest.raises(ConfigError):
            parse_url(bad)


def test_codec_drops_and_counts_malformed_bytes() -> None:
    good = hb(3)
    codec = Codec()
    msgs = codec.decode(good + good)
    assert [m.get_srcSystem() for m in msgs] == [3, 3]
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    assert codec.decode(bytes(bad_crc)) == []
    assert codec.decode(b"\x00\x01garbage") == []
    assert codec.decode(good[:-4]) == []  # truncated at the end of the datagram
    # the truncated tail is not glued to the next datagram
    (m,) = codec.decode(good)
    assert m.get_type() == "HEARTBEAT"
    assert codec.stats.bad >= 3 and codec.stats.packets == 3
    assert bytes(m.get_msgbuf()) == good


def test_link_remembers_each_sysid_address() -> None:
    with UdpLink(parse_url("udpin:127.0.0.1:0")) as link, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as a, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as b:
        a.bind(("127.0.0.1", 0))
        b.bind(("127.0.0.1", 0))
        a.sendto(hb(1), link.local_address)
        b.sendto(hb(2), link.local_address)
        got: list = []
        assert wait_for(lambda: len(got) >= 2, step=lambda: got.extend(link.recv(0.05)))
        assert link.address_of(1) == a.getsockname()
        assert link.address_of(2) == b.getsockname()
        assert link.send(b"to-two", 2) == 1
        b.settimeout(2)
        assert b.recvfrom(100)[0] == b"to-two"
        assert link.send(b"to-all") == 2


@pytest.fixture
def station(tmp_path):
    gs = GroundStation(parse_url("udpin:127.0.0.1:0"), GcsModel(),
                       tlog=tmp_path / "gcs.tlog", relay=parse_url("udpin:127.0.0.1:0"))
    yield gs
    gs.close()


@pytest.fixture
def vehicles(station):
    made: list[FakeVehicle] = []

    def make(sysid: int, **kw) -> FakeVehicle:
        v = FakeVehicle(sysid, station.vehicles.local_address, **kw)
        made.append(v)
        return v

    yield make
    for v in made:
        v.close()


def _fly(station: GroundStation, v1: FakeVehicle, v2: FakeVehicle) -> None:
    for k in range(5):
        t = float(k)
        for v, north in ((v1, 8200.0), (v2, 7700.0)):
            v.heartbeat()
            v.position(t, north, 2800.0 + 152.0 * t, 152.0, 90.0)
            if v.has_agent:
                v.agent_values(t, vcmd=150.0, hdgcmd_deg=91.0)
        station.step(0.01)
    v1.transition(1, t_s=0.0)
    v1.transition(2, t_s=3.0)
    v2.statustext("a vehicle text", agent=False)


def test_station_tlog_opens_in_pymavlink_with_every_sender(station, vehicles, tmp_path) -> None:
    v1, v2 = vehicles(1), vehicles(2, agent=False)  # two vehicles, one agent (behind UAV 1)
    _fly(station, v1, v2)
    # 5 x (2 HB + 2 positions + 4 agent values) for UAV 1, 5 x 3 for UAV 2, 3 texts
    assert wait_for(lambda: station.model.messages >= 58, step=lambda: station.step(0.02))
    assert len(station.model.transitions) == 2
    station.close()
    tlog = tmp_path / "gcs.tlog"
    conn = mavutil.mavlink_connection(str(tlog))
    seen: dict[tuple[int, int, str], int] = {}
    texts = []
    while (m := conn.recv_match()) is not None:
        key = (m.get_srcSystem(), m.get_srcComponent(), m.get_type())
        seen[key] = seen.get(key, 0) + 1
        if m.get_type() == "STATUSTEXT":
            texts.append(m.text)
        assert m._timestamp > 1.6e9  # wall-clock µs, as QGC/MAVProxy write them
    conn.close()
    for sysid in (1, 2):
        assert seen.get((sysid, 1, "HEARTBEAT"), 0) >= 5
        assert seen.get((sysid, 1, "GLOBAL_POSITION_INT"), 0) == 5
    assert seen[(1, 191, "HEARTBEAT")] >= 5
    assert seen[(1, 191, "NAMED_VALUE_INT")] >= 10
    assert seen[(255, 190, "HEARTBEAT")] >= 1  # the station's own heartbeat
    assert "FSM S1>S2 I1 t=0.0" in texts and "FSM S2>S3 I2 t=3.0" in texts
    assert "a vehicle text" in texts
    assert not any(k[0] == 2 and k[1] == 191 for k in seen)
    # and mavlogdump.py, the standard tool, reads it too
    out = subprocess.run([sys.executable, str(MAVLOGDUMP), "--types", "GLOBAL_POSITION_INT",
                          str(tlog)], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.count("GLOBAL_POSITION_INT") == 10


def test_station_counts_bad_packets_and_sends_heartbeat(station, vehicles) -> None:
    v = vehicles(7)
    v.sock.sendto(b"\xfd\x09garbage-not-mavlink", station.vehicles.local_address)
    v.heartbeat()
    assert wait_for(lambda: station.model.uav_ids() == [7], step=lambda: station.step(0.02))
    assert wait_for(lambda: station.bad_packets >= 1, step=lambda: station.step(0.02))
    station._last_hb = -1e9
    station.step(0.0)
    v.sock.settimeout(2.0)
    data, _ = v.sock.recvfrom(1000)
    (m,) = Codec().decode(data)
    assert (m.get_type(), m.get_srcSystem(), m.get_srcComponent(), m.type) == (
        "HEARTBEAT", 255, 190, mavlink2.MAV_TYPE_GCS)


def test_relay_shares_vehicles_with_another_client(station, vehicles) -> None:
    """A second ground station (like QGC or gcs send) goes through the relay both ways."""
    v = vehicles(3).start()  # serves commands; heartbeats at 5 Hz
    relay_addr = station.clients[0].local_address
    with UdpLink(parse_url(f"udpout:127.0.0.1:{relay_addr[1]}")) as client:
        client.send(Codec(254, 190).encode(
            mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)))
        got: list = []

        def pump() -> None:
            station.step(0.02)
            got.extend(client.recv(0.0))

        assert wait_for(lambda: any(r.msg.get_srcSystem() == 3 for r in got), step=pump)
        # the client's command reaches the vehicle through the station
        client.send(Codec(254, 190).encode(mavlink2.MAVLink_command_long_message(
            3, 191, 31010, 0, 9.0, 0, 0, 0, 0, 0, 0)))
        assert wait_for(lambda: v.commands, step=pump)
        assert v.commands[0][0] == 9
        assert (254, 190) in station.model.other_gcs
        assert station.stats.routed_to_clients > 0 and station.stats.routed_to_vehicles > 0
