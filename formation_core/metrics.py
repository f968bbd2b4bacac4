"""The run report (INTERFACES.md "report.json"), computed from a RunRecord.

`sim` and `up` both call `compute_report`, so the keys and their meaning are the same.
Violation counts are vehicle-steps (pair-steps for pair constraints) at the control rate.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation_core.geometry import (
    body_to_map,
    is_connected,
    map_to_body,
    pairwise_distances,
    wrap_pi,
)
from formation_core.jamming import radar_keys
from formation_core.plan import S1, S3, S4, STATE_NAMES
from formation_core.record import RunRecord, Transition
from formation_core.scenario import Scenario
from formation_core.threats import adr_violation, ewr_effective_radius


def json_ready(obj: Any) -> Any:
    """`obj` with NaN and infinities as None: strict JSON parsers (jq, JavaScript) reject
    Python's NaN literal, and "not measured" is what a NaN in a report means."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_ready(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_ready(v) for v in obj]
    return obj


def _stats(values: list[float] | NDArray[np.float64], keys: tuple[str, ...]) -> dict[str, float]:
    a = np.asarray([v for v in values if math.isfinite(v)], float)
    if a.size == 0:
        return {k: math.nan for k in keys}
    out = {}
    for k in keys:
        if k == "max":
            out[k] = float(a.max())
        elif k == "min":
            out[k] = float(a.min())
        elif k == "mean":
            out[k] = float(a.mean())
        elif k == "median":
            out[k] = float(np.median(a))
        else:
            out[k] = float(np.percentile(a, float(k[1:])))
    return out


def radar_hits(
    scenario: Scenario, key: str, positions_ne: NDArray[np.float64], ids: NDArray[np.int64],
    jammer: int,
) -> NDArray[np.bool_]:
    """Which UAVs one radar sees at one instant with jammer `jammer` (0 = none), by (7) or
    (8) strictly, with no planning margin: this is the measurement. (n,) bool."""
    n = len(ids)
    pn, pe = positions_ne[:, 0], positions_ne[:, 1]
    col = {int(v): k for k, v in enumerate(ids)}
    kind, idx = key[:3], int(key[3:])
    if kind == "ewr":
        radar = scenario.ewr[idx]
        d = np.hypot(pn - radar.north_m, pe - radar.east_m)
        reff = radar.range_m
        if jammer in col:
            reff = float(ewr_effective_radius(radar.range_m, radar.jam_m, d[col[jammer]]))
        hit = d < reff
    else:
        adr = scenario.adr[idx]
        an, ae = pn - adr.north_m, pe - adr.east_m
        rho = np.hypot(an, ae)
        if jammer in col:
            j = col[jammer]
            cs = (an * an[j] + ae * ae[j]) / np.maximum(rho * rho[j], 1e-9)
            hit = adr_violation(rho, rho[j], cs, adr.range_m, adr.jam_m,
                                math.radians(adr.beam_deg) / 2, 0.0, True) > 0
        else:
            hit = rho < adr.range_m
    hit = np.array(hit, dtype=bool).reshape(n)
    if jammer in col:
        hit[col[jammer]] = False  # the jammer is exempt from its own radar
    return hit


def detected(
    scenario: Scenario, positions_ne: NDArray[np.float64], ids: NDArray[np.int64],
    jammers: NDArray[np.int64],
) -> NDArray[np.bool_]:
    """Which UAVs any radar sees at one instant, with the jammers assigned (MODEL.md §4).

    `positions_ne` (n, 2); `jammers` (n_radars,) jammer id per radar (0 = none), radar
    order EWRs then ADRs. Returns (n,) bool.
    """
    out = np.zeros(len(ids), dtype=bool)
    for r, key in enumerate(radar_keys(scenario)):
        out |= radar_hits(scenario, key, positions_ne, ids,
                          int(jammers[r]) if r < len(jammers) else 0)
    return out


def _body_offsets(record: RunRecord, k: int) -> NDArray[np.float64]:
    """(n, 2) each UAV's desired position at step k as (right_m, forward_m) of the
    reference (NaN where it had none)."""
    ref = record.reference
    out = np.full((len(record.ids), 2), np.nan)
    if ref is None or not np.all(np.isfinite(ref[k, [0, 1, 3]])):
        return out
    r, f = map_to_body(float(ref[k, 0]), float(ref[k, 1]), float(ref[k, 3]),
                       record.desired[k, :, 0], record.desired[k, :, 1])
    out[:, 0], out[:, 1] = r, f
    return out


