"""Signing and hostile input against a running vehicle (signing on).

The fuzz test throws >= 100,000 malformed or hostile frames (random bytes, bad CRCs, truncated
frames, unknown message ids, bad incompat flags, unsigned, badly signed and replayed setpoints,
setpoints for other systems and components, NaN and bad-mask setpoints, command and parameter
floods) at both links while the agent streams one valid setpoint; afterwards the vehicle
still heartbeats at 1 Hz, answers commands, and its track is formation_core's plant under the
valid setpoint alone.
"""

from __future__ import annotations

import math
import os
import random
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from formation_core.scenario import load_scenario
from formation_core.vehicle import VehicleParams, plant_advance
from vehicle_sim.messages import GUIDED, Encoder, mavlink
from vehicle_sim.testing import MavClient, Received, VehicleProcess
from wire.signing import SigningVerifier, signing_timestamp

M = mavlink
ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
SCENARIO = load_scenario(PAPER)
KEY = bytes(range(100, 132))
SPEEDUP = 2.0
N_FRAMES = 100_000
FRAMES_PER_S = 15_000  # paced so that a loaded 2-core machine can still serve them


class Rig:
    def __init__(self, tmp: Path) -> None:
        key_file = tmp / "sign.key"
        key_file.write_text(KEY.hex())
        self.gcs = MavClient(key=KEY)
        self.api = MavClient(sysid=3, compid=191, key=KEY)
        self.proc = VehicleProcess([
            "--id", "3", "--scenario", str(PAPER), "--speedup", str(SPEEDUP),
            "--gcs-url", f"udpout:127.0.0.1:{self.gcs.port}",
            "--api-url", f"udpout:127.0.0.1:{self.api.port}",
            "--signing-key", str(key_file)])
        self.gcs_addr = self.gcs.vehicle(3)
        self.api_addr = self.api.vehicle(3)

    def close(self) -> None:
        self.proc.stop()
        self.gcs.close()
        self.api.close()


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    r = Rig(tmp_path)
    try:
        yield r
    finally:
        r.close()


def setpoint(speed: float, heading_deg: float, target: tuple[int, int] = (3, 1),
             mask: int = 2503) -> M.MAVLink_message:
    h = math.radians(heading_deg)
    return M.MAVLink_set_position_target_local_ned_message(
        0, target[0], target[1], M.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0, speed * math.cos(h),
        speed * math.sin(h), 0, 0, 0, 0, h, 0)


def no_ack(client: MavClient, command: int, wait_s: float = 0.5) -> bool:
    return not [r for r in client.collect(wait_s)
                if r.type == "COMMAND_ACK" and r.msg.command == command]


def test_signing_rejects_unsigned_bad_and_replayed_commands(rig: Rig) -> None:
    gcs, addr = rig.gcs, rig.gcs_addr
    # what the vehicle sends is signed with the key
    hb = gcs.wait(lambda r: r.type == "HEARTBEAT" and r.sysid == 3)
    assert SigningVerifier(KEY).verify(hb.raw, 3, 1, signing_timestamp(time.time())) is None
    cmd = M.MAVLink_command_long_message(3, 1, M.MAV_CMD_GET_HOME_POSITION, 0, 0, 0, 0, 0, 0,
                                         0, 0)
    unsigned = MavClient()
    badkey = MavClient(key=bytes(32))
    try:
        unsigned.send(cmd, addr)
        assert no_ack(unsigned, 410)
        badkey.send(cmd, addr)
        assert no_ack(badkey, 410)
        gcs.drain()
        raw = gcs.send(cmd, addr)
        gcs.wait(lambda r: r.type == "COMMAND_ACK" and r.msg.command == 410)
        gcs.send_raw(raw, addr)  # replay
        assert no_ack(gcs, 410)
        # unsigned setpoints do not move it either
        ack = gcs.command(addr, (3, 1), M.MAV_CMD_DO_SET_MODE, [1, GUIDED])
        assert ack.result == M.MAV_RESULT_ACCEPTED
        for _ in range(5):
            unsigned.send(setpoint(200.0, 80.0), rig.api_addr)
        # signed traffic is routed unchanged, signature included
        rig.api.drain()
        raw = gcs.send(M.MAVLink_command_long_message(3, 191, 31010, 0, 1, 0, 0, 0, 0, 0, 0),
                       addr)
        assert rig.api.wait(lambda r: r.type == "COMMAND_LONG").raw == raw
        raw = rig.api.send(M.MAVLink_statustext_message(5, b"FSM S1>S2 I1 t=0.0"),
                           rig.api_addr)
        assert gcs.wait(lambda r: r.type == "STATUSTEXT" and r.compid == 191).raw == raw
    finally:
        unsigned.close()
        badkey.close()
    result = rig.proc.stop()
    assert result is not None
    c = result["vehicles"]["3"]["counters"]
    assert c["unsigned"] >= 6 and c["bad_signature"] >= 1 and c["replay"] >= 1
    assert c["sp_accepted"] == 0 and result["vehicles"]["3"]["speed_mps"] == 152.0


