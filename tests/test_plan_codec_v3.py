"""Plan payload version 3 (the gossip table of 250 UAVs): sizes, resolution, canonical form,
refusals, and that fleets which fit versions 1 and 2 send the bytes they sent before."""

from __future__ import annotations

import hashlib
import math
import struct
from pathlib import Path

import numpy as np
import pytest
from test_payload import decode_or_reason, formation_plan, make_plan, reason_of

from formation_core.errors import ScenarioError
from formation_core.limits import (
    PLAN_MAX_BYTES,
    PLAN_RADAR_BYTES,
    PLAN_V3_FIXED_BYTES,
    PLAN_V3_STEP_BYTES,
    PLAN_V3_UAV_BYTES,
)
from formation_core.plan import S3, FormationView, Plan
from formation_core.scenario import parse_scenario
from wire.plan_codec import (
    HEADER_SIZE,
    HEADING_QUANTUM_RAD,
    MAX_PAYLOAD_BYTES,
    POSITION_QUANTUM_M,
    SPEED_QUANTUM_MPS,
    VERSION,
    VERSION_COMPACT,
    VERSION_GOSSIP,
    PlanPayloadError,
    _encode_view_v3,
    _states_v3,
    decode_plan,
    encode_plan,
)

ROOT = Path(__file__).resolve().parents[1]

# sha256 (first 16 hex) of what the encoder before version 3 sent for these plans
# (git dfa4d64, wire/plan_codec.py): versions 1 and 2 must not change by a byte
GOLDEN = {
    1: (VERSION, 378, "d714d8dcd947bae2"),
    20: (VERSION, 1233, "a7d5b579d2b6f2a9"),
    83: (VERSION, 4068, "4403dfdd0275678d"),
    84: (VERSION_COMPACT, 2769, "e83d2fbef8c41f23"),
    100: (VERSION_COMPACT, 3233, "45bac3559828e007"),
    129: (VERSION_COMPACT, 4074, "70a78d5ab522d125"),
}


@pytest.mark.parametrize("n_uavs", sorted(GOLDEN))
def test_fleets_that_fit_version_1_or_2_send_the_same_bytes_as_before(n_uavs: int) -> None:
    data = encode_plan(formation_plan(n_uavs))
    assert (data[2], len(data), hashlib.sha256(data).hexdigest()[:16]) == GOLDEN[n_uavs]


def worst_case_bytes(n_uavs: int, horizon: int, radars: int) -> int:
    return (PLAN_V3_FIXED_BYTES + PLAN_V3_STEP_BYTES * horizon + PLAN_V3_UAV_BYTES * n_uavs
            + PLAN_RADAR_BYTES * radars)


@pytest.mark.parametrize("n_uavs", [130, 200, 250, 254])
def test_large_fleets_round_trip_in_version_3_within_4096_bytes(n_uavs: int) -> None:
    plan = formation_plan(n_uavs)
    data = encode_plan(plan)
    assert data[2] == VERSION_GOSSIP
    # every member, slot, ready flag and known state; one radar sensed and jammed
    assert len(data) == worst_case_bytes(n_uavs, 8, radars=1) <= MAX_PAYLOAD_BYTES
    out = decode_plan(data)
    assert encode_plan(out) == data  # canonical
    assert decode_plan(encode_plan(out)).view == out.view  # relaying it again changes nothing
    v = plan.view
    assert (out.sender, out.seq, out.t0_s, out.dt_s) == (plan.sender, plan.seq, plan.t0_s,
                                                          plan.dt_s)
    assert out.state0.tobytes() == plan.state0.tobytes()  # its own state stays float64
    assert np.array_equal(out.states, plan.states.astype(np.float32))
    assert (out.view.members, out.view.slots, out.view.ready, out.view.sensed,
            out.view.jammers, out.view.epoch, out.view.author) == (
        v.members, v.slots, v.ready, v.sensed, v.jammers, v.epoch, v.author)
    ref_n, ref_e = plan.state0[:2]
    for got, want in zip(out.view.known, v.known, strict=True):
        assert got[0] == want[0]
        assert got[1] == round(want[1] / plan.dt_s) * plan.dt_s  # the step it was heard at
        assert abs(got[2] - want[2]) <= POSITION_QUANTUM_M / 2 + 1e-9
        assert abs(got[3] - want[3]) <= POSITION_QUANTUM_M / 2 + 1e-9
        assert abs(got[4] - want[4]) <= SPEED_QUANTUM_MPS / 2
        assert abs(math.remainder(got[5] - want[5], math.tau)) <= HEADING_QUANTUM_RAD / 2 + 1e-12
    assert ref_n == 10.0 and ref_e == 20.0


