"""The radio model at the receiver (docs/SITL.md "The zenoh mesh"): range, latency, loss,
blackouts. Pure: simulated time is passed in, loss draws are seeded hashes
(:func:`link_uniform`). Also :func:`merge_network`, the one range check of the
``--latency-ms``, ``--loss`` and ``--blackout`` flags that every command merges over a
scenario's ``[network]`` table (their text is parsed by `wire.flags`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import replace

from formation_core.errors import ConfigError
from formation_core.scenario import Blackout, NetworkConfig

__all__ = [
    "DROP_REASONS",
    "RadioModel",
    "blackout_applies",
    "link_uniform",
    "merge_network",
]

DROP_REASONS = ("blackout", "range", "loss")


_MASK64 = (1 << 64) - 1


def _mix64(x: int) -> int:
    """SplitMix64's finaliser: a fixed, portable 64-bit mixing function."""
    x = (x + 0x9E3779B97F4A7C15) & _MASK64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK64
    return x ^ (x >> 31)


def link_uniform(seed: int, sender_id: int, receiver_id: int, seq: int, stream: int = 0
                 ) -> float:
    """A uniform number in [0, 1) fixed by (seed, sender, receiver, seq): the loss draw of one
    message on one link, the same on every host and in every arrival order. `stream` keeps
    the draws of other kinds of message (1: position broadcasts) apart from the plans'."""
    h = _mix64(seed & _MASK64)
    parts = (sender_id, receiver_id, seq) if not stream else (stream, sender_id, receiver_id, seq)
    for part in parts:
        h = _mix64(h ^ (part & _MASK64))
    return (h >> 11) * 2.0**-53


def blackout_applies(blackout: Blackout, t_s: float, a: int, b: int) -> bool:
    """Whether ``blackout`` cuts the link a <-> b at simulated time t_s.

    Active on ``start_s <= t_s < end_s``. No id: every link. id only: every link to or from
    that vehicle. id and peer: only the link id <-> peer (both directions).
    """
    if not blackout.start_s <= t_s < blackout.end_s:
        return False
    if blackout.id is None:
        return True
    if blackout.peer is None:
        return blackout.id in (a, b)
    return {a, b} == {blackout.id, blackout.peer}


def _check_blackout(bo: Blackout) -> None:
    if not (math.isfinite(bo.start_s) and math.isfinite(bo.end_s)) or bo.end_s <= bo.start_s:
        raise ConfigError(f"blackout: end_s must be > start_s (got {bo.start_s:g}..{bo.end_s:g})")
    if bo.peer is not None and bo.id is None:
        raise ConfigError("blackout: peer needs id (a link is id <-> peer)")


