"""Plan payload v1 and v2: layout, round trip, every rejection reason, and fuzzing."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from formation_core.errors import PayloadError
from formation_core.plan import S3, FormationView, Plan
from wire.plan_codec import (
    HEADER_SIZE,
    MAX_HORIZON,
    MAX_PAYLOAD_BYTES,
    VERSION,
    VERSION_COMPACT,
    PlanPayloadError,
    decode_plan,
    encode_plan,
)


def make_plan(rng: np.random.Generator | None = None, n: int = 8) -> Plan:
    if rng is None:
        view = FormationView(
            state=S3, epoch=7, author=2, members=frozenset({1, 2, 3}),
            sensed=frozenset({"ewr0", "adr1"}), jammers=(("ewr0", 3), ("adr1", 1)),
            slots=((1, 0), (2, 2), (3, 1)), detours=((12.5, 0), (40.0, 2)),
        )
        states = np.arange(n * 4, dtype=float).reshape(n, 4) * 1.5
        return Plan(2, 41, 12.0, 0.5, np.array([1.0, -2.0, 150.0, 1.5]), states, view)
    n = int(rng.integers(0, MAX_HORIZON + 1))
    ids = [int(i) for i in rng.choice(np.arange(1, 255), size=int(rng.integers(0, 12)),
                                      replace=False)]
    keys = sorted({f"{rng.choice(['ewr', 'adr'])}{int(rng.integers(0, 256))}"
                   for _ in range(int(rng.integers(0, 6)))})
    view = FormationView(
        state=int(rng.integers(1, 6)),
        epoch=int(rng.integers(0, 2**32)),
        author=int(rng.integers(0, 255)),
        members=frozenset(ids),
        sensed=frozenset(keys),
        jammers=tuple((k, int(rng.integers(1, 255))) for k in keys),
        slots=tuple((v, int(rng.integers(0, 256))) for v in ids),
        detours=tuple((float(rng.normal() * 1e3), int(rng.integers(0, 256)))
                      for _ in range(int(rng.integers(0, 4)))),
    )
    scale = 10.0 ** rng.integers(-3, 7)
    return Plan(
        sender=int(rng.integers(1, 255)),
        seq=int(rng.integers(0, 2**32)),
        t0_s=float(rng.normal() * 1e4),
        dt_s=float(rng.uniform(1e-3, 10)),
        state0=rng.normal(size=4) * scale,
        states=rng.normal(size=(n, 4)) * scale,
        view=view,
    )


def assert_same(a: Plan, b: Plan) -> None:
    assert (a.sender, a.seq, a.t0_s, a.dt_s) == (b.sender, b.seq, b.t0_s, b.dt_s)
    assert a.state0.tobytes() == np.asarray(b.state0, dtype="<f8").tobytes()
    assert a.states.shape == np.shape(b.states)
    assert a.states.tobytes() == np.asarray(b.states, dtype="<f8").tobytes()
    assert a.view == b.view


def reason_of(data: bytes) -> str:
    with pytest.raises(PlanPayloadError) as info:
        decode_plan(data)
    return info.value.reason


# --------------------------------------------------------------------------- layout


def test_layout_matches_wire_md() -> None:
    plan = make_plan()
    data = encode_plan(plan)
    n = 8
    assert HEADER_SIZE == 28
    assert data[:2] == b"FP" and data[2] == 1 and data[3] == 2
    assert struct.unpack_from("<I", data, 4)[0] == 41
    assert struct.unpack_from("<dd", data, 8) == (12.0, 0.5)
    assert data[24] == S3 and data[25] == n
    view_len = struct.unpack_from("<H", data, 26)[0]
    assert len(data) == 28 + 32 * (n + 1) + view_len
    assert struct.unpack_from("<4d", data, 28) == (1.0, -2.0, 150.0, 1.5)
    view = data[28 + 32 * (n + 1):]
    # epoch u32, author u8, members 3 x u8
    assert struct.unpack_from("<IB", view, 0) == (7, 2)
    assert view[5:9] == bytes([3, 1, 2, 3])
    # sensed sorted by (kind, index): ewr0 = (0, 0), adr1 = (1, 1)
    assert view[9:14] == bytes([2, 0, 0, 1, 1])
    # jammers in order: (ewr0 -> 3), (adr1 -> 1)
    assert view[14:21] == bytes([2, 0, 0, 3, 1, 1, 1])
    assert view[21:28] == bytes([3, 1, 0, 2, 2, 3, 1])
    assert view[28] == 2 and struct.unpack_from("<dB", view, 29) == (12.5, 0)
    assert view[47] == 0 and view[48] == 0  # no ready members, no known states
    assert len(view) == 29 + 2 * 9 + 2


def test_round_trip_example_and_decoded_arrays_are_writable() -> None:
    plan = make_plan()
    back = decode_plan(encode_plan(plan))
    assert_same(back, plan)
    back.states[0, 0] = 1.0  # a private copy, not a view on the bytes
    back.state0[0] = 1.0
    assert back.states.dtype == np.float64


def test_random_plans_round_trip_exactly_and_canonically() -> None:
    rng = np.random.default_rng(1)
    for _ in range(400):
        plan = make_plan(rng)
        data = encode_plan(plan)
        assert len(data) <= MAX_PAYLOAD_BYTES
        back = decode_plan(data)
        assert_same(back, plan)
        assert encode_plan(back) == data


def test_special_floats_survive_bit_for_bit() -> None:
    plan = make_plan()
    odd = np.array([-0.0, 5e-324, 1.7976931348623157e308, -1e-300])
    back = decode_plan(encode_plan(Plan(1, 0, -0.0, 5e-324, odd, odd[None, :], plan.view)))
    assert back.state0.tobytes() == odd.tobytes()
    assert np.signbit(back.t0_s) and back.dt_s == 5e-324


def test_zero_horizon_and_empty_view() -> None:
    plan = Plan(254, 2**32 - 1, 0.0, 1.0, np.zeros(4), np.zeros((0, 4)), FormationView())
    data = encode_plan(plan)
    assert len(data) == 28 + 32 + 12
    assert_same(decode_plan(data), plan)


def test_largest_payload_fits_and_bigger_is_refused() -> None:
    big = FormationView(
        members=frozenset(range(1, 255)),
        slots=tuple((v, v % 256) for v in range(1, 120)),
        sensed=frozenset(f"ewr{k}" for k in range(200)),
        jammers=tuple((f"ewr{k}", 1) for k in range(200)),
        detours=tuple((float(k), k) for k in range(250)),  # too big even for version 3
    )
    with pytest.raises(PlanPayloadError) as info:
        encode_plan(Plan(1, 0, 0.0, 1.0, np.zeros(4), np.zeros((60, 4)), big))
    assert info.value.reason == "oversize"
    fits = FormationView(members=frozenset(range(1, 255)), slots=((1, 0),))
    data = encode_plan(Plan(1, 0, 0.0, 1.0, np.zeros(4), np.zeros((60, 4)), fits))
    assert len(data) <= MAX_PAYLOAD_BYTES
    assert decode_plan(data).view == fits


# --------------------------------------------------------------------------- encode errors


@pytest.mark.parametrize(
    ("changes", "reason"),
    [
        ({"sender": 0}, "sender"),
        ({"sender": 255}, "sender"),
        ({"sender": True}, "sender"),
        ({"seq": -1}, "seq"),
        ({"seq": 2**32}, "seq"),
        ({"t0_s": float("nan")}, "nonfinite"),
        ({"dt_s": float("inf")}, "nonfinite"),
        ({"dt_s": 0.0}, "dt"),
        ({"states": np.zeros((61, 4))}, "horizon"),
        ({"states": np.zeros((3, 3))}, "shape"),
        ({"state0": np.zeros(5)}, "shape"),
        ({"state0": np.array([0.0, np.nan, 0, 0])}, "nonfinite"),
        ({"view": FormationView(state=0)}, "state"),
        ({"view": FormationView(state=6)}, "state"),
        ({"view": FormationView(epoch=-1)}, "view"),
        ({"view": FormationView(author=255)}, "view"),
        ({"view": FormationView(members=frozenset({0}))}, "view"),
        ({"view": FormationView(sensed=frozenset({"sam1"}))}, "view"),
        ({"view": FormationView(sensed=frozenset({"ewr01"}))}, "view"),
        ({"view": FormationView(sensed=frozenset({"ewr256"}))}, "view"),
        ({"view": FormationView(jammers=(("ewr0", 1), ("ewr0", 2)))}, "view"),
        ({"view": FormationView(slots=((1, 0), (1, 1)))}, "view"),
        ({"view": FormationView(slots=((1, 256),))}, "view"),
        ({"view": FormationView(detours=((float("inf"), 0),))}, "nonfinite"),
        ({"view": FormationView(detours=((1.0, 300),))}, "view"),
    ],
)
def test_encode_refuses_what_the_wire_cannot_carry(changes: dict, reason: str) -> None:
    base = make_plan()
    fields = {k: getattr(base, k) for k in ("sender", "seq", "t0_s", "dt_s", "state0",
                                             "states", "view")}
    fields.update(changes)
    with pytest.raises(PlanPayloadError) as info:
        encode_plan(Plan(**fields))
    assert info.value.reason == reason
    assert isinstance(info.value, PayloadError) and isinstance(info.value, ValueError)


# --------------------------------------------------------------------------- decode errors


def patched(data: bytes, offset: int, fmt: str, *values: object) -> bytes:
    buf = bytearray(data)
    struct.pack_into(fmt, buf, offset, *values)
    return bytes(buf)


def test_decode_reasons() -> None:
    good = encode_plan(make_plan())
    view_at = 28 + 32 * 9
    assert reason_of(b"") == "short"
    assert reason_of(b"FP") == "short"
    assert reason_of(good[:40]) == "short"
    assert reason_of(b"FP\x01" + bytes(MAX_PAYLOAD_BYTES)) == "oversize"
    assert reason_of(b"XP" + good[2:]) == "magic"
    assert reason_of(patched(good, 2, "<B", 4)) == "version"
    assert reason_of(patched(good, 2, "<B", 0)) == "version"
    assert reason_of(b"FP\x07") == "version"  # a future, shorter version still says version
    assert reason_of(good + b"\x00") == "length"
    assert reason_of(good[:-1]) == "length"
    assert reason_of(patched(good, 25, "<B", 7)) == "length"
    assert reason_of(patched(good, 26, "<H", 2)) == "length"
    assert reason_of(patched(good, 3, "<B", 0)) == "sender"
    assert reason_of(patched(good, 3, "<B", 255)) == "sender"
    assert reason_of(patched(good, 24, "<B", 0)) == "state"
    assert reason_of(patched(good, 24, "<B", 6)) == "state"
    assert reason_of(patched(good, 25, "<B", 61)) == "horizon"
    assert reason_of(patched(good, 8, "<d", float("nan"))) == "nonfinite"
    assert reason_of(patched(good, 16, "<d", float("inf"))) == "nonfinite"
    assert reason_of(patched(good, 16, "<d", 0.0)) == "dt"
    assert reason_of(patched(good, 16, "<d", -1.0)) == "dt"
    assert reason_of(patched(good, 28 + 8, "<d", float("-inf"))) == "nonfinite"
    assert reason_of(patched(good, 28 + 32 * 5, "<d", float("nan"))) == "nonfinite"
    # view: epoch(4) author(1) | members 3: 1 2 3 | sensed 2: (0,0) (1,1) | jammers 2 | ...
    assert reason_of(patched(good, view_at + 4, "<B", 255)) == "view"  # author
    assert reason_of(patched(good, view_at + 6, "<B", 0)) == "view"  # member 0
    assert reason_of(patched(good, view_at + 7, "<B", 1)) == "view"  # duplicate member
    assert reason_of(patched(good, view_at + 7, "<B", 3)) == "view"  # not increasing
    assert reason_of(patched(good, view_at + 10, "<B", 2)) == "view"  # threat kind 2
    assert reason_of(patched(good, view_at + 12, "<BB", 0, 0)) == "view"  # sensed repeated
    assert reason_of(patched(good, view_at + 18, "<BB", 0, 0)) == "view"  # ewr0 jammed twice
    assert reason_of(patched(good, view_at + 17, "<B", 0)) == "view"  # jammer id 0
    assert reason_of(patched(good, view_at + 24, "<B", 1)) == "view"  # uav 1 has two slots
    assert reason_of(patched(good, view_at + 29, "<d", float("nan"))) == "nonfinite"
    # a view count that runs past L, and bytes left after the last field (with L adjusted)
    assert reason_of(patched(good, view_at + 28, "<B", 3)) == "view"
    longer = patched(good + b"\x00", 26, "<H", len(good) + 1 - view_at)
    assert reason_of(longer) == "view"


def test_decode_accepts_bytearray_and_memoryview_and_refuses_other_types() -> None:
    good = encode_plan(make_plan())
    assert decode_plan(bytearray(good)).seq == 41
    assert decode_plan(memoryview(good)).seq == 41
    assert reason_of("FP") == "type"  # type: ignore[arg-type]


# --------------------------------------------------------------------------- fuzz


def decode_or_reason(data: bytes) -> str | None:
    """None if it decoded (and then re-encodes canonically), else the error's reason."""
    try:
        plan = decode_plan(data)
    except PlanPayloadError as exc:
        assert str(exc).startswith("plan payload: ")
        return exc.reason
    assert encode_plan(plan) == data
    return None