def test_version_3_starts_where_version_2_stops() -> None:
    assert encode_plan(formation_plan(129))[2] == VERSION_COMPACT
    assert encode_plan(formation_plan(130))[2] == VERSION_GOSSIP


def test_known_times_on_the_step_grid_are_exact() -> None:
    """Membership compares the relayed time stamps: on the step grid they survive bit for bit,
    and the same news relayed by different senders decodes to the same time."""
    plan = formation_plan(200)
    dt = 0.1
    t_k = [k * dt for k in range(1000, 1200)]
    acc = 0.0
    for _ in range(1100):  # an agent's accumulated step time
        acc += dt
    known = tuple((i, t_k[i - 1], 1.0, 2.0, 150.0, 0.1) for i in range(1, 201))
    for t0, north in ((120.0, 10.0), (125.3, -7000.0)):
        p = Plan(1, 5, t0, dt, np.array([north, 20.0, 150.0, 0.3]), plan.states,
                 FormationView(state=S3, members=plan.view.members, slots=plan.view.slots,
                               ready=plan.view.ready, known=known))
        out = decode_plan(encode_plan(p))
        assert [k[1] for k in out.view.known] == t_k
    p = Plan(1, 5, 120.0, dt, plan.state0, plan.states,
             FormationView(members=plan.view.members, slots=plan.view.slots,
                           ready=plan.view.ready, known=((1, acc, 0, 0, 150.0, 0.0),
                                                         *known[1:])))
    assert decode_plan(encode_plan(p)).view.known[0][1] == 1100 * dt


def test_values_beyond_the_ranges_saturate_and_stay_canonical() -> None:
    base = formation_plan(200)
    odd = ((1, -50.0, 10.0 + 1.0e6, 20.0 - 1.0e6, -3.0, 7.0 * math.pi),
           (2, 1.0e30, 10.0, 20.0, 1.0e4, -1.0e6))
    view = FormationView(members=base.view.members, slots=base.view.slots,
                         ready=base.view.ready, known=odd + base.view.known[2:])
    data = encode_plan(Plan(1, 5, 121.0, 1.0, base.state0, base.states, view))
    a, b = decode_plan(data).view.known[:2]
    top = (2**23 - 1) * POSITION_QUANTUM_M
    assert a[1:] == (0.0, 10.0 + top, 20.0 - 2**23 * POSITION_QUANTUM_M, 0.0, -math.pi)
    assert b[1] == (2**24 - 1) * 1.0 and b[4] == 65535 * SPEED_QUANTUM_MPS
    assert abs(math.remainder(b[5] + 1.0e6, math.tau)) <= HEADING_QUANTUM_RAD
    assert encode_plan(decode_plan(data)) == data


def test_slots_are_carried_in_id_order() -> None:
    base = formation_plan(200)
    shuffled = tuple(reversed(base.view.slots))
    plan = Plan(1, 5, 121.0, 1.0, base.state0, base.states,
                FormationView(members=base.view.members, slots=shuffled, known=base.view.known))
    assert decode_plan(encode_plan(plan)).view.slots == base.view.slots
    with pytest.raises(PlanPayloadError) as info:  # still checked: one slot a UAV
        encode_plan(Plan(1, 5, 121.0, 1.0, base.state0, base.states,
                         FormationView(slots=(*base.view.slots, (1, 7)),
                                       known=base.view.known)))
    assert info.value.reason == "view"


def test_version_3_refuses_what_it_cannot_carry_on_encode() -> None:
    base = formation_plan(200)
    far = np.array([2.0**32, 0.0, 150.0, 0.0])
    with pytest.raises(PlanPayloadError) as info:
        encode_plan(Plan(1, 5, 121.0, 1.0, far, base.states, base.view))
    assert info.value.reason == "nonfinite"
    huge = base.states.copy()
    huge[3, 1] = 1.0e39  # a float64, beyond float32
    with pytest.raises(PlanPayloadError) as info:
        encode_plan(Plan(1, 5, 121.0, 1.0, base.state0, huge, base.view))
    assert info.value.reason == "nonfinite"
    late = FormationView(members=base.view.members, slots=base.view.slots,
                         ready=base.view.ready,
                         known=((1, 1.79e308, 0.0, 0.0, 0.0, 0.0), *base.view.known[1:]))
    with pytest.raises(PlanPayloadError) as info:  # K = 3 steps of 0.7e308 s overflows
        encode_plan(Plan(1, 5, 121.0, 0.7e308, base.state0, base.states, late))
    assert info.value.reason == "nonfinite"