class RadioModel:
    """Decides, at the receiver, whether and when a message from a sender is delivered.

    ``admit`` checks, in this order: a blackout active at t_s on the link (reason
    ``blackout``), the distance between the two vehicles' own positions against d_com_m
    (``range``; distance exactly d_com_m passes; a non-finite position counts as out of
    range), then loss (``loss``, probability ``loss``). The loss draw is a function of
    (``seed``, sender, receiver, ``seq``) alone (:func:`link_uniform`): the plan's sequence
    number makes it one draw per link and step, the same whatever order plans arrive in and
    whichever process draws it, so a lockstep run and `sim` lose the same plans. Without a
    ``seq`` the model's own call count stands in. Delivery time is ``t_s + latency_s``.

    ``counters`` holds ``admitted`` and one count per drop reason.
    """

    def __init__(
        self,
        d_com_m: float = math.inf,
        latency_s: float = 0.0,
        loss: float = 0.0,
        blackouts: tuple[Blackout, ...] = (),
        seed: int = 0,
    ) -> None:
        if not d_com_m > 0:
            raise ConfigError(f"radio: d_com_m must be > 0 (got {d_com_m:g})")
        if not (math.isfinite(latency_s) and latency_s >= 0):
            raise ConfigError(f"radio: latency_s must be finite and >= 0 (got {latency_s:g})")
        if not 0.0 <= loss <= 1.0:
            raise ConfigError(f"radio: loss must be in [0, 1] (got {loss:g})")
        for bo in blackouts:
            _check_blackout(bo)
        self.d_com_m = float(d_com_m)
        self.latency_s = float(latency_s)
        self.loss = float(loss)
        self.blackouts = tuple(blackouts)
        self.seed = int(seed)
        self._calls = 0
        self.counters: dict[str, int] = {"admitted": 0, **dict.fromkeys(DROP_REASONS, 0)}

    @classmethod
    def from_network(
        cls, network: NetworkConfig, d_com_m: float, seed: int = 0
    ) -> RadioModel:
        """The model of a scenario's ``[network]`` table (latency in ms) and d_com_m."""
        return cls(
            d_com_m=d_com_m,
            latency_s=network.latency_ms / 1000.0,
            loss=network.loss,
            blackouts=network.blackouts,
            seed=seed,
        )

    def link_blacked_out(self, t_s: float, a: int, b: int) -> bool:
        return any(blackout_applies(bo, t_s, a, b) for bo in self.blackouts)

    def _drop_reason(
        self,
        t_s: float,
        sender_id: int,
        receiver_id: int,
        sender_pos_ne: Sequence[float],
        receiver_pos_ne: Sequence[float],
        seq: int | None,
        stream: int = 0,
    ) -> str | None:
        if seq is None:
            seq = self._calls
        self._calls += 1
        u = link_uniform(self.seed, sender_id, receiver_id, seq, stream)
        if self.link_blacked_out(t_s, sender_id, receiver_id):
            return "blackout"
        try:
            distance = math.hypot(
                float(sender_pos_ne[0]) - float(receiver_pos_ne[0]),
                float(sender_pos_ne[1]) - float(receiver_pos_ne[1]),
            )
        except (TypeError, ValueError, IndexError):
            distance = math.nan
        if not math.isfinite(distance) or distance > self.d_com_m:
            return "range"
        if u < self.loss:
            return "loss"
        return None

    def decide(
        self,
        t_s: float,
        sender_id: int,
        receiver_id: int,
        sender_pos_ne: Sequence[float],
        receiver_pos_ne: Sequence[float],
        seq: int | None = None,
        stream: int = 0,
    ) -> tuple[float | None, str]:
        """(delivery time or None, outcome) where outcome is "admitted" or a drop reason."""
        reason = self._drop_reason(t_s, sender_id, receiver_id, sender_pos_ne, receiver_pos_ne,
                                   seq, stream)
        if reason is not None:
            self.counters[reason] += 1
            return None, reason
        self.counters["admitted"] += 1
        return t_s + self.latency_s, "admitted"

    def admit(
        self,
        t_s: float,
        sender_id: int,
        receiver_id: int,
        sender_pos_ne: Sequence[float],
        receiver_pos_ne: Sequence[float],
        seq: int | None = None,
    ) -> float | None:
        """Delivery time (t_s + latency_s) of a message arriving at t_s, or None if dropped."""
        return self.decide(t_s, sender_id, receiver_id, sender_pos_ne, receiver_pos_ne, seq)[0]


def merge_network(
    network: NetworkConfig,
    *,
    latency_ms: float | None = None,
    loss: float | None = None,
    blackouts: Iterable[Blackout] = (),
    known_ids: Iterable[int] | None = None,
) -> NetworkConfig:
    """The scenario's [network] with the flags merged over it.

    A given latency_ms or loss replaces the scenario's; blackouts from flags are added to the
    scenario's. With ``known_ids``, a blackout naming another vehicle is a ValueError.
    """
    if latency_ms is not None and not (math.isfinite(latency_ms) and 0 <= latency_ms <= 60000):
        raise ValueError(f"--latency-ms: must be in [0, 60000] (got {latency_ms:g})")
    if loss is not None and not 0.0 <= loss <= 1.0:
        raise ValueError(f"--loss: must be in [0, 1] (got {loss:g})")
    extra = tuple(blackouts)
    if known_ids is not None:
        ids = set(known_ids)
        for bo in extra:
            for what, vid in (("ID", bo.id), ("PEER", bo.peer)):
                if vid is not None and vid not in ids:
                    raise ValueError(f"--blackout: {what} {vid} is not a vehicle of the scenario")
    return replace(
        network,
        latency_ms=network.latency_ms if latency_ms is None else float(latency_ms),
        loss=network.loss if loss is None else float(loss),
        blackouts=network.blackouts + extra,
    )
