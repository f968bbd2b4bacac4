"""What the browser map draws: the scene (fixed by the scenario) and frames (one per update).

Pure: plain JSON-ready dicts, built from the ground station's live model (:func:`live_frame`)
or from a finished run's record (:func:`record_frames`), so the live page and the replay
page read one format. Frame, scenario's local frame: metres north and east of its origin.

- scene: ``name``, ``ids``, ``dt_s``, ``d_safe_m``, ``d_com_m``, ``reference`` (the nominal
  path, [north, east] points), ``radars`` (``key``, ``kind``, ``north_m``, ``east_m``,
  ``range_m``), ``nfz`` (``polygon`` [[north, east], ...] or null, and the enclosing circle
  ``north_m``, ``east_m``, ``radius_m``), ``states`` (FSM state names).
- frame: ``t_s`` (simulated), ``uavs`` (``id``, ``fsm`` ``S1``..``S5`` or ``-``,
  ``north_m``, ``east_m``, ``speed_mps``, ``heading_deg``, ``link``, ``role``, ``plan``
  ([north, east] * (N + 1), step 0 first), ``desired`` [north, east] or null, ``heard``),
  ``reference`` (the virtual leader [north, east] or null), ``jammers`` ([``radar``, UAV]),
  ``links`` ([i, j, ``up`` | ``dropped`` | ``range``] for the pairs within ``d_com``:
  ``up`` when one of the two held the other's plan that step, ``dropped`` when neither did
  (the radio model lost them), ``range`` when the source does not say), ``timeline``
  (formation transitions so far: ``t_s``, ``from``, ``to``, ``event``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from formation_core.jamming import radar_keys, radar_of
from formation_core.metrics import formation_timeline, majority_timeline
from formation_core.plan import STATE_NAMES
from formation_core.record import RunRecord, Transition
from formation_core.reference import mission_reference
from formation_core.scenario import Scenario
from gcs.model import GcsModel
from gcs.series import held_fsm_states
from gcs.tlog import PlanKey, tlog_plans

__all__ = ["live_frame", "live_timeline", "record_frames", "scene_of", "tlog_plans"]

REFERENCE_POINTS = 400  # the nominal path, drawn: enough for its turns


def _xy(n: float | None, e: float | None) -> list[float] | None:
    if n is None or e is None or not (math.isfinite(n) and math.isfinite(e)):
        return None
    return [round(float(n), 2), round(float(e), 2)]


def _fsm(state: int | None) -> str:
    return STATE_NAMES.get(state, "-") if state is not None else "-"


def scene_of(scenario: Scenario | None, mode: str = "live") -> dict[str, Any]:
    """The fixed part of the picture; without a scenario, only what frames bring."""
    base: dict[str, Any] = {"mode": mode, "states": [STATE_NAMES[k] for k in sorted(STATE_NAMES)]}
    if scenario is None:
        return {**base, "name": "", "ids": [], "dt_s": None, "d_safe_m": None,
                "d_com_m": None, "reference": [], "radars": [], "nfz": []}
    ref = mission_reference(scenario, 0.0).states
    step = max(1, len(ref) // REFERENCE_POINTS)
    path = [_xy(s[0], s[1]) for s in ref[::step]] + [_xy(ref[-1, 0], ref[-1, 1])]
    radars = []
    for key in radar_keys(scenario):
        r = radar_of(scenario, key)
        radars.append({"key": key, "kind": key[:3], "north_m": r.north_m, "east_m": r.east_m,
                       "range_m": r.range_m})
    nfz = [{"polygon": [[n, e] for e, n in z.polygon_m] if z.polygon_m else None,
            "north_m": z.north_m, "east_m": z.east_m, "radius_m": z.radius_m}
           for z in scenario.nfz]
    f = scenario.formation
    return {**base, "name": scenario.name, "ids": list(scenario.ids), "dt_s": scenario.dt_s,
            "d_safe_m": f.d_safe_m, "d_com_m": f.d_com_m, "reference": path,
            "radars": radars, "nfz": nfz}


def _links(uavs: Sequence[dict[str, Any]], d_com_m: float | None, know_heard: bool
           ) -> list[list[Any]]:
    if d_com_m is None:
        return []
    placed = [u for u in uavs if u["north_m"] is not None and u["link"] != "LOST"]
    out: list[list[Any]] = []
    for a, u in enumerate(placed):
        for v in placed[a + 1:]:
            if math.hypot(u["north_m"] - v["north_m"], u["east_m"] - v["east_m"]) > d_com_m:
                continue
            if not know_heard:
                kind = "range"
            else:
                kind = "up" if v["id"] in u["heard"] or u["id"] in v["heard"] else "dropped"
            out.append([u["id"], v["id"], kind])
    return out


def _timeline(timeline: Sequence[Transition]) -> list[dict[str, Any]]:
    return [{"t_s": tr.t_s, "from": _fsm(tr.from_state), "to": _fsm(tr.to_state),
             "event": f"I{tr.event}" if tr.event else "merge"} for tr in timeline]


def _jammers(radars: Sequence[str], ids_roles: Sequence[tuple[int, int | None]]
             ) -> list[list[Any]]:
    out = []
    for uid, role in ids_roles:
        for k, key in enumerate(radars):
            if role and role >> k & 1:
                out.append([key, uid])
    return out


def live_frame(model: GcsModel, now_s: float) -> dict[str, Any]:
    """The ground station's model now, as one frame."""
    uavs = []
    roles = []
    t_sim = None
    reference = None
    for row in model.rows(now_s):
        plan, heard, values = model.map_data(row.id)
        placed = _xy(row.north_m, row.east_m)
        uavs.append({
            "id": row.id, "fsm": row.fsm_name,
            "north_m": placed[0] if placed else None, "east_m": placed[1] if placed else None,
            "speed_mps": None if row.speed_mps is None else round(row.speed_mps, 2),
            "heading_deg": None if row.heading_deg is None else round(row.heading_deg, 2),
            "link": row.link, "role": row.role_text,
            "plan": [[round(n, 2), round(e, 2)] for n, e in plan],
            "desired": _xy(values.get("DES_N"), values.get("DES_E")), "heard": list(heard),
        })
        roles.append((row.id, row.role))
        if row.sim_time_s is not None:
            t_sim = row.sim_time_s if t_sim is None else max(t_sim, row.sim_time_s)
        if reference is None:  # the lowest-id agent's virtual leader, as the tlog reader
            reference = _xy(values.get("REF_N"), values.get("REF_E"))
    radars = radar_keys(model.scenario) if model.scenario else []
    return {"t_s": t_sim, "uavs": uavs, "reference": reference,
            "jammers": _jammers(radars, roles),
            "links": _links(uavs, model.d_com_m, know_heard=True),
            "timeline": _timeline(live_timeline(model))}