def test_fuzz_random_bytes_only_raise_payload_error() -> None:
    rng = np.random.default_rng(2)
    for _ in range(3000):
        size = int(rng.choice([rng.integers(0, 100), rng.integers(0, 5000)]))
        data = rng.integers(0, 256, size=size, dtype=np.uint8).tobytes()
        if rng.random() < 0.5 and size >= 3:
            data = b"FP\x01" + data[3:]  # get past magic and version
        decode_or_reason(data)


def test_fuzz_truncations_all_fail_cleanly() -> None:
    rng = np.random.default_rng(3)
    for _ in range(10):
        data = encode_plan(make_plan(rng))
        for cut in range(len(data)):
            assert decode_or_reason(data[:cut]) is not None


def test_fuzz_bit_flips_never_raise_anything_else() -> None:
    rng = np.random.default_rng(4)
    outcomes: set[str | None] = set()
    for _ in range(3):
        data = encode_plan(make_plan(rng))
        for bit in range(len(data) * 8):
            buf = bytearray(data)
            buf[bit // 8] ^= 1 << (bit % 8)
            outcomes.add(decode_or_reason(bytes(buf)))
    for _ in range(3000):
        buf = bytearray(encode_plan(make_plan(rng)))
        for _ in range(int(rng.integers(1, 8))):
            buf[int(rng.integers(0, len(buf)))] ^= 1 << int(rng.integers(0, 8))
        outcomes.add(decode_or_reason(bytes(buf)))
    # flips land both in float fields (still decodes) and in checked fields
    assert None in outcomes
    assert {"magic", "version", "length", "view"} <= outcomes


def test_gossip_fields_round_trip() -> None:
    """The view's `ready` set and `known` table (relayed states) survive the wire exactly."""
    view = FormationView(
        state=S3, epoch=9, author=4, members=frozenset({1, 2, 4}), ready=frozenset({1, 4}),
        known=((1, 10.0, 8200.5, 3800.25, 152.0, 1.5707963267948966),
               (4, 9.0, -7.0, 1.0e5, 100.0, -3.0)),
    )
    plan = Plan(4, 3, 10.0, 1.0, np.array([1.0, 2.0, 150.0, 0.5]), np.zeros((2, 4)), view)
    out = decode_plan(encode_plan(plan))
    assert out.view.ready == view.ready
    assert out.view.known == view.known
    with pytest.raises(PlanPayloadError):
        bad = FormationView(known=((2, 1.0, math.nan, 0.0, 0.0, 0.0),))
        encode_plan(Plan(4, 3, 10.0, 1.0, np.zeros(4), np.zeros((0, 4)), bad))


# --------------------------------------------------------------------------- version 2


def formation_plan(n_uavs: int, horizon: int = 8) -> Plan:
    """The plan of UAV 1 in an n-UAV formation: every member, slot, ready flag, known state."""
    ids = range(1, n_uavs + 1)
    rng = np.random.default_rng(n_uavs)
    view = FormationView(
        state=S3, epoch=4, author=1, members=frozenset(ids), slots=tuple((i, i - 1) for i in ids),
        ready=frozenset(ids), sensed=frozenset({"ewr0"}), jammers=(("ewr0", 2),),
        known=tuple((i, 120.0 + 0.1 * i, *map(float, rng.normal(0, 8000, 2)), 150.0 + i / 7,
                     0.3 + i / 1000) for i in ids))
    x = np.array([10.0, 20.0, 150.0, 0.3])
    return Plan(1, 5, 121.0, 1.0, x, np.tile(x, (horizon, 1)), view)


def test_a_formation_that_fits_version_1_sends_version_1_exactly() -> None:
    for n in (5, 20, 80):
        data = encode_plan(formation_plan(n))
        assert data[2] == VERSION
        assert decode_plan(data).view.known == formation_plan(n).view.known


def test_a_large_formation_sends_its_gossip_as_float32_in_version_2() -> None:
    first_v2 = next(n for n in range(2, 255)
                    if encode_plan(formation_plan(n))[2] == VERSION_COMPACT)
    assert 80 < first_v2 < 90, first_v2  # where version 1 passes 4096 bytes at N = 8
    plan = formation_plan(100)
    data = encode_plan(plan)
    assert data[2] == VERSION_COMPACT and len(data) <= MAX_PAYLOAD_BYTES
    out = decode_plan(data)
    assert out.view.members == plan.view.members and out.view.slots == plan.view.slots
    assert np.array_equal(out.states, plan.states)  # the plan itself stays float64
    for got, want in zip(out.view.known, plan.view.known, strict=True):
        assert got[:2] == want[:2]  # id and time exact
        assert got[2:] == tuple(float(np.float32(v)) for v in want[2:])  # float32 states
    assert encode_plan(out) == data  # canonical
    largest = max(n for n in range(2, 255)
                  if _fits(formation_plan(n)))
    assert largest >= 120, largest  # with every member, slot and ready flag, N = 8


def _fits(plan: Plan) -> bool:
    try:
        encode_plan(plan)
    except PlanPayloadError:
        return False
    return True


def test_version_2_of_a_plan_that_fits_version_1_is_refused() -> None:
    small = formation_plan(10)
    v1 = encode_plan(small)
    known = small.view.known
    view_v1_len = struct.unpack_from("<H", v1, HEADER_SIZE - 2)[0]
    # the same plan written as version 2 by hand: float32 known states, a shorter view
    head, view = v1[:HEADER_SIZE], v1[HEADER_SIZE + 32 * 9:]
    table = len(known) * 41
    compact = b"".join(struct.pack("<Bdffff", *k) for k in known)
    view2 = view[:-table] + compact
    header2 = bytearray(head)
    header2[2] = VERSION_COMPACT
    struct.pack_into("<H", header2, HEADER_SIZE - 2, view_v1_len - 16 * len(known))
    forged = bytes(header2) + v1[HEADER_SIZE:HEADER_SIZE + 32 * 9] + view2
    assert reason_of(forged) == "view"


def test_a_relayed_state_beyond_float32_is_refused_both_ways() -> None:
    """A receiver relays the states it hears, and its own plan may need version 2: a state it
    could not send must not get in (it would stop the receiver's publishing)."""
    huge = FormationView(known=((2, 1.0, 1.0e300, 0.0, 150.0, 0.0),))
    plan = Plan(4, 3, 10.0, 1.0, np.zeros(4), np.zeros((2, 4)), huge)
    with pytest.raises(PlanPayloadError) as info:
        encode_plan(plan)
    assert info.value.reason == "nonfinite"
    ok = encode_plan(Plan(4, 3, 10.0, 1.0, np.zeros(4), np.zeros((2, 4)),
                          FormationView(known=((2, 1.0, 5.0, 0.0, 150.0, 0.0),))))
    at = ok.index(struct.pack("<d", 5.0))
    forged = ok[:at] + struct.pack("<d", 1.0e300) + ok[at + 8:]
    assert reason_of(forged) == "nonfinite"