def jamming_report(record: RunRecord, scenario: Scenario, timeline: Sequence[Transition]
                   ) -> list[dict[str, Any]]:
    """`report["jamming"]`: one object per radar task (a radar re-tasked later gets another).

    - `detections`: vehicle-steps of the formation as flown that the radar saw during the
      task, by (7)/(8) strictly;
    - `detections_unreshaped`: the same count for the formation of the step before the
      task (each UAV's body-frame offset then, jammer included) flown along the same
      reference with the same jammer: what the reshape bought;
    - `max_offset_change_m`: the largest change of a UAV's body-frame desired offset during
      the task's S4 against the step before the task.
    """
    out: list[dict[str, Any]] = []
    ref = record.reference
    T = len(record.t_s)
    if ref is None or T == 0:
        return out
    members = record.members
    for r, key in enumerate(radar_keys(scenario)):
        col = record.jammer[:, r]
        k = 0
        while k < T:
            if col[k] == 0:
                k += 1
                continue
            start, jam = k, int(col[k])
            while k < T and col[k] != 0:
                k += 1
            t0, t1 = float(record.t_s[start]), float(record.t_s[k - 1])
            s4 = next((tr for tr in timeline if tr.to_state == S4 and t0 - 1e-9 <= tr.t_s <= t1),
                      None)
            s4_end = None
            if s4 is not None:
                s4_end = next((tr.t_s for tr in timeline
                               if tr.t_s > s4.t_s and tr.from_state == S4), None)
            before = _body_offsets(record, max(start - 1, 0))
            seen = seen_unreshaped = 0
            change = 0.0
            for step in range(start, k):
                m = members[step]
                ids = record.ids[m]
                seen += int(radar_hits(scenario, key, record.states[step, m, :2], ids,
                                       jam).sum())
                ok = m & np.isfinite(before[:, 0])
                if ok.any() and np.all(np.isfinite(ref[step, [0, 1, 3]])):
                    n_, e_ = body_to_map(ref[step, 0], ref[step, 1], ref[step, 3],
                                         before[ok, 0], before[ok, 1])
                    seen_unreshaped += int(radar_hits(
                        scenario, key, np.stack([n_, e_], axis=1), record.ids[ok], jam).sum())
                t = float(record.t_s[step])
                if s4 is not None and s4.t_s - 1e-9 <= t and (s4_end is None or t < s4_end):
                    d = _body_offsets(record, step) - before
                    moved = np.hypot(d[:, 0], d[:, 1])
                    if np.isfinite(moved).any():
                        change = max(change, float(np.nanmax(moved)))
            out.append({"radar": key, "kind": key[:3], "jammer": jam,
                        "start_s": t0, "end_s": t1,
                        "s4_start_s": None if s4 is None else s4.t_s, "s4_end_s": s4_end,
                        "detections": seen, "detections_unreshaped": seen_unreshaped,
                        "max_offset_change_m": change})
    return out


def command_changes(record: RunRecord, states: tuple[int, ...] = (S3, S4)
                    ) -> dict[str, dict[str, float]]:
    """`report["command_change"]`: per UAV, the mean absolute step-to-step change of its
    commands relative to the reference (speed command minus reference speed, heading
    command minus reference heading) over consecutive steps it spent in `states` - the
    smoothness of Figs. 10-11, free of the reference's own turns."""
    out: dict[str, dict[str, float]] = {}
    ref = record.reference
    if ref is None or len(record.t_s) < 2:
        return out
    for c, uid in enumerate(record.ids):
        dv = record.commands[:, c, 0] - ref[:, 2]
        dc = np.asarray(wrap_pi(record.commands[:, c, 1] - ref[:, 3]), float)
        inside = np.isin(record.fsm_state[:, c], states)
        pair = inside[1:] & inside[:-1] & np.isfinite(dv[1:]) & np.isfinite(dv[:-1])
        if not pair.any():
            continue
        out[f"UAV{int(uid)}"] = {
            "speed_mps": float(np.mean(np.abs(np.diff(dv)[pair]))),
            "heading_deg": float(np.degrees(np.mean(np.abs(
                np.asarray(wrap_pi(np.diff(dc)), float)[pair])))),
            "steps": int(pair.sum()),
        }
    return out


