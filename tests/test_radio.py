"""Radio model at the receiver: each drop reason, latency, blackouts, determinism, flags."""

from __future__ import annotations

import math

import pytest

from formation_core.errors import ConfigError
from formation_core.radio import RadioModel, blackout_applies, merge_network
from formation_core.scenario import Blackout, NetworkConfig
from wire.flags import parse_blackout

HERE = (0.0, 0.0)


def test_admit_returns_delivery_time_with_latency() -> None:
    radio = RadioModel(d_com_m=2000.0, latency_s=0.25)
    assert radio.admit(10.0, 2, 1, (100.0, 100.0), HERE) == pytest.approx(10.25)
    assert RadioModel().admit(3.0, 2, 1, (1e9, 1e9), HERE) == 3.0  # no range limit
    assert radio.counters == {"admitted": 1, "blackout": 0, "range": 0, "loss": 0}


def test_range_uses_both_positions_and_is_inclusive() -> None:
    radio = RadioModel(d_com_m=2000.0)
    assert radio.admit(0.0, 2, 1, (1200.0, 1600.0), HERE) == 0.0  # exactly 2000 m
    assert radio.admit(0.0, 2, 1, (1200.0, 1600.1), HERE) is None
    assert radio.admit(0.0, 2, 1, (5000.0, 0.0), (3500.0, 0.0)) == 0.0
    assert radio.admit(0.0, 2, 1, (math.nan, 0.0), HERE) is None  # unknown = out of range
    assert radio.admit(0.0, 2, 1, (), HERE) is None
    assert radio.counters["range"] == 3 and radio.counters["admitted"] == 2


def test_loss_rate_matches_probability_and_extremes() -> None:
    radio = RadioModel(loss=0.3, seed=5)
    kept = sum(radio.admit(0.0, 2, 1, HERE, HERE) is not None for _ in range(20000))
    assert abs(1 - kept / 20000 - 0.3) < 0.02
    assert radio.counters["loss"] == 20000 - kept
    always = RadioModel(loss=1.0)
    assert all(always.admit(0.0, 2, 1, HERE, HERE) is None for _ in range(100))
    never = RadioModel(loss=0.0)
    assert all(never.admit(0.0, 2, 1, HERE, HERE) == 0.0 for _ in range(100))


def test_loss_is_deterministic_by_seed_and_independent_of_other_reasons() -> None:
    def outcomes(seed: int, far_every: int) -> list[bool | None]:
        radio = RadioModel(d_com_m=100.0, loss=0.5, seed=seed)
        out: list[bool | None] = []
        for k in range(200):
            far = far_every and k % far_every == 0
            got = radio.admit(float(k), 2, 1, (1e4, 0.0) if far else HERE, HERE)
            out.append(None if far else got is not None)
        return out

    assert outcomes(7, 0) == outcomes(7, 0)
    assert outcomes(7, 0) != outcomes(8, 0)
    # range drops still draw: the loss outcome of message k does not depend on others
    with_range = outcomes(7, 3)
    for k, (a, b) in enumerate(zip(outcomes(7, 0), with_range, strict=True)):
        assert b is None if k % 3 == 0 else a == b


@pytest.mark.parametrize(
    ("blackout", "cut", "kept"),
    [
        (Blackout(10, 20), [(2, 1), (1, 2), (3, 4)], []),
        (Blackout(10, 20, id=3), [(3, 1), (1, 3), (3, 4)], [(2, 1), (1, 2)]),
        (Blackout(10, 20, id=3, peer=1), [(3, 1), (1, 3)], [(3, 4), (4, 3), (2, 1)]),
    ],
)
def test_blackout_variants(blackout: Blackout, cut: list, kept: list) -> None:
    radio = RadioModel(blackouts=(blackout,))
    for a, b in cut:
        assert radio.admit(15.0, a, b, HERE, HERE) is None
        assert radio.admit(9.99, a, b, HERE, HERE) == 9.99  # before
        assert radio.admit(10.0, a, b, HERE, HERE) is None  # start inclusive
        assert radio.admit(20.0, a, b, HERE, HERE) == 20.0  # end exclusive
    for a, b in kept:
        assert radio.admit(15.0, a, b, HERE, HERE) == 15.0
    assert radio.counters["blackout"] == 2 * len(cut)