# --------------------------------------------------------------------------- fuzz


class Hostile:
    """Builds the hostile frames; each call returns one datagram and its frame count."""

    def __init__(self, captured: list[bytes], rng: random.Random) -> None:
        self.rng = rng
        self.captured = captured  # legit, signed setpoints of an older command: replays
        self.other = Encoder(254, 190, link_id=5, key=KEY)  # a signing peer of its own
        wrongkey = Encoder(255, 190, link_id=0, key=bytes(32))
        plain = Encoder(255, 190)
        ts = signing_timestamp(2.0e9)  # far future: must not poison the real stream
        bad_sp = setpoint(200.0, 80.0)
        self.unsigned = [plain.encode(bad_sp), plain.encode(setpoint(100.0, 110.0))]
        self.badsig = [wrongkey.encode(bad_sp, ts + i) for i in range(50)]
        self.wrong_target = [setpoint(200.0, 80.0, target=t)
                             for t in ((7, 1), (200, 1), (3, 42), (3, 190))]
        self.local_noise = [m for m in (
            setpoint(200.0, 80.0, mask=0), setpoint(200.0, 80.0, mask=3576),
            setpoint(math.nan, 80.0), M.MAVLink_set_position_target_local_ned_message(
                0, 3, 1, M.MAV_FRAME_LOCAL_NED, 2503, 0, 0, 0, 10, 10, 0, 0, 0, 0, math.inf, 0),
            M.MAVLink_command_long_message(3, 1, 54321, 0, 0, 0, 0, 0, 0, 0, 0),
            M.MAVLink_param_request_read_message(3, 1, b"LIM_V_MAX", -1),
            M.MAVLink_param_set_message(3, 1, b"LIM_V_MIN", 500.0, 9),
            M.MAVLink_command_long_message(3, 1, 176, 0, 1, 99, 0, 0, 0, 0, 0),  # no such mode
        )]
        self.valid = [*self.unsigned, *self.badsig, *captured]

    def signed(self, msg: M.MAVLink_message) -> bytes:
        """Correctly signed, fresh: only what the message says can make it hostile."""
        return self.other.encode(msg, signing_timestamp(time.time()))

    def frame(self) -> bytes:
        rng = self.rng
        kind = rng.randrange(10)
        if kind == 0:
            return os.urandom(rng.randint(1, 280))
        if kind == 1:  # bad CRC
            b = bytearray(rng.choice(self.valid))
            i = rng.randrange(1, len(b))
            b[i] ^= 1 << rng.randrange(8)
            return bytes(b)
        if kind == 2:  # truncated
            b = rng.choice(self.valid)
            return b[:rng.randrange(1, len(b) - 1)]
        if kind == 3:  # unknown message id, random payload
            n = rng.randint(0, 60)
            hdr = bytes([0xFD, n, rng.choice([0, 1]), 0, rng.randrange(256), 254, 190])
            return hdr + rng.randrange(20000, 1 << 24).to_bytes(3, "little") + os.urandom(n + 2)
        if kind == 4:  # unknown incompat flags
            b = bytearray(rng.choice(self.valid))
            b[2] |= 0x02 << rng.randrange(7)
            return bytes(b)
        if kind == 5:
            return rng.choice(self.unsigned)
        if kind == 6:
            return rng.choice(self.badsig)
        if kind == 7:
            return rng.choice(self.captured)
        if kind == 8:
            return self.signed(rng.choice(self.wrong_target))
        return self.signed(rng.choice(self.local_noise))

    def datagram(self) -> tuple[bytes, int]:
        n = self.rng.choice((1, 1, 2, 4))
        return b"".join(self.frame() for _ in range(n)), n


def lpn_state(r: Received) -> tuple[float, np.ndarray]:
    m = r.msg
    return m.time_boot_ms / 1000.0, np.array([m.x, m.y, math.hypot(m.vx, m.vy),
                                              math.atan2(m.vy, m.vx)])


