"""`trajectories.npz`: a :class:`RunRecord` on disk (written by `sim` and `up`).

One ``numpy.savez_compressed`` archive, no pickles, format version 1:

| key | shape / dtype | RunRecord field |
|---|---|---|
| ``format_version`` | () int | 1 |
| ``t_s`` ``ids`` ``states`` ``commands`` ``desired`` | as in RunRecord | same name |
| ``fsm_state`` ``jammer`` ``agree`` ``alive`` | as in RunRecord | same name |
| ``solve_ms`` ``solve_cost`` ``solve_violation`` | (k,) float64 | lists |
| ``transitions`` ``timeline`` | (k, 5) float64: t_s, uav, from, to, event | lists of Transition |
| ``trace_names`` | (m,) str | keys of `traces` |
| ``trace_<i>`` | (iterations,) float64 | ``traces[trace_names[i]]`` |
| ``reference`` | (T, 4) float64, only when present | `reference` |
| ``acting`` | (T, n) bool, only when present | `acting` |
| ``formation_cost`` | (T, n) float64, only when present | `formation_cost` |
| ``plans`` | (T, n, P, 2) float64, only when present | `plans` |
| ``heard`` | (T, n, n) bool, only when present | `heard` |

`step_solve_ms` (wall time) is never written: the same run gives the same file.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from formation_core.errors import PayloadError
from formation_core.record import RunRecord, Transition

FORMAT_VERSION = 1
_ARRAYS = ("t_s", "ids", "states", "commands", "desired", "fsm_state", "jammer", "agree",
           "alive")
_LISTS = ("solve_ms", "solve_cost", "solve_violation")


def _transitions_array(items: list[Transition]) -> NDArray[np.float64]:
    if not items:
        return np.zeros((0, 5))
    return np.array([[t.t_s, t.uav, t.from_state, t.to_state, t.event] for t in items], float)


def _transitions_list(arr: NDArray[np.float64]) -> list[Transition]:
    return [Transition(float(r[0]), int(r[1]), int(r[2]), int(r[3]), int(r[4])) for r in arr]


def save_record(record: RunRecord, path: str | Path) -> Path:
    """Write `record` to `path` (``.npz`` appended by numpy if missing); returns the path."""
    p = Path(path)
    if p.suffix != ".npz":
        p = p.with_name(p.name + ".npz")
    p.parent.mkdir(parents=True, exist_ok=True)
    data: dict[str, NDArray] = {"format_version": np.array(FORMAT_VERSION)}
    for name in _ARRAYS:
        data[name] = np.asarray(getattr(record, name))
    for name in _LISTS:
        data[name] = np.asarray(getattr(record, name), dtype=float)
    data["transitions"] = _transitions_array(record.transitions)
    data["timeline"] = _transitions_array(record.timeline)
    names = list(record.traces)
    data["trace_names"] = np.array(names, dtype=str)
    for i, name in enumerate(names):
        data[f"trace_{i}"] = np.asarray(record.traces[name], dtype=float)
    if record.reference is not None:
        data["reference"] = np.asarray(record.reference, dtype=float)
    if record.acting is not None:
        data["acting"] = np.asarray(record.acting, dtype=bool)
    if record.formation_cost is not None:
        data["formation_cost"] = np.asarray(record.formation_cost, dtype=float)
    if record.plans is not None:
        data["plans"] = np.asarray(record.plans, dtype=float)
    if record.heard is not None:
        data["heard"] = np.asarray(record.heard, dtype=bool)
    np.savez_compressed(p, **data)
    return p


def load_record(path: str | Path) -> RunRecord:
    """Read a file written by :func:`save_record`; one-line PayloadError if it is not one."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            files = set(z.files)
            missing = [k for k in ("format_version", *_ARRAYS) if k not in files]
            if missing:
                raise PayloadError(f"{p}: not a run file: missing {missing[0]!r}")
            version = int(z["format_version"])
            if version != FORMAT_VERSION:
                raise PayloadError(f"{p}: format_version {version} "
                                   f"(this reader knows {FORMAT_VERSION})")
            arrays = {k: z[k] for k in _ARRAYS}
            lists = {k: [float(x) for x in z[k]] if k in files else [] for k in _LISTS}
            trans = _transitions_list(z["transitions"]) if "transitions" in files else []
            timeline = _transitions_list(z["timeline"]) if "timeline" in files else []
            names = [str(s) for s in z["trace_names"]] if "trace_names" in files else []
            traces = {name: np.asarray(z[f"trace_{i}"], float) for i, name in enumerate(names)}
            reference = np.asarray(z["reference"], float) if "reference" in files else None
            acting = np.asarray(z["acting"], bool) if "acting" in files else None
            fcost = (np.asarray(z["formation_cost"], float) if "formation_cost" in files
                     else None)
            plans = np.asarray(z["plans"], float) if "plans" in files else None
            heard = np.asarray(z["heard"], bool) if "heard" in files else None
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        if isinstance(exc, PayloadError):
            raise
        raise PayloadError(f"{p}: cannot read run file: {exc}") from None
    T, n = len(arrays["t_s"]), len(arrays["ids"])
    want = {"states": (T, n, 4), "commands": (T, n, 2), "desired": (T, n, 4),
            "fsm_state": (T, n), "alive": (T, n), "agree": (T,)}
    for k, shape in want.items():
        if arrays[k].shape != shape:
            raise PayloadError(f"{p}: {k}: shape {arrays[k].shape}, expected {shape}")
    if arrays["jammer"].ndim != 2 or arrays["jammer"].shape[0] != T:
        raise PayloadError(f"{p}: jammer: shape {arrays['jammer'].shape}, expected ({T}, r)")
    if reference is not None and reference.shape != (T, 4):
        raise PayloadError(f"{p}: reference: shape {reference.shape}, expected ({T}, 4)")
    if acting is not None and acting.shape != (T, n):
        raise PayloadError(f"{p}: acting: shape {acting.shape}, expected ({T}, {n})")
    if fcost is not None and fcost.shape != (T, n):
        raise PayloadError(f"{p}: formation_cost: shape {fcost.shape}, expected ({T}, {n})")
    if plans is not None and (plans.ndim != 4 or plans.shape[:2] != (T, n)
                              or plans.shape[3] != 2):
        raise PayloadError(f"{p}: plans: shape {plans.shape}, expected ({T}, {n}, P, 2)")
    if heard is not None and heard.shape != (T, n, n):
        raise PayloadError(f"{p}: heard: shape {heard.shape}, expected ({T}, {n}, {n})")
    return RunRecord(
        t_s=arrays["t_s"].astype(float),
        ids=arrays["ids"].astype(np.int64),
        states=arrays["states"].astype(float),
        commands=arrays["commands"].astype(float),
        desired=arrays["desired"].astype(float),
        fsm_state=arrays["fsm_state"].astype(np.int64),
        jammer=arrays["jammer"].astype(np.int64),
        agree=arrays["agree"].astype(bool),
        alive=arrays["alive"].astype(bool),
        solve_ms=lists["solve_ms"],
        solve_cost=lists["solve_cost"],
        solve_violation=lists["solve_violation"],
        transitions=trans,
        timeline=timeline,
        traces=traces,
        reference=reference,
        acting=acting,
        formation_cost=fcost,
        plans=plans,
        heard=heard,
    )
