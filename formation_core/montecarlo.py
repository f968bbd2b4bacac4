"""Monte Carlo studies of a scenario: the draws of each run and the certificate of many.

Pure: a run is a scenario document (the parsed TOML) perturbed by the draws of its own seed
(:func:`perturb_document`), so the document of a run, written back as TOML, replays it
exactly; the certificate (:func:`certificate`) summarises the runs' reports. The shell that
runs them (`formation-sitl mc`) is `launcher.mc`.

What is drawn, per run, in this order (`[montecarlo]`, `scenario.MonteCarloConfig`): every
vehicle's initial north, east (normal, `position_sigma_m` per axis), speed (normal, kept in
[v_min, v_max]) and heading (normal); every radar's north and east; every no-fly zone's
offset (one per zone, the whole zone moves); the plan loss and latency (uniform in their
ranges); with `blackout_probability` one blackout of one UAV for `blackout_duration_s` at a
uniform start; with `agent_crash_probability` one `agent_crash` of one UAV at a uniform time
in `agent_crash_window_s` (default: the middle 80 % of the run).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from scipy.stats import beta

from formation_core.geometry import pairwise_distances
from formation_core.scenario import MonteCarloConfig, Scenario

__all__ = [
    "CERTIFICATE_KINDS",
    "certificate",
    "clopper_pearson_upper",
    "perturb_document",
    "run_seed",
    "run_summary",
]

# the report's safety counts and what the certificate calls them
CERTIFICATE_KINDS = {
    "separation_violations": "separation",
    "nfz_incursions": "nfz",
    "radar_detections": "radar",
    "comm_violations": "comm",
    "disconnected_steps": "disconnection",
}
WORST_KEPT = 5  # runs whose replay files the certificate names


def run_seed(base_seed: int, run: int) -> int:
    """Run `run`'s own seed (a 63-bit int): numpy's SeedSequence of (base_seed, run), the
    same on every host."""
    return int(np.random.SeedSequence([int(base_seed), int(run)]).generate_state(
        1, dtype=np.uint64)[0] >> np.uint64(1))


def perturb_document(doc: Mapping[str, Any], scenario: Scenario, seed: int
                     ) -> dict[str, Any]:
    """The scenario document of one run: `doc` (the scenario's parsed TOML, `scenario` its
    validated form) with the draws of `seed`, its `[scenario] seed` set to `seed` and its
    `[montecarlo]` table removed (the run is a plain scenario)."""
    cfg: MonteCarloConfig = scenario.montecarlo
    rng = np.random.default_rng(seed)
    out = copy.deepcopy(dict(doc))
    out.pop("montecarlo", None)
    out["scenario"] = {**out["scenario"], "seed": int(seed)}
    if not out.get("vehicles"):
        # the pattern placed them: the run's file lists them, so that the draws move them
        out["vehicles"] = [{"id": v.id, "east_m": v.east_m, "north_m": v.north_m,
                            "speed_mps": v.speed_mps, "heading_deg": v.heading_deg}
                           for v in scenario.vehicles]
        out["formation"] = {k: x for k, x in out["formation"].items() if k != "start_scatter_m"}
    lim = scenario.limits
    for v in out.get("vehicles", []):
        # its failsafe sense as the scenario has it: a moved start must not flip the default
        v["loiter"] = "cw" if scenario.vehicle(int(v["id"])).loiter_direction > 0 else "ccw"
        v["north_m"] = float(v["north_m"]) + float(rng.normal(0.0, cfg.position_sigma_m))
        v["east_m"] = float(v["east_m"]) + float(rng.normal(0.0, cfg.position_sigma_m))
        speed = float(v["speed_mps"]) + float(rng.normal(0.0, cfg.speed_sigma_mps))
        v["speed_mps"] = min(max(speed, lim.v_min_mps), lim.v_max_mps)
        heading = float(v["heading_deg"]) + float(rng.normal(0.0, cfg.heading_sigma_deg))
        v["heading_deg"] = (heading + 180.0) % 360.0 - 180.0  # the parser's range
    nominal = [{"north_m": v.north_m, "east_m": v.east_m} for v in scenario.vehicles]
    _separate_starts(out.get("vehicles", []), nominal, scenario, seed)
    threats = out.get("threats", {})
    for kind in ("ewr", "adr"):
        for r in threats.get(kind, []):
            r["north_m"] = float(r["north_m"]) + float(rng.normal(0.0, cfg.threat_position_sigma_m))
            r["east_m"] = float(r["east_m"]) + float(rng.normal(0.0, cfg.threat_position_sigma_m))
    for z in threats.get("nfz", []):
        dn, de = (float(x) for x in rng.normal(0.0, cfg.nfz_position_sigma_m, 2))
        if "polygon_m" in z:  # (east, north) vertices
            z["polygon_m"] = [[float(p[0]) + de, float(p[1]) + dn] for p in z["polygon_m"]]
        else:
            z["north_m"] = float(z["north_m"]) + dn
            z["east_m"] = float(z["east_m"]) + de
    net = dict(out.get("network", {}))
    net["loss"] = float(rng.uniform(*cfg.loss_range))
    net["latency_ms"] = float(rng.uniform(*cfg.latency_ms_range))
    ids = list(scenario.ids)
    if float(rng.uniform()) < cfg.blackout_probability:
        start = float(rng.uniform(0.0, max(scenario.duration_s - cfg.blackout_duration_s, 0.0)))
        uav = int(ids[int(rng.integers(len(ids)))])
        net["blackouts"] = [*net.get("blackouts", []),
                            {"start_s": start, "end_s": start + cfg.blackout_duration_s,
                             "id": uav}]
    out["network"] = net
    if float(rng.uniform()) < cfg.agent_crash_probability:
        lo, hi = cfg.agent_crash_window_s or (0.1 * scenario.duration_s,
                                              0.9 * scenario.duration_s)
        uav = int(ids[int(rng.integers(len(ids)))])
        out["events"] = [*out.get("events", []),
                         {"t_s": float(rng.uniform(lo, hi)), "event": "agent_crash", "id": uav}]
    return out


START_REDRAWS = 1000


def _separate_starts(vehicles: list[dict[str, Any]], nominal: Sequence[Mapping[str, Any]],
                     scenario: Scenario, seed: int) -> None:
    """Redraw the initial positions while two UAVs start closer than `d_safe_m`.

    Such a start is a violation before any control acts (a 3.9-sigma draw put two of
    turns.toml's UAVs 368 m apart at t = 0), so it certifies nothing about the method. The
    redraws come from a second stream of the run's seed, so every run whose first draw is
    separated keeps it. After START_REDRAWS tries the last draw stands and the run fails:
    a spread that cannot be flown is reported, not hidden.
    """
    d_safe = scenario.formation.d_safe_m
    sigma = scenario.montecarlo.position_sigma_m

    def separated() -> bool:
        d = pairwise_distances([v["north_m"] for v in vehicles], [v["east_m"] for v in vehicles])
        return bool(np.all(d[np.triu_indices(len(vehicles), 1)] >= d_safe))

    if len(vehicles) < 2 or separated():
        return
    retry = np.random.default_rng([int(seed), 1])
    for _ in range(START_REDRAWS):
        for v, v0 in zip(vehicles, nominal, strict=True):
            v["north_m"] = float(v0["north_m"]) + float(retry.normal(0.0, sigma))
            v["east_m"] = float(v0["east_m"]) + float(retry.normal(0.0, sigma))
        if separated():
            return


def clopper_pearson_upper(failures: int, runs: int, confidence: float = 0.95) -> float:
    """One-sided Clopper-Pearson upper bound on the per-run failure probability: the p at
    which seeing `failures` or fewer in `runs` has probability 1 - confidence (1 - alpha^(1/n)
    when none failed; 1 when all did)."""
    if runs <= 0:
        return 1.0
    if failures >= runs:
        return 1.0
    return float(beta.ppf(confidence, failures + 1, runs - failures))


def run_summary(run: int, seed: int, report: Mapping[str, Any]) -> dict[str, Any]:
    """One run's line of the certificate (`per_run`)."""
    s3 = next((tr["t_s"] for tr in report.get("fsm_timeline", []) if tr.get("to") == "S3"),
              None)
    line: dict[str, Any] = {"run": run, "seed": seed,
                            "min_separation_m": report.get("min_separation_m")}
    for key in CERTIFICATE_KINDS:
        line[key] = int(report.get(key, 0) or 0)
    line["tracking_error_max_m"] = report.get("tracking_error_m", {}).get("max")
    line["solve_ms_p50"] = report.get("solve_ms", {}).get("p50")
    line["s3_reached_s"] = s3
    line["failed"] = any(line[k] for k in CERTIFICATE_KINDS)
    return line


def _distribution(values: Sequence[float | None]) -> dict[str, float | None] | None:
    xs = np.array([float(v) for v in values if v is not None and math.isfinite(float(v))])
    if not len(xs):
        return None
    q = np.percentile(xs, [0, 5, 50, 95, 100])
    return {"min": float(q[0]), "p5": float(q[1]), "p50": float(q[2]), "p95": float(q[3]),
            "max": float(q[4]), "n": len(xs)}


def certificate(per_run: Sequence[Mapping[str, Any]], *, scenario: str, base_seed: int,
                errors: int = 0, confidence: float = 0.95) -> dict[str, Any]:
    """The certificate of a study: counts, the failure bound, distributions, the worst runs.

    `worst` lists the failed runs first, then the closest calls (smallest min separation),
    at most `WORST_KEPT`; its `replay` paths are filled in by the shell that wrote them.
    """
    runs = sorted(per_run, key=lambda r: r["run"])
    n = len(runs)
    failed = [r for r in runs if r["failed"]]
    by_kind = {name: sum(1 for r in runs if r[key]) for key, name in CERTIFICATE_KINDS.items()}
    worst = sorted(runs, key=lambda r: (not r["failed"], r["min_separation_m"]
                                        if r["min_separation_m"] is not None else math.inf))
    return {
        "scenario": scenario,
        "base_seed": base_seed,
        "runs": n,
        "failed_runs": len(failed),
        "errors": errors,
        "confidence": confidence,
        "failure_upper_95": clopper_pearson_upper(len(failed), n, confidence),
        "violations_by_kind": by_kind,
        "distributions": {
            key: _distribution([r.get(key) for r in runs])
            for key in ("min_separation_m", "tracking_error_max_m", "solve_ms_p50",
                        "s3_reached_s")
        },
        "per_run": [dict(r) for r in runs],
        "worst": [{"run": r["run"], "seed": r["seed"], "failed": r["failed"],
                   "min_separation_m": r["min_separation_m"]} for r in worst[:WORST_KEPT]],
    }
