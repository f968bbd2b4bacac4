"""`summary.md`: the key numbers of a run and its FSM timeline, in markdown."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from formation_core.geometry import is_connected
from formation_core.metrics import formation_timeline
from formation_core.plan import S3, STATE_NAMES
from formation_core.record import RunRecord
from formation_core.scenario import Scenario
from gcs.figures import pair_distances, tracking_errors


def _pct(values: list[float] | np.ndarray) -> dict[str, float] | None:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if not len(v):
        return None
    return {"p50": float(np.percentile(v, 50)), "p95": float(np.percentile(v, 95)),
            "max": float(v.max())}


def key_numbers(record: RunRecord, scenario: Scenario) -> dict[str, Any]:
    """Min separation, max pair distance, violations, tracking and solve-time percentiles."""
    pairs = pair_distances(record)
    d_safe, d_com = scenario.formation.d_safe_m, scenario.formation.d_com_m
    out: dict[str, Any] = {
        "vehicles": len(record.ids),
        "samples": len(record.t_s),
        "duration_s": float(record.t_s[-1] - record.t_s[0]) if len(record.t_s) else 0.0,
        "min_separation_m": None, "min_separation_pair": None, "min_separation_t_s": None,
        "max_pair_distance_m": None, "max_pair": None, "max_pair_t_s": None,
        "max_pair_distance_after_s3_m": None,
        "separation_violations": 0, "comm_violations_after_s3": 0,
    }
    in_s3 = np.flatnonzero((record.fsm_state == S3).any(axis=1)) if record.fsm_state.size else []
    first_s3 = int(in_s3[0]) if len(in_s3) else None
    best_min, best_max, best_max_s3 = math.inf, -math.inf, -math.inf
    for pair, d in pairs.items():
        ok = np.isfinite(d)
        if not ok.any():
            continue
        k = int(np.nanargmin(d))
        if d[k] < best_min:
            best_min = float(d[k])
            out.update(min_separation_m=best_min, min_separation_pair=list(pair),
                       min_separation_t_s=float(record.t_s[k]))
        k = int(np.nanargmax(d))
        if d[k] > best_max:
            best_max = float(d[k])
            out.update(max_pair_distance_m=best_max, max_pair=list(pair),
                       max_pair_t_s=float(record.t_s[k]))
        out["separation_violations"] += int((d[ok] < d_safe).sum())
        if first_s3 is not None:
            tail = d[first_s3:]
            if np.isfinite(tail).any():
                best_max_s3 = max(best_max_s3, float(np.nanmax(tail)))
                out["max_pair_distance_after_s3_m"] = best_max_s3
            if scenario.formation.comm == "all_pairs":
                out["comm_violations_after_s3"] += int((tail[np.isfinite(tail)] > d_com).sum())
    if first_s3 is not None and scenario.formation.comm != "all_pairs":
        out["comm_violations_after_s3"] = _disconnected_steps(record, d_com, first_s3)
    out["first_s3_t_s"] = float(record.t_s[first_s3]) if first_s3 is not None else None
    out["tracking_error_m"] = _pct(tracking_errors(record).ravel())
    out["solve_ms"] = _pct(record.solve_ms)
    return out


def _disconnected_steps(record: RunRecord, d_com: float, k0: int) -> int:
    """Steps from `k0` on whose link graph (alive UAVs, d_ij <= d_com) is disconnected."""
    count = 0
    for k in range(k0, len(record.t_s)):
        live = record.alive[k] & np.isfinite(record.states[k, :, 0])
        if live.sum() < 2:
            continue
        p = record.states[k, live, :2]
        d = np.hypot(p[:, None, 0] - p[None, :, 0], p[:, None, 1] - p[None, :, 1])
        count += not is_connected(d <= d_com)
    return count


def _fmt(v: Any, unit: str = "") -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.1f}{unit}"
    return f"{v}{unit}"


def summary_markdown(record: RunRecord, scenario: Scenario, *, source: str = "",
                     figures: list[Path] | None = None,
                     report: dict[str, Any] | None = None) -> str:
    k = key_numbers(record, scenario)
    f = scenario.formation
    lines = [f"# Run summary: {scenario.name}", ""]
    if source:
        lines += [f"Source: `{source}`", ""]
    pair = k["min_separation_pair"]
    far = k["max_pair"]
    lines += [
        "| quantity | value |",
        "|---|---|",
        f"| vehicles | {k['vehicles']} ({', '.join(f'UAV{v}' for v in record.ids)}) |",
        f"| samples | {k['samples']} at dt {scenario.dt_s:g} s, "
        f"{_fmt(k['duration_s'], ' s')} |",
        f"| min separation | {_fmt(k['min_separation_m'], ' m')}"
        + (f" (UAV{pair[0]}-UAV{pair[1]} at {k['min_separation_t_s']:.1f} s)" if pair else "")
        + f" vs d_safe {f.d_safe_m:.0f} m |",
        f"| separation violations (pair-steps < d_safe) | {k['separation_violations']} |",
        f"| max pair distance | {_fmt(k['max_pair_distance_m'], ' m')}"
        + (f" (UAV{far[0]}-UAV{far[1]} at {k['max_pair_t_s']:.1f} s)" if far else "")
        + f" vs d_com {f.d_com_m:.0f} m ({f.comm}) |",
        f"| max pair distance from first S3 | {_fmt(k['max_pair_distance_after_s3_m'], ' m')}"
        f" (first S3 at {_fmt(k['first_s3_t_s'], ' s')}) |",
        ("| pair-steps beyond d_com from first S3 (all_pairs) | " if f.comm == "all_pairs"
         else "| steps with a disconnected link graph from first S3 (connected) | ")
        + f"{k['comm_violations_after_s3']} |",
    ]
    for name, unit in (("tracking_error_m", " m"), ("solve_ms", " ms")):
        p = k[name]
        value = "not recorded" if p is None else (
            f"p50 {p['p50']:.1f}{unit}, p95 {p['p95']:.1f}{unit}, max {p['max']:.1f}{unit}")
        lines.append(f"| {name} | {value} |")
    if report:
        lines += ["", "## report.json", "", "| key | value |", "|---|---|"]
        for key, value in report.items():
            if isinstance(value, int | float | str | bool) or value is None:
                lines.append(f"| {key} | {value} |")
            elif isinstance(value, dict) and all(isinstance(x, int | float) for x in
                                                  value.values()):
                lines.append(f"| {key} | " + ", ".join(
                    f"{a} {b:.4g}" for a, b in value.items()) + " |")
    lines += ["", "## FSM timeline (formation)", ""]
    timeline = formation_timeline(record)
    if timeline:
        lines += ["| t (s) | from | to | event |", "|---|---|---|---|"]
        for tr in timeline:
            lines.append(f"| {tr.t_s:.1f} | {STATE_NAMES.get(tr.from_state, tr.from_state)} | "
                         f"{STATE_NAMES.get(tr.to_state, tr.to_state)} | I{tr.event} |")
    else:
        lines.append("No transition recorded.")
    if record.transitions:
        lines += ["", f"{len(record.transitions)} agent transitions in all "
                  f"({len({t.uav for t in record.transitions})} agents)."]
    if figures:
        lines += ["", "## Figures", ""] + [f"![{p.stem}]({p.name})" for p in figures]
    return "\n".join(lines) + "\n"


def write_summary(record: RunRecord, scenario: Scenario, out_dir: Path, **kw: Any) -> Path:
    path = Path(out_dir) / "summary.md"
    path.write_text(summary_markdown(record, scenario, **kw), encoding="utf-8")
    return path