def live_timeline(model: GcsModel) -> list[Transition]:
    """The formation timeline of what the station has heard: the report's rule
    (`majority_timeline`) on the agents' FSM states held at the control times, an agent a
    member while it still reports (its FSM samples at most 3.5 s old), as a tlog replay."""
    uavs = sorted(model.fsm_samples)
    dt_s = model.scenario.dt_s if model.scenario else 1.0
    grid, states, fresh = held_fsm_states([model.fsm_samples[v] for v in uavs], dt_s,
                                          model.lost_s)
    transitions = sorted(model.transitions, key=lambda tr: (tr.t_s, tr.uav))
    return majority_timeline(grid, states, fresh, transitions)


def record_frames(record: RunRecord, scenario: Scenario,
                  plans: dict[PlanKey, list[list[float]]] | None = None,
                  heard: dict[PlanKey, list[int]] | None = None) -> list[dict[str, Any]]:
    """One frame per sample of a finished run (positions exactly as the record has them);
    with `plans`/`heard` (from its tlog, :func:`tlog_plans`), those of each step too."""
    radars = radar_keys(scenario)
    ids = [int(v) for v in record.ids]
    timeline = formation_timeline(record)
    frames = []
    for k, t in enumerate(record.t_s):
        jam = record.jammer[k] if record.jammer.size else np.zeros(0, int)
        jammers = [[radars[r], int(j)] for r, j in enumerate(jam) if int(j) and r < len(radars)]
        ms = round(float(t) * 1000)
        uavs = []
        for j, uid in enumerate(ids):
            n, e, v, h = (float(x) for x in record.states[k, j])
            placed = math.isfinite(n) and math.isfinite(e)
            alive = bool(record.alive[k, j]) and placed
            des = record.desired[k, j]
            jams = [key for key, jid in jammers if jid == uid]
            uavs.append({
                "id": uid, "fsm": _fsm(int(record.fsm_state[k, j])) if alive else "-",
                "north_m": round(n, 2) if placed else None,
                "east_m": round(e, 2) if placed else None,
                "speed_mps": round(v, 2) if math.isfinite(v) else None,
                "heading_deg": round(math.degrees(h) % 360.0, 2) if math.isfinite(h) else None,
                "link": "OK" if alive else "LOST",
                "role": ("jam " + ",".join(jams)) if jams else ("member" if alive else "-"),
                "plan": (plans or {}).get((uid, ms), []),
                "desired": _xy(des[0], des[1]),
                "heard": (heard or {}).get((uid, ms), []),
            })
        ref = record.reference[k] if record.reference is not None else None
        frames.append({
            "t_s": round(float(t), 3), "uavs": uavs,
            "reference": None if ref is None else _xy(ref[0], ref[1]),
            "jammers": jammers,
            "links": _links(uavs, scenario.formation.d_com_m, know_heard=heard is not None),
            "timeline": _timeline([tr for tr in timeline if tr.t_s <= t + 1e-9]),
        })
    return frames
