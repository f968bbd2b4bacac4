"""vehicle_sim codec and signing, bytes in / bytes out (no sockets)."""

from __future__ import annotations

import hashlib
import math

import pytest

from formation_core.errors import ConfigError
from formation_core.geometry import ned_to_geodetic
from vehicle_sim import messages as msgs
from vehicle_sim.messages import Encoder, Snapshot, mavlink, split_datagram, target_of
from wire.signing import SigningVerifier, load_key, signing_timestamp

M = mavlink
KEY = bytes(range(32))
NOW = signing_timestamp(1.8e9)


def decoder() -> M.MAVLink:
    return M.MAVLink(None)


def frames(data: bytes) -> list[msgs.Frame]:
    return list(split_datagram(data, decoder()))


def command(target: tuple[int, int] = (3, 1), cmd: int = 512) -> M.MAVLink_message:
    return M.MAVLink_command_long_message(target[0], target[1], cmd, 0, 148, 0, 0, 0, 0, 0, 0)


def test_valid_frame_decodes_with_header_fields() -> None:
    raw = Encoder(255, 190).encode(command())
    (fr,) = frames(raw)
    assert fr.error is None and fr.msg is not None
    assert (fr.sysid, fr.compid, fr.msgid, fr.signed) == (255, 190, 76, False)
    assert fr.raw == raw
    assert fr.msg.command == 512 and fr.msg.param1 == 148
    assert target_of(fr.msg) == (3, 1)


def test_encoder_sequence_increments_and_wraps() -> None:
    enc = Encoder(3, 1)
    seqs = [enc.encode(msgs.heartbeat(1, True))[4] for _ in range(258)]
    assert seqs[:3] == [0, 1, 2] and seqs[255] == 255 and seqs[256] == 0


@pytest.mark.parametrize(("mutate", "reason"), [
    (lambda b: b[:-3], "truncated"),
    (lambda b: b[:5], "truncated"),
    (lambda b: b[:-2] + bytes([b[-2] ^ 0xFF, b[-1]]), "bad_crc"),
    (lambda b: b[:12] + bytes([b[12] ^ 0x55]) + b[13:], "bad_crc"),
    (lambda b: b[:2] + b"\x80" + b[3:], "bad_incompat"),
    (lambda b: b"\x00\x01\x02" + b, "bad_prefix"),
])
def test_malformed_frames_are_classified(mutate, reason: str) -> None:  # type: ignore[no-untyped-def]
    raw = Encoder(255, 190).encode(command())
    got = frames(mutate(raw))
    assert reason in [f.error for f in got]


def test_unknown_msgid_is_not_an_error_of_the_parser() -> None:
    raw = bytearray(Encoder(255, 190).encode(command()))
    raw[7:10] = (60123).to_bytes(3, "little")
    (fr,) = frames(bytes(raw))
    assert fr.error == "unknown_msg" and fr.msgid == 60123


def test_several_frames_and_garbage_in_one_datagram() -> None:
    enc = Encoder(255, 190)
    a, b = enc.encode(command()), enc.encode(msgs.heartbeat(1, True))
    got = frames(b"\x11\x22" + a + b"\x33" + b)
    assert [f.error for f in got] == ["bad_prefix", None, "bad_prefix", None]
    assert got[1].raw == a and got[3].raw == b


def test_split_never_raises_on_random_bytes() -> None:
    import random

    rng = random.Random(7)
    dec = decoder()
    for _ in range(3000):
        data = bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 300)))
        if rng.random() < 0.5:
            data = b"\xfd" + data
        for fr in split_datagram(data, dec):
            assert fr.error is not None or fr.msg is not None


def test_mavlink1_frames_are_decoded() -> None:
    mav = M.MAVLink(None, 255, 190)
    raw = command().pack(mav, force_mavlink1=True)
    (fr,) = frames(raw)
    assert fr.msg is not None and fr.version == 1 and fr.msg.command == 512


# --------------------------------------------------------------------------- signing


def signed(key: bytes = KEY, ts: int = NOW, link_id: int = 0, msg=None) -> bytes:  # type: ignore[no-untyped-def]
    return Encoder(255, 190, link_id=link_id, key=key).encode(msg or command(), ts)


def test_signed_frame_layout_matches_the_spec() -> None:
    raw = signed(ts=NOW)
    assert raw[2] & 0x01  # incompat flag
    assert raw[-13] == 0  # link id
    assert int.from_bytes(raw[-12:-6], "little") == NOW
    assert raw[-6:] == hashlib.sha256(KEY + raw[:-6]).digest()[:6]


def test_verifier_accepts_good_and_rejects_bad_unsigned_replay() -> None:
    v = SigningVerifier(KEY)
    good = signed(ts=NOW)
    assert v.verify(good, 255, 190, NOW) is None
    assert v.verify(good, 255, 190, NOW) == "replay"  # same timestamp again
    assert v.verify(signed(ts=NOW - 5), 255, 190, NOW) == "replay"  # older
    assert v.verify(signed(ts=NOW + 1), 255, 190, NOW) is None
    assert v.verify(signed(key=bytes(32), ts=NOW + 9), 255, 190, NOW) == "bad_signature"
    assert v.verify(Encoder(255, 190).encode(command()), 255, 190, NOW) == "unsigned"
    tampered = bytearray(signed(ts=NOW + 2))
    tampered[12] ^= 1
    assert v.verify(bytes(tampered), 255, 190, NOW) == "bad_signature"