# --------------------------------------------------------------------------- decode refusals

V3_VIEW_AT = HEADER_SIZE + 32 + 16 * 8
MEMBERS_AT = V3_VIEW_AT + 5


def good_v3() -> bytes:
    return encode_plan(formation_plan(200))


def patched(data: bytes, offset: int, fmt: str, *values: object) -> bytes:
    buf = bytearray(data)
    struct.pack_into(fmt, buf, offset, *values)
    return bytes(buf)


def test_version_3_of_a_plan_that_fits_version_2_is_refused() -> None:
    plan = formation_plan(100)  # version 2
    ref = (float(plan.state0[0]), float(plan.state0[1]))
    view = _encode_view_v3(plan.view, ref, plan.dt_s)
    forged = b"".join((struct.pack("<2sBBIddBBH", b"FP", VERSION_GOSSIP, 1, 5, plan.t0_s,
                                   plan.dt_s, S3, 8, len(view)),
                       plan.state0.tobytes(), _states_v3(plan.states, plan.state0), view))
    assert reason_of(forged) == "view"
    with pytest.raises(PlanPayloadError, match="fits version 2"):
        decode_plan(forged)


def test_version_3_decode_reasons() -> None:
    data = good_v3()
    assert decode_or_reason(data) is None
    assert reason_of(data[:-1]) == "length"
    assert reason_of(data + b"\x00") == "length"
    # bit 254 (id 255) of the members bitmap
    assert reason_of(patched(data, MEMBERS_AT + 31, "<B", 0x40)) == "view"
    # a view one known entry short, L adjusted: the known rows do not match the bitmap
    short = patched(data[:-13], HEADER_SIZE - 2, "<H", len(data) - 13 - V3_VIEW_AT)
    assert reason_of(short) == "view"
    # an infinite predicted state (float32)
    assert reason_of(patched(data, HEADER_SIZE + 32 + 4, "<f", math.inf)) == "nonfinite"
    # the sender's own position too far out to be the reference of the known positions
    assert reason_of(patched(data, HEADER_SIZE, "<d", 2.0**33)) == "nonfinite"
    # a time step index whose K dt_s overflows
    assert reason_of(patched(data, 16, "<d", 1.0e307)) == "nonfinite"
    assert reason_of(patched(data, 16, "<d", 0.0)) == "dt"


def test_fuzz_version_3_bit_flips_and_truncations_fail_cleanly() -> None:
    rng = np.random.default_rng(5)
    outcomes: set[str | None] = set()
    data = good_v3()
    for cut in range(0, len(data), 7):
        assert decode_or_reason(data[:cut]) is not None
    for _ in range(1500):
        buf = bytearray(data)
        for _ in range(int(rng.integers(1, 4))):
            buf[int(rng.integers(0, len(buf)))] ^= 1 << int(rng.integers(0, 8))
        outcomes.add(decode_or_reason(bytes(buf)))  # decodes re-encode to the same bytes
    assert None in outcomes and "view" in outcomes


def test_random_small_plans_never_use_version_3() -> None:
    rng = np.random.default_rng(6)
    for _ in range(300):
        assert encode_plan(make_plan(rng))[2] in (VERSION, VERSION_COMPACT)


# --------------------------------------------------------------------------- scenario


def grid_scenario(count: int, horizon: int) -> str:
    text = (ROOT / "scenarios" / "grid100.toml").read_text()
    text = text.replace("count = 100", f"count = {count}")
    return text + f"\n[dmpc]\nhorizon = {horizon}\n"


def test_the_scenario_refuses_a_horizon_whose_plan_cannot_fit() -> None:
    import tomllib

    # grid100's sky: one radar, one no-fly zone; at 250 UAVs N <= (4096 - 196 - 3500 - 14)/16
    most = (PLAN_MAX_BYTES - PLAN_V3_FIXED_BYTES - PLAN_V3_UAV_BYTES * 250 - 5 - 9) // 16
    assert most == 24
    sc = parse_scenario(tomllib.loads(grid_scenario(250, most)), "g250")
    assert sc.dmpc.horizon == most and len(sc.vehicles) == 250
    with pytest.raises(ScenarioError) as info:
        parse_scenario(tomllib.loads(grid_scenario(250, most + 1)), "g250")
    assert str(info.value) == ("g250: dmpc.horizon: must be <= 24 for a plan of 250 UAVs to "
                               "fit 4096 bytes (got 25)")
    parse_scenario(tomllib.loads(grid_scenario(100, 60)), "g100")  # fits at 100 UAVs