def test_blackout_wins_over_range_and_loss() -> None:
    radio = RadioModel(d_com_m=1.0, loss=1.0, blackouts=(Blackout(0, 1),))
    assert radio.admit(0.5, 2, 1, (1e6, 0.0), HERE) is None
    assert radio.admit(1.5, 2, 1, (1e6, 0.0), HERE) is None
    assert radio.admit(1.5, 2, 1, HERE, HERE) is None
    assert radio.counters == {"admitted": 0, "blackout": 1, "range": 1, "loss": 1}
    assert radio.decide(1.5, 2, 1, HERE, HERE) == (None, "loss")


def test_blackout_applies_function() -> None:
    assert blackout_applies(Blackout(0, 5, id=2), 1.0, 2, 9)
    assert not blackout_applies(Blackout(0, 5, id=2), 5.0, 2, 9)
    assert not blackout_applies(Blackout(0, 5, id=2, peer=3), 1.0, 2, 9)


def test_from_network_and_validation() -> None:
    net = NetworkConfig(latency_ms=150.0, loss=0.1, blackouts=(Blackout(1, 2, id=1),))
    radio = RadioModel.from_network(net, d_com_m=2000.0, seed=0)
    assert (radio.latency_s, radio.loss, radio.d_com_m) == (0.15, 0.1, 2000.0)
    assert radio.blackouts == net.blackouts
    for kwargs in ({"d_com_m": 0.0}, {"d_com_m": math.nan}, {"latency_s": -1.0},
                   {"latency_s": math.inf}, {"loss": 1.5}, {"loss": -0.1},
                   {"blackouts": (Blackout(5, 5),)}, {"blackouts": (Blackout(1, 2, peer=3),)}):
        with pytest.raises(ConfigError):
            RadioModel(**kwargs)


# --------------------------------------------------------------------------- flags


def test_parse_blackout_forms() -> None:
    assert parse_blackout("3:10:20") == Blackout(10.0, 20.0, id=3)
    assert parse_blackout("3:10.5:20:4") == Blackout(10.5, 20.0, id=3, peer=4)
    assert parse_blackout("*:0:1") == Blackout(0.0, 1.0)
    assert parse_blackout("all:0:1") == Blackout(0.0, 1.0)


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("3:10", "expected ID:START:END[:PEER]"),
        ("3:1:2:4:5", "expected ID:START:END[:PEER]"),
        ("x:1:2", "ID must be a vehicle id"),
        ("0:1:2", "ID must be a vehicle id 1..254 (got 0)"),
        ("255:1:2", "ID must be a vehicle id"),
        ("3:a:2", "START must be a time"),
        ("3:-1:2", "START must be a finite time"),
        ("3:1:inf", "END must be a finite time"),
        ("3:2:1", "END must be > START (1 <= 2)"),
        ("3:1:1", "END must be > START"),
        ("3:1:2:3", "PEER must differ from ID"),
        ("*:1:2:3", "PEER needs a vehicle ID"),
        ("3:1:2:p", "PEER must be a vehicle id"),
    ],
)
def test_parse_blackout_errors_name_the_flag(text: str, says: str) -> None:
    with pytest.raises(ValueError) as info:
        parse_blackout(text)
    msg = str(info.value)
    assert msg.startswith(f"--blackout {text!r}: ") and says in msg and "\n" not in msg


def test_merge_network_flags_over_scenario() -> None:
    net = NetworkConfig(latency_ms=100.0, loss=0.2, blackouts=(Blackout(1, 2, id=1),))
    assert merge_network(net) == net
    merged = merge_network(net, latency_ms=0.0, loss=0.05, blackouts=[Blackout(5, 6, id=2)])
    assert merged.latency_ms == 0.0 and merged.loss == 0.05
    assert merged.blackouts == (Blackout(1, 2, id=1), Blackout(5, 6, id=2))
    with pytest.raises(ValueError, match="--loss"):
        merge_network(net, loss=2.0)
    with pytest.raises(ValueError, match="--latency-ms"):
        merge_network(net, latency_ms=-5.0)
    with pytest.raises(ValueError, match="PEER 9 is not a vehicle"):
        merge_network(net, blackouts=[Blackout(5, 6, id=2, peer=9)], known_ids=(1, 2, 3))