def formation_timeline(record: RunRecord) -> list[Transition]:
    """The formation-level FSM timeline (uav = 0) of a run: the record's own if it carries
    one, else :func:`majority_timeline` of its agents' states. The one definition behind
    the report, the figures, the summary and the map."""
    if record.timeline:
        return list(record.timeline)
    return majority_timeline(record.t_s, record.fsm_state, record.members, record.transitions)


def majority_timeline(t_s: NDArray[np.float64], fsm_state: NDArray[np.int64],
                      members: NDArray[np.bool_], transitions: Sequence[Transition]
                      ) -> list[Transition]:
    """The majority FSM state over the members at each sample (`fsm_state`, `members`
    (T, n)); at each change of it, the chain of transitions an agent made to get there
    (e.g. S5 -I4-> S2 -I2-> S3), or a "merge" entry (event 0) if no agent's chain did."""
    T = len(t_s)
    fs = []
    for k in range(T):
        states = fsm_state[k][members[k]]
        if states.size == 0:
            fs.append(0)
            continue
        vals, counts = np.unique(states, return_counts=True)
        fs.append(int(vals[np.argmax(counts)]))
    out: list[Transition] = []
    by_time: dict[float, list[Transition]] = {}
    for tr in transitions:
        by_time.setdefault(round(tr.t_s, 6), []).append(tr)
    dt = float(np.median(np.diff(t_s))) if T > 1 else 1.0
    fs = [S1, *fs]  # every agent starts in S1 (free flight)
    for k in range(0, T):
        a, b = fs[k], fs[k + 1]
        if a == b or a == 0 or b == 0:
            continue
        chain: list[Transition] = []
        for back in range(0, 3):  # the agent that moved first, up to two steps earlier
            t = round(float(t_s[k]) - back * dt, 6)
            for uav in sorted({tr.uav for tr in by_time.get(t, [])}):
                steps = [tr for tr in by_time[t] if tr.uav == uav]
                if steps and steps[0].from_state == a and steps[-1].to_state == b:
                    chain = steps
            if chain:
                break
        if chain:
            # a self-transition (S5 -I7-> S5: a task seen during a detour, kept for later) does
            # not change the formation's state: left out
            out.extend(Transition(float(t_s[k]), 0, s.from_state, s.to_state, s.event)
                       for s in chain if s.from_state != s.to_state)
        else:
            out.append(Transition(float(t_s[k]), 0, a, b, 0))
    return out


def views_agree(states: Sequence[int], jammers: Sequence[Sequence[int | None]]) -> bool:
    """One step's agreement of the live agents (MODEL.md §7, `report["agreement"]`): all in
    the same FSM state, and for every radar one jammer (0: none) in all the views that name
    one. `jammers[i][r]` is agent i's jammer of radar r, None where its view is not known:
    a tlog carries each agent's own role only (its id where it jams, None elsewhere), so
    there this reads "the same state and no radar claimed twice"."""
    if any(s != states[0] for s in states):
        return False
    return all(len({j for j in column if j is not None}) <= 1
               for column in zip(*jammers, strict=True))


def agreement_report(agree: NDArray[np.bool_]) -> dict[str, int]:
    """`report["agreement"]`: the steps in which the live agents' views disagreed
    (:func:`views_agree`), and the longest run of such steps."""
    agree = np.asarray(agree, bool)
    longest = run = 0
    for a in agree:
        run = 0 if a else run + 1
        longest = max(longest, run)
    return {"disagree_steps": int((~agree).sum()), "max_disagreement_steps": int(longest)}