def test_new_stream_must_be_within_a_minute_of_local_time() -> None:
    v = SigningVerifier(KEY)
    old = NOW - 61 * 100_000
    assert v.verify(signed(ts=old, link_id=7), 255, 190, NOW) == "replay"
    assert v.verify(signed(ts=NOW - 59 * 100_000, link_id=8), 255, 190, NOW) is None


def test_badly_signed_frame_never_advances_the_stream_timestamp() -> None:
    """pymavlink records the timestamp before checking the signature; we must not."""
    v = SigningVerifier(KEY)
    assert v.verify(signed(ts=NOW), 255, 190, NOW) is None
    forged = signed(key=b"\x01" * 32, ts=NOW + 10**9)
    assert v.verify(forged, 255, 190, NOW) == "bad_signature"
    assert v.verify(signed(ts=NOW + 1), 255, 190, NOW) is None


def test_streams_are_per_sender_and_link() -> None:
    v = SigningVerifier(KEY)
    assert v.verify(signed(ts=NOW, link_id=0), 255, 190, NOW) is None
    assert v.verify(signed(ts=NOW, link_id=1), 255, 190, NOW) is None


def test_load_key_formats(tmp_path) -> None:  # type: ignore[no-untyped-def]
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    hexf = tmp_path / "hex.key"
    hexf.write_text(KEY.hex() + "\n")
    phrase = tmp_path / "phrase.key"
    phrase.write_text("correct horse\n")
    assert load_key(raw) == KEY
    assert load_key(hexf) == KEY
    assert load_key(phrase) == hashlib.sha256(b"correct horse").digest()
    empty = tmp_path / "empty.key"
    empty.write_text("  \n")
    with pytest.raises(ConfigError):
        load_key(empty)
    with pytest.raises(ConfigError):
        load_key(tmp_path / "missing.key")


# --------------------------------------------------------------------------- builders


def snap(**kw: float) -> Snapshot:
    base = dict(t_s=12.34, north_m=8700.0, east_m=2800.0, speed_mps=152.0,
                heading_rad=math.radians(100.0), turn_rate_rps=math.radians(3.0),
                speed_cmd_mps=160.0, heading_cmd_rad=math.radians(105.0), lat0_deg=47.397742,
                lon0_deg=8.545594, alt_m=1000.0, home_north_m=8700.0, home_east_m=2800.0,
                v_min_mps=100.0, v_max_mps=200.0, mode=msgs.GUIDED, armed=True)
    base.update(kw)
    return Snapshot(**base)  # type: ignore[arg-type]


def roundtrip(msg: M.MAVLink_message) -> M.MAVLink_message:
    (fr,) = frames(Encoder(3, 1).encode(msg))
    assert fr.msg is not None
    return fr.msg


def test_heartbeat_flags_per_mode() -> None:
    hb = roundtrip(msgs.heartbeat(msgs.GUIDED, True))
    assert (hb.type, hb.autopilot, hb.custom_mode) == (1, 0, msgs.GUIDED)
    assert hb.base_mode == (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED
                            | M.MAV_MODE_FLAG_GUIDED_ENABLED)
    assert hb.system_status == M.MAV_STATE_ACTIVE
    fs = roundtrip(msgs.heartbeat(msgs.FAILSAFE, True))
    assert fs.custom_mode == msgs.FAILSAFE and fs.system_status == M.MAV_STATE_CRITICAL
    assert not fs.base_mode & M.MAV_MODE_FLAG_GUIDED_ENABLED
    hold = roundtrip(msgs.heartbeat(msgs.HOLD, False))
    assert hold.base_mode == M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def test_telemetry_values() -> None:
    s = snap()
    gpi = roundtrip(msgs.telemetry(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, s))
    lat, lon = ned_to_geodetic(s.lat0_deg, s.lon0_deg, s.north_m, s.east_m)
    assert gpi.lat == round(float(lat) * 1e7) and gpi.lon == round(float(lon) * 1e7)
    assert gpi.time_boot_ms == 12340 and gpi.hdg == 10000 and gpi.alt == 1_000_000
    assert math.hypot(gpi.vx, gpi.vy) == pytest.approx(15200, abs=1)
    lpn = roundtrip(msgs.telemetry(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, s))
    assert (lpn.x, lpn.y) == (pytest.approx(8700.0), pytest.approx(2800.0))
    att = roundtrip(msgs.telemetry(M.MAVLINK_MSG_ID_ATTITUDE, s))
    assert att.yaw == pytest.approx(math.radians(100.0), abs=1e-6)
    assert att.roll == pytest.approx(math.atan(152.0 * math.radians(3.0) / 9.80665), abs=1e-6)
    hud = roundtrip(msgs.telemetry(M.MAVLINK_MSG_ID_VFR_HUD, s))
    assert hud.heading == 100 and hud.groundspeed == pytest.approx(152.0)
    tgt = roundtrip(msgs.telemetry(M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, s))
    assert tgt.type_mask == 2503 and tgt.yaw == pytest.approx(math.radians(105.0), abs=1e-6)
    assert math.hypot(tgt.vx, tgt.vy) == pytest.approx(160.0, abs=1e-3)
    west = roundtrip(msgs.telemetry(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                                    snap(heading_rad=-math.pi / 2)))
    assert west.hdg == 27000
    for mid in msgs.STREAM_IDS:
        assert roundtrip(msgs.telemetry(mid, s)).get_msgId() == mid


def test_statustext_is_cut_to_50_bytes() -> None:
    st = roundtrip(msgs.statustext(M.MAV_SEVERITY_INFO, "x" * 80))
    assert len(st.text) == 50