def test_fuzz_100k_frames(rig: Rig) -> None:
    gcs, api = rig.gcs, rig.api
    ack = api.command(rig.api_addr, (3, 1), M.MAV_CMD_DO_SET_MODE, [1, GUIDED])
    assert ack.result == M.MAV_RESULT_ACCEPTED
    # legit setpoints of an old command, captured for replay
    old = setpoint(195.0, 82.0)
    captured = []
    for _ in range(10):
        captured.append(api.send(old, rig.api_addr))
        gcs.collect(0.2 / SPEEDUP)
    valid = setpoint(140.0, 100.0)
    u = np.array([math.hypot(np.float32(valid.vx), np.float32(valid.vy)),
                  float(np.float32(valid.yaw))])
    keep: list[Received] = []

    def listen(wall_s: float) -> None:
        keep.extend(gcs.collect(wall_s))

    def newest() -> float:
        return max((r.msg.time_boot_ms for r in keep if r.type == "LOCAL_POSITION_NED"),
                   default=0) / 1000.0

    sp_every = 0.2 / SPEEDUP  # 5 Hz simulated, as the agent does
    for _ in range(10):  # 2 s simulated of the valid setpoint before the fuzz
        api.send(valid, rig.api_addr)
        listen(sp_every)
    t_start = newest() + 1.0  # by then only the valid command is in effect

    hostile = Hostile(captured, random.Random(1234))
    shooter = MavClient()
    targets = (rig.gcs_addr, rig.api_addr)
    sent = 0
    hb_during: list[float] = []
    try:
        next_sp = pace = time.monotonic()
        while sent < N_FRAMES:
            for _ in range(20):
                data, n = hostile.datagram()
                shooter.send_raw(data, targets[sent % 2])
                sent += n
            now = time.monotonic()
            if now >= next_sp:
                api.send(valid, rig.api_addr)
                next_sp = now + sp_every
            pace += 20 * 2 / FRAMES_PER_S  # ~2 frames per datagram
            listen(max(pace - time.monotonic(), 0.0))
            shooter.drain()
        hb_during = [r.wall_s for r in keep if r.type == "HEARTBEAT" and r.sysid == 3
                     and r.compid == 1]
        for _ in range(15):  # 3 s simulated after the fuzz, still streaming the setpoint
            api.send(valid, rig.api_addr)
            listen(sp_every)
    finally:
        shooter.close()
    assert sent >= N_FRAMES

    # heartbeat at 1 Hz (simulated) during and after the fuzz, never stalled
    hbs = [r.wall_s for r in keep if r.type == "HEARTBEAT" and r.sysid == 3 and r.compid == 1]
    periods = np.diff(hbs) * SPEEDUP
    assert len(hb_during) >= 3 and len(periods) >= 5
    assert np.median(periods) == pytest.approx(1.0, abs=0.1) and periods.max() < 1.6
    # it answers commands
    ack = gcs.command(rig.gcs_addr, (3, 1), M.MAV_CMD_REQUEST_MESSAGE, [148])
    assert ack.result == M.MAV_RESULT_ACCEPTED
    result = rig.proc.stop()  # before the setpoints' silence could trip the failsafe
    assert result is not None
    # and its track is the plant under the valid setpoint only
    samples = [lpn_state(r) for r in keep if r.type == "LOCAL_POSITION_NED"]
    t0, x0 = next(s for s in samples if s[0] >= t_start)
    later = [s for s in samples if s[0] > t0]
    assert later and later[-1][0] - t0 > 5.0
    vp = VehicleParams.from_limits(SCENARIO.limits, SCENARIO.dt_s)
    t_prev, expect = t0, x0
    for t, x in later:
        expect = plant_advance(expect, u, vp, t - t_prev, SCENARIO.dmpc.physics_dt_s)
        t_prev = t
        assert np.abs(x[:2] - expect[:2]).max() < 0.3, (t, x, expect)
        assert x[2] == pytest.approx(expect[2], abs=0.01) and x[3] == pytest.approx(
            expect[3], abs=1e-4)

    c = result["vehicles"]["3"]["counters"]
    hostile_events = sum(c[k] for k in (
        "bad_prefix", "truncated", "bad_incompat", "bad_crc", "bad_payload", "unknown_msg",
        "unsigned", "bad_signature", "replay", "wrong_target", "sp_ignored_mask",
        "sp_bad_value", "cmd_unsupported", "cmd_denied", "param_rejected", "forwarded"))
    assert hostile_events >= 0.9 * N_FRAMES, c
    for k in ("bad_crc", "truncated", "unknown_msg", "bad_incompat", "unsigned",
              "bad_signature", "replay", "wrong_target", "sp_ignored_mask", "sp_bad_value"):
        assert c[k] > 0, k
    assert c["handler_error"] == 0 and c["failsafe"] == 0
    assert result["vehicles"]["3"]["mode"] == "GUIDED"
