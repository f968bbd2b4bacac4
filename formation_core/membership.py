"""What one agent knows of the others (MODEL.md §7): the gossip table of UAV states, the
position broadcasts heard, the transport's alive set, and the membership derived from them.

The records are small NamedTuples (named fields on a plain tuple): the merge builds one for
each UAV whose news moved on, in every plan heard, every step.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from formation_core.fsm import EVENT_BY_COMMAND
from formation_core.plan import FormationView, Plan
from formation_core.scenario import VehicleInit


class KnownState(NamedTuple):
    """The latest state heard of a UAV, directly or relayed (a row of `FormationView.known`
    without its id)."""

    t_s: float
    north_m: float
    east_m: float
    speed_mps: float
    heading_rad: float

    @property
    def state(self) -> tuple[float, float, float, float]:
        """(north_m, east_m, speed_mps, heading_rad)."""
        return (self.north_m, self.east_m, self.speed_mps, self.heading_rad)


class LoiterCircle(NamedTuple):
    """The failsafe loiter a vehicle's broadcast says it flies."""

    north_m: float  # centre
    east_m: float
    radius_m: float  # signed: negative is counter-clockwise


class Traffic(NamedTuple):
    """A position broadcast heard (ADS-B-like, cooperative or not)."""

    t_s: float
    state: tuple[float, ...]  # north_m, east_m, speed_mps, heading_rad
    loiter: LoiterCircle | None  # None: not in its failsafe loiter


class News(NamedTuple):
    """The newest news of a UAV: its broadcast or its known state."""

    t_s: float
    state: Sequence[float]  # north_m, east_m, speed_mps, heading_rad


class PlacedView(NamedTuple):
    """A sender's newest plan that gave it a place: where its agent last set its sense by."""

    t0_s: float
    view: FormationView


# position broadcasts as the transports hand them over: id -> (t_s, state, loiter centre
# north, east, signed radius, or None)
BroadcastsHeard = Mapping[int, tuple[float, Sequence[float], Sequence[float] | None]]


def present_ids(t_s: float, known: Mapping[int, KnownState],
                plans: Mapping[int, Plan], timeout_s: float,
                advanced: Mapping[int, float] | None = None) -> set[int]:
    """The UAVs an agent counts as present at simulated time `t_s`.

    Present: news of it (its own plan, or relayed in another's `known` table) at most
    `timeout_s` old here; or vouched for by a plan at most `timeout_s` old whose sender had
    news of it at most `timeout_s` old at its own t0_s. The vouch is judged by the relayed
    entry's own time stamp, never by another vouch, so a UAV that falls silent is gone
    everywhere at most 2 x timeout_s later (the sender's next plan withdraws it after one
    timeout). It keeps a far UAV, heard only through neighbours, from flapping under loss:
    a leave then needs a neighbour's plans lost for a whole timeout, not one of two hops.

    Or its relayed news advanced here at most `timeout_s` ago (`advanced`: local time of the
    last relay that brought a newer time stamp already older than `timeout_s`). News ages
    about one step a hop, so across a long formation (a 100-UAV wedge: 15 hops) the time
    stamps alone are older than any timeout while the UAV is well; that they still advance
    is what says it is (gossip-style failure detection). A UAV that falls silent h hops away
    is gone about h steps + `timeout_s` after it did. Only news too old for the rules above
    counts this way, so a formation whose news is never that old is judged exactly as by
    them.
    """
    eps = 1e-9
    out = {i for i, k in known.items() if t_s - k.t_s <= timeout_s + eps}
    for p in plans.values():
        if t_s - p.t0_s <= timeout_s + eps:
            out.update(e[0] for e in p.view.known if p.t0_s - e[1] <= timeout_s + eps)
    if advanced:
        out.update(i for i, t_adv in advanced.items() if t_s - t_adv <= timeout_s + eps)
    return out