def compute_report(
    record: RunRecord, scenario: Scenario, optimizer: str, extra: dict[str, Any] | None = None
) -> dict[str, Any]:
    """report.json per INTERFACES.md, plus solve_cost and agreement statistics."""
    f = scenario.formation
    T, n = record.states.shape[:2]
    pos = record.states[:, :, :2]
    min_sep = math.inf
    max_pair = 0.0
    sep_viol = sep_nonmember = comm_viol = disconnected = nfz_in = radar_det = 0
    members_all = record.members
    timeline = formation_timeline(record)
    first_s3 = next((tr.t_s for tr in timeline if tr.to_state == S3), math.inf)
    track = []
    for k in range(T):
        alive = record.alive[k]
        p = pos[k][alive]
        m = len(p)
        if m >= 2:  # separation: every vehicle in the air, member of the formation or not
            d = pairwise_distances(p[:, 0], p[:, 1])
            iu = np.triu_indices(m, 1)
            pd = d[iu]
            min_sep = min(min_sep, float(pd.min()))
            sep_viol += int((pd < f.d_safe_m).sum())
            member = members_all[k][alive]
            both = member[iu[0]] & member[iu[1]]
            sep_nonmember += int(((pd < f.d_safe_m) & ~both).sum())
        pm = pos[k][members_all[k]]
        if len(pm) >= 2:  # links: among the members (a vehicle whose agent died left)
            d = pairwise_distances(pm[:, 0], pm[:, 1])
            pd = d[np.triu_indices(len(pm), 1)]
            max_pair = max(max_pair, float(pd.max()))
            connected = is_connected(d <= f.d_com_m)
            disconnected += int(not connected)
            if record.t_s[k] >= first_s3:
                if f.comm == "all_pairs":
                    comm_viol += int((pd > f.d_com_m).sum())
                else:
                    comm_viol += int(not connected)
        for z in scenario.nfz:
            nfz_in += int((np.hypot(p[:, 0] - z.north_m, p[:, 1] - z.east_m) < z.radius_m).sum())
        if scenario.ewr or scenario.adr:
            radar_det += int(detected(scenario, p, record.ids[alive], record.jammer[k]).sum())
        des = record.desired[k]
        ok = np.isfinite(des[:, 0]) & members_all[k]
        if ok.any():
            track.extend(np.hypot(pos[k][ok, 0] - des[ok, 0], pos[k][ok, 1] - des[ok, 1]))
    report: dict[str, Any] = {
        "scenario": scenario.name,
        "vehicles": int(n),
        "duration_s": float(record.t_s[-1] - record.t_s[0]) if T else 0.0,
        "optimizer": optimizer,
        "min_separation_m": min_sep if math.isfinite(min_sep) else None,
        "separation_violations": sep_viol,
        "separation_violations_nonmember": sep_nonmember,  # of which with a non-member
        "max_pair_distance_m": max_pair,
        "comm_violations": comm_viol,
        "disconnected_steps": disconnected,
        "nfz_incursions": nfz_in,
        "radar_detections": radar_det,
        "tracking_error_m": _stats(track, ("p50", "p95", "max")),
        "solve_ms": _stats(record.solve_ms, ("p50", "p95", "max")),
        "solve_cost": _stats(record.solve_cost, ("p50", "p95", "max", "mean")),
        "solves": len(record.solve_ms),
        "agreement": agreement_report(record.agree),
        "fsm_timeline": [
            {"t_s": tr.t_s, "from": STATE_NAMES.get(tr.from_state, "?"),
             "to": STATE_NAMES.get(tr.to_state, "?"),
             "event": f"I{tr.event}" if tr.event else "merge"}
            for tr in timeline
        ],
    }
    report["jamming"] = jamming_report(record, scenario, timeline)
    report["command_change"] = command_changes(record)
    if record.formation_cost is not None:
        fc = record.formation_cost
        per_step = np.where(np.isfinite(fc), fc, 0.0).sum(axis=1)
        has = np.isfinite(fc).any(axis=1)
        report["formation_cost"] = {**_stats(list(fc[np.isfinite(fc)]),
                                             ("p50", "p95", "max", "mean")),
                                    "sum_per_step_mean": float(per_step[has].mean())
                                    if has.any() else math.nan}
    if extra:
        report.update(extra)
    return report


def report_extras(record: RunRecord, seed: int, radios: Sequence[dict[str, int]]) -> dict:
    """What `sim` and lockstep `up` add to compute_report's keys: the seed, the radio
    model's counters summed over the receivers, the share of feasible solves."""
    radio: dict[str, int] = {}
    for counters in radios:
        for key, n in counters.items():
            radio[key] = radio.get(key, 0) + n
    viol = record.solve_violation
    return {"seed": seed, "radio": radio, "solve_violation": {
        "feasible_share": float(np.mean(np.asarray(viol) == 0.0)) if viol else math.nan}}
