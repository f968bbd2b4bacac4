"""formation_core.membership.present_ids: who an agent counts as present (I5/I6), hand-built
cases; and the agent's own checks of unplaced members and neighbour tracks."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from formation_core.agent import FormationAgent
from formation_core.membership import KnownState, Traffic, present_ids
from formation_core.plan import I5, S1, S2, S3, S5, FormationView, Plan
from formation_core.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]

T = 5.0  # plan_timeout_s


def entry(uid: int, t_s: float) -> tuple[int, float, float, float, float, float]:
    return (uid, t_s, 0.0, 0.0, 150.0, 0.0)


def plan(sender: int, t0_s: float, *known: tuple[int, float]) -> Plan:
    view = FormationView(known=tuple(entry(u, t) for u, t in ((sender, t0_s), *known)))
    return Plan(sender, 1, t0_s, 1.0, np.zeros(4), np.zeros((0, 4)), view)


def table(**ages: float) -> dict[int, KnownState]:
    return {int(k[1:]): KnownState(t, 0.0, 0.0, 150.0, 0.0) for k, t in ages.items()}


def test_news_at_most_one_timeout_old_is_presence() -> None:
    known = table(u1=100.0, u2=95.0, u3=94.9)
    assert present_ids(100.0, known, {}, T) == {1, 2}


def test_a_fresh_neighbour_vouches_for_what_it_heard_within_the_timeout() -> None:
    # UAV 3 is far: here its latest news (relayed) is 7 s old, but neighbour 2's plan of 1 s
    # ago says 2 had news of 3 from 3 s before that
    known = table(u1=100.0, u2=99.0, u3=93.0)
    assert present_ids(100.0, known, {2: plan(2, 99.0, (3, 96.0))}, T) == {1, 2, 3}
    # 2's news of 3 was itself too old at 2's t0: no vouch
    assert present_ids(100.0, known, {2: plan(2, 99.0, (3, 93.5))}, T) == {1, 2}
    # 2's plan is too old here to vouch (and 2 itself is then gone too)
    old = table(u1=100.0, u2=94.0, u3=93.0)
    assert present_ids(100.0, old, {2: plan(2, 94.0, (3, 93.5))}, T) == {1}


def test_a_silent_uav_is_gone_everywhere_within_two_timeouts() -> None:
    # UAV 3 published last at t = 0; neighbour 2 keeps relaying its entry unchanged
    last = 0.0
    present_until = None
    for t in np.arange(0.0, 20.0, 1.0):
        known = table(u1=float(t), u2=float(t) - 1.0, u3=last)
        p2 = plan(2, float(t) - 1.0, (3, last))
        if 3 in present_ids(float(t), known, {2: p2}, T):
            present_until = float(t)
    # here directly until 5 s, by 2's vouch until 2's t0 passes 5 s (t = 6 s)
    assert present_until == 6.0
    # and with 2's plans lost after t0 = 4, its last vouch carries 3 until 4 + T = 9 s
    stale = plan(2, 4.0, (3, last))
    gone_at = next(float(t) for t in np.arange(0.0, 20.0, 1.0)
                   if 3 not in present_ids(float(t), table(u1=float(t), u3=last),
                                           {2: stale}, T))
    assert gone_at == 10.0 and gone_at <= last + 2 * T


# --------------------------------------------------------------------------- unplaced members

def _paper_agent(uid: int) -> FormationAgent:
    sc = load_scenario(ROOT / "scenarios" / "paper.toml")
    return FormationAgent(sc, uid)


def test_a_member_left_without_a_slot_is_a_join() -> None:
    """A view adopted from an agent that saw UAV5 leave (and re-planned without it) is kept
    by one that never saw it go: UAV5 is a member with no slot, and a slot is free. That is
    a join to raise (the FSM re-plans the slots on it), not a UAV left to fly with no place."""
    agent = _paper_agent(1)
    members = frozenset({1, 2, 3, 4, 5})
    agent.view = FormationView(state=S5, members=members,
                               slots=((1, 0), (2, 1), (3, 2), (4, 3)))
    events, _ = agent._raise_events(40.0, members, set(), set())
    assert I5 in events
    # every member placed: nothing to raise
    agent.view = replace(agent.view, slots=((1, 0), (2, 1), (3, 2), (4, 3), (5, 4)))
    assert I5 not in agent._raise_events(40.0, members, set(), set())[0]
    # S1 has no slots at all; and a UAV told to leave flies alone, without a slot
    agent.view = FormationView(state=S1, members=members)
    assert I5 not in agent._raise_events(40.0, members, set(), set())[0]
    alone = _paper_agent(5)
    alone.removed.add(5)
    alone.view = FormationView(state=S3, members=members,
                               slots=((1, 0), (2, 1), (3, 2), (4, 3)))
    assert I5 not in alone._raise_events(40.0, frozenset({5}), set(), set())[0]


def test_the_lossy_run_that_left_a_member_without_a_slot_stays_clean() -> None:
    """The Monte Carlo run that found it (tests/data/paper_unplaced_member.toml): every
    member keeps a place from S2 on, and the run is clean."""
    from engine.shards import run_sim

    sc = load_scenario(ROOT / "tests" / "data" / "paper_unplaced_member.toml")
    result = run_sim(sc, threads=1)
    rec, rep = result.record, result.report
    formed = ((rec.fsm_state >= S2) & rec.acting)[:-1]  # the end sample has no step
    assert np.isfinite(rec.desired[:-1, :, 0])[formed].all(), "a member without a place"
    keys = ("separation_violations", "nfz_incursions", "radar_detections", "comm_violations",
            "disconnected_steps")
    assert {k: rep[k] for k in keys} == dict.fromkeys(keys, 0)


# --------------------------------------------------------------------------- tracks


def test_the_batched_tracks_are_each_neighbours_own_track() -> None:
    """`NeighbourPrediction.tracks` computes the straight extrapolations together: the same
    numbers as `track` one by one, for news from relays and broadcasts, fresh plans,
    and a UAV whose agent is gone (its loiter)."""
    agent = _paper_agent(1)
    rng = np.random.default_rng(5)
    t_s = 20.0
    times = t_s + np.arange(1, 9, dtype=float)
    for uid in (2, 3, 4, 5):
        x = (float(rng.uniform(-5e3, 5e3)), float(rng.uniform(-5e3, 5e3)),
             float(rng.uniform(100.0, 200.0)), float(rng.uniform(-3.0, 3.0)))
        agent.known[uid] = KnownState(t_s - float(rng.uniform(0.0, 4.0)), *x)
    agent.traffic[3] = Traffic(t_s - 0.5, (1000.0, -200.0, 150.0, 0.3), None)  # newer: a broadcast
    agent.traffic[5] = Traffic(t_s - 1.0, (-800.0, 900.0, 140.0, 1.2), None)
    own = agent.known[4]
    fresh = Plan(sender=4, seq=3, t0_s=own.t_s, dt_s=1.0, state0=np.array(own.state),
                 states=np.tile(np.array(own.state), (8, 1)), view=FormationView())
    agent.alive_ids = frozenset({1, 2, 3, 4})  # 5's agent is gone: its failsafe loiter
    uids = [2, 3, 4, 5]
    got = agent.prediction.tracks(uids, t_s, times, {4: fresh})
    one_by_one = np.stack([agent.prediction.track(u, t_s, times, {4: fresh}) for u in uids])
    assert got.shape == (4, 8, 4)
    assert np.array_equal(got, one_by_one)
    assert not np.array_equal(got[0], got[1])  # not one track four times