class Membership:
    """One agent's news of the others and who it counts as a member."""

    def __init__(self, uav_id: int) -> None:
        self.id = uav_id
        self.known: dict[int, KnownState] = {}
        self.advanced: dict[int, float] = {}  # when relayed news of a UAV last moved on
        self.removed: set[int] = set()  # told to leave (and not to join again)
        self.traffic: dict[int, Traffic] = {}
        # each sender's newest plan that gave it a place (`PlacedView`)
        self.placed: dict[int, PlacedView] = {}
        self.alive_ids: frozenset[int] | None = None  # the transport's alive set, if any

    def hear_traffic(self, traffic: BroadcastsHeard | None) -> None:
        """Keep the newest broadcast of each other vehicle."""
        for uid, (tb, xb, loiter) in (traffic or {}).items():
            if uid != self.id and (uid not in self.traffic or tb > self.traffic[uid].t_s):
                self.traffic[uid] = Traffic(float(tb), tuple(map(float, xb)),
                                            None if loiter is None
                                            else LoiterCircle(*map(float, loiter)))

    def assume_layout(self, t_s: float, vehicles: Sequence[VehicleInit]) -> None:
        """The mission's initial layout is known in advance: a prior for the first steps,
        until the other agents are heard (they leave after plan_timeout_s if never)."""
        for v in vehicles:
            if v.id != self.id:
                self.known.setdefault(v.id, KnownState(float(t_s), v.north_m, v.east_m,
                                                       v.speed_mps,
                                                       math.radians(v.heading_deg)))

    def merge(self, t_s: float, own: NDArray[np.float64], plans: Mapping[int, Plan],
              timeout_s: float) -> None:
        """Own state, then each plan's sender and gossip table, latest time stamp wins."""
        self.known[self.id] = KnownState(t_s, *map(float, own))
        for p in plans.values():
            # only a view that gives it a place: without one its agent sets nothing, and its
            # vehicle keeps the sense it was given last
            if p.view.slot_of(p.sender) is not None and (
                    p.sender not in self.placed or p.t0_s > self.placed[p.sender].t0_s):
                self.placed[p.sender] = PlacedView(p.t0_s, p.view)
            entries = [(p.sender, p.t0_s, *map(float, p.state0)), *list(p.view.known)]
            for uid, tk, n, e, v, chi in entries:
                if uid == self.id:
                    continue
                if uid not in self.known or tk > self.known[uid].t_s:
                    self.known[uid] = KnownState(tk, n, e, v, chi)
                    if uid != p.sender and t_s - tk > timeout_s + 1e-9:
                        # relayed news moved on, too old to count by its time stamp: many
                        # hops away (`present_ids`); nearer news counts by its stamp alone
                        self.advanced[uid] = t_s

    def command_events(self, commands: Iterable[str | tuple[str, int]]) -> set[int]:
        """The FSM events of formation commands; a leave or join of one UAV is kept here
        (`removed`) instead."""
        events: set[int] = set()
        for c in commands:
            name, uid = (c, None) if isinstance(c, str) else c
            if name not in EVENT_BY_COMMAND:
                raise ValueError(f"unknown formation command {name!r}")
            if name == "leave" and uid is not None:
                self.removed.add(uid)
            elif name == "join" and uid is not None:
                self.removed.discard(uid)
            else:
                events.add(EVENT_BY_COMMAND[name])
        return events

    def members(self, t_s: float, plans: Mapping[int, Plan], timeout_s: float,
                alive: Iterable[int] | None) -> frozenset[int]:
        """The formation's members as this agent sees them: present, alive as far as the
        transport says, not told to leave; only itself once told to."""
        heard = present_ids(t_s, self.known, plans, timeout_s, self.advanced)
        if alive is not None:
            heard &= set(alive) | {self.id}
        members = frozenset((heard | {self.id}) - (self.removed - {self.id}))
        if self.id in self.removed:
            members = frozenset({self.id})
        return members

    def known_table(self) -> tuple[tuple[int, float, float, float, float, float], ...]:
        """The gossip table to publish (`FormationView.known`)."""
        return tuple(sorted((i, *k) for i, k in self.known.items()))

    def positions(self, t_s: float, ids: Iterable[int]) -> dict[int, NDArray[np.float64]]:
        """Latest known (north, east) of the given UAVs, extrapolated to t_s."""
        out = {}
        for i in ids:
            if i in self.known:
                k = self.known[i]
                dt = t_s - k.t_s
                out[i] = np.array([k.north_m + k.speed_mps * math.cos(k.heading_rad) * dt,
                                   k.east_m + k.speed_mps * math.sin(k.heading_rad) * dt])
        return out

    def alive(self, uid: int) -> bool:
        """Its agent is alive as far as the transport tells (no alive set: assumed)."""
        return self.alive_ids is None or uid in self.alive_ids

    def newest(self, uid: int) -> News | None:
        """The newest news of `uid`: its broadcast, or its known state."""
        kn, tr = self.known.get(uid), self.traffic.get(uid)
        if tr is not None and (kn is None or tr.t_s >= kn.t_s):
            return News(tr.t_s, tr.state)
        return None if kn is None else News(kn.t_s, kn.state)

    def news_t(self, uid: int) -> float:
        """When this agent last had news of `uid`: its plans or relays, or its broadcast."""
        return max(self.known[uid].t_s if uid in self.known else -math.inf,
                   self.traffic[uid].t_s if uid in self.traffic else -math.inf)

    def heard_within(self, uid: int, t_s: float, timeout_s: float) -> bool:
        """Its plans or relays are at most `timeout_s` old at `t_s`."""
        return uid in self.known and t_s - self.known[uid].t_s <= timeout_s + 1e-9
