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

from formation_core.geometry import is_connected, pairwise_distances
from formation_core.plan import S1, S3, STATE_NAMES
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


def detected(
    scenario: Scenario, positions_ne: NDArray[np.float64], ids: NDArray[np.int64],
    jammers: NDArray[np.int64],
) -> NDArray[np.bool_]:
    """Which UAVs a radar sees at one instant, with the jammers assigned (MODEL.md §4).

    `positions_ne` (n, 2); `jammers` (n_radars,) jammer id per radar (0 = none), radar
    order EWRs then ADRs. Returns (n,) bool. No planning margin: this is the measurement.
    """
    n = len(ids)
    out = np.zeros(n, dtype=bool)
    pn, pe = positions_ne[:, 0], positions_ne[:, 1]
    col = {int(v): k for k, v in enumerate(ids)}
    for r, radar in enumerate(scenario.ewr):
        jid = int(jammers[r]) if r < len(jammers) else 0
        d = np.hypot(pn - radar.north_m, pe - radar.east_m)
        reff = radar.range_m
        if jid in col:
            j = col[jid]
            reff = float(ewr_effective_radius(radar.range_m, radar.jam_m, d[j]))
        hit = d < reff
        if jid in col:
            hit[col[jid]] = False
        out |= hit
    for a, radar in enumerate(scenario.adr):
        r = len(scenario.ewr) + a
        jid = int(jammers[r]) if r < len(jammers) else 0
        an, ae = pn - radar.north_m, pe - radar.east_m
        rho = np.hypot(an, ae)
        if jid in col:
            j = col[jid]
            cs = (an * an[j] + ae * ae[j]) / np.maximum(rho * rho[j], 1e-9)
            viol = adr_violation(rho, rho[j], cs, radar.range_m, radar.jam_m,
                                 math.radians(radar.beam_deg) / 2, 0.0, True)
            hit = viol > 0
            hit[j] = False
        else:
            hit = rho < radar.range_m
        out |= hit
    return out


def formation_timeline(record: RunRecord) -> list[Transition]:
    """The formation-level FSM timeline: the majority state over live agents, and for each
    change the chain of transitions an agent made to get there (e.g. S5 -I4-> S2 -I2-> S3)."""
    if record.timeline:
        return list(record.timeline)
    T = len(record.t_s)
    fs = []
    for k in range(T):
        states = record.fsm_state[k][record.members[k]]
        if states.size == 0:
            fs.append(0)
            continue
        vals, counts = np.unique(states, return_counts=True)
        fs.append(int(vals[np.argmax(counts)]))
    out: list[Transition] = []
    by_time: dict[float, list[Transition]] = {}
    for tr in record.transitions:
        by_time.setdefault(round(tr.t_s, 6), []).append(tr)
    dt = float(np.median(np.diff(record.t_s))) if T > 1 else 1.0
    fs = [S1, *fs]  # every agent starts in S1 (free flight)
    for k in range(0, T):
        a, b = fs[k], fs[k + 1]
        if a == b or a == 0 or b == 0:
            continue
        chain: list[Transition] = []
        for back in range(0, 3):  # the agent that moved first, up to two steps earlier
            t = round(float(record.t_s[k]) - back * dt, 6)
            for uav in sorted({tr.uav for tr in by_time.get(t, [])}):
                steps = [tr for tr in by_time[t] if tr.uav == uav]
                if steps and steps[0].from_state == a and steps[-1].to_state == b:
                    chain = steps
            if chain:
                break
        if chain:
            # a self-transition (S5 -I7-> S5: a task seen during a detour, kept for later) does
            # not change the formation's state: left out, as the tlog's timeline leaves it out
            out.extend(Transition(float(record.t_s[k]), 0, s.from_state, s.to_state, s.event)
                       for s in chain if s.from_state != s.to_state)
        else:
            out.append(Transition(float(record.t_s[k]), 0, a, b, 0))
    return out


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
    agree = np.asarray(record.agree, bool)
    longest = run = 0
    for a in agree:
        run = 0 if a else run + 1
        longest = max(longest, run)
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
        "agreement": {
            "disagree_steps": int((~agree).sum()),
            "max_disagreement_steps": int(longest),
        },
        "fsm_timeline": [
            {"t_s": tr.t_s, "from": STATE_NAMES.get(tr.from_state, "?"),
             "to": STATE_NAMES.get(tr.to_state, "?"),
             "event": f"I{tr.event}" if tr.event else "merge"}
            for tr in timeline
        ],
    }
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
