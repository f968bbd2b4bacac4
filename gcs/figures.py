"""The paper's figures (Figs. 9-14) from a :class:`RunRecord`, as PNG files.

Matplotlib's object API with the Agg canvas: no pyplot, no global backend switch, safe in
threads and headless. Axis convention of the paper: x = east (km), y = north (km).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Polygon
from numpy.typing import NDArray

from formation_core.geometry import wrap_pi
from formation_core.jamming import radar_keys, radar_north_east
from formation_core.metrics import formation_timeline
from formation_core.plan import S4, S5, STATE_NAMES
from formation_core.record import RunRecord
from formation_core.scenario import Scenario

DPI = 120


def _new(width: float = 7.5, height: float = 4.5) -> tuple[Figure, Axes]:
    fig = Figure(figsize=(width, height), dpi=DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    return fig, ax


def _save(fig: Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path)
    return path


def _timeline_marks(ax: Axes, record: RunRecord) -> None:
    """Dotted vertical lines at the formation's FSM transitions, labelled at the top."""
    # labels alternate in height, so that close transitions stay legible
    for k, tr in enumerate(formation_timeline(record)):
        ax.axvline(tr.t_s, color="0.6", linestyle=":", linewidth=0.8)
        ax.annotate(
            f"{STATE_NAMES.get(tr.to_state, tr.to_state)}", (tr.t_s, 1.0),
            xycoords=("data", "axes fraction"), fontsize=7, color="0.4",
            xytext=(2, -9 - 8 * (k % 2)), textcoords="offset points",
        )


PHASE_COLOURS = {S4: "tab:orange", S5: "tab:cyan"}
PHASE_LABELS = {S4: "S4 reconfiguration", S5: "S5 avoidance"}


def phase_spans(record: RunRecord) -> list[tuple[int, float, float]]:
    """The formation's S4 and S5 phases as (state, start_s, end_s), from its timeline."""
    spans: list[tuple[int, float, float]] = []
    end = float(record.t_s[-1]) if len(record.t_s) else 0.0
    current, since = None, 0.0
    for tr in formation_timeline(record):
        if current in PHASE_COLOURS and tr.t_s > since:
            spans.append((current, since, tr.t_s))
        current, since = tr.to_state, tr.t_s
    if current in PHASE_COLOURS and end > since:
        spans.append((current, since, end))
    return spans


def _phase_shading(ax: Axes, record: RunRecord) -> None:
    """S4 and S5 phases as shaded bands behind a time plot (each labelled once)."""
    seen: set[int] = set()
    for state, t0, t1 in phase_spans(record):
        ax.axvspan(t0, t1, color=PHASE_COLOURS[state], alpha=0.12, linewidth=0,
                   label=None if state in seen else PHASE_LABELS[state])
        seen.add(state)


def _uav_index(record: RunRecord, uav: int | None) -> int:
    if uav is None:
        return 0
    hits = np.flatnonzero(record.ids == uav)
    if not len(hits):
        raise ValueError(f"UAV {uav} is not in the record (ids {record.ids.tolist()})")
    return int(hits[0])


def unwrap_deg(heading_rad: NDArray[np.float64]) -> NDArray[np.float64]:
    """Continuous heading in degrees (NaN gaps kept), shifted so its median is in [0, 360)."""
    h = np.asarray(heading_rad, float)
    out = np.full_like(h, np.nan)
    ok = np.isfinite(h)
    if ok.any():
        u = np.unwrap(h[ok])
        u -= 2 * math.pi * math.floor(float(np.median(u)) / (2 * math.pi))
        out[ok] = u
    return np.degrees(out)


def follow_deg(reference_deg: NDArray[np.float64], heading_rad: NDArray[np.float64]
               ) -> NDArray[np.float64]:
    """`heading_rad` in degrees on the branch nearest `reference_deg` (a command next to its
    response never sits 360 deg away)."""
    ref = np.radians(np.asarray(reference_deg, float))
    diff = wrap_pi(np.asarray(heading_rad, float) - ref)
    return np.degrees(ref + diff)


def map_figure(record: RunRecord, scenario: Scenario, path: Path) -> Path:
    """Fig. 9: threats, no-fly zones, the reference path and every UAV's track."""
    fig, ax = _new(7.5, 6.5)
    km = 1e-3
    for k, r in enumerate(scenario.ewr):
        ax.add_patch(Circle((r.east_m * km, r.north_m * km), r.range_m * km, fill=False,
                            color="tab:red", linestyle="--", label="EWR range" if k == 0 else None))
        ax.plot(r.east_m * km, r.north_m * km, marker="^", color="tab:red")
        ax.annotate(f"EWR{k + 1}", (r.east_m * km, r.north_m * km), fontsize=8,
                    xytext=(4, 4), textcoords="offset points")
    for k, r in enumerate(scenario.adr):
        ax.add_patch(Circle((r.east_m * km, r.north_m * km), r.range_m * km, fill=False,
                            color="tab:purple", linestyle="-.",
                            label="ADR range" if k == 0 else None))
        ax.plot(r.east_m * km, r.north_m * km, marker="s", color="tab:purple")
        ax.annotate(f"ADR{k + 1}", (r.east_m * km, r.north_m * km), fontsize=8,
                    xytext=(4, 4), textcoords="offset points")
    for k, z in enumerate(scenario.nfz):
        ax.add_patch(Circle((z.east_m * km, z.north_m * km), z.radius_m * km, color="0.5",
                            alpha=0.25, label="no-fly zone" if k == 0 else None))
        if z.polygon_m:
            ax.add_patch(Polygon([(e * km, n * km) for e, n in z.polygon_m], closed=True,
                                 fill=False, color="0.3", linewidth=1.0))
    if record.reference is not None:
        ref = np.asarray(record.reference)
        ax.plot(ref[:, 1] * km, ref[:, 0] * km, color="black", linestyle="--", linewidth=1.0,
                label="reference")
    t = record.t_s
    seen: set[int] = set()
    for state, t0, t1 in phase_spans(record):  # S4/S5 stretches of every track, underlaid
        k = (t >= t0) & (t <= t1)
        for j in range(len(record.ids)):
            n, e = record.states[k, j, 0], record.states[k, j, 1]
            ax.plot(e * km, n * km, color=PHASE_COLOURS[state], linewidth=5.0, alpha=0.3,
                    solid_capstyle="round",
                    label=None if state in seen or j else PHASE_LABELS[state])
        seen.add(state)
    for j, vid in enumerate(record.ids):
        n, e = record.states[:, j, 0], record.states[:, j, 1]
        ok = np.isfinite(n) & np.isfinite(e)
        if not ok.any():
            continue
        (line,) = ax.plot(e[ok] * km, n[ok] * km, linewidth=1.2, label=f"UAV{vid}")
        first = int(np.flatnonzero(ok)[0])
        ax.plot(e[first] * km, n[first] * km, marker="o", color=line.get_color(),
                markerfacecolor="white")
    _jammer_marks(ax, record, scenario, km)
    ax.set_xlabel("east (km)")
    ax.set_ylabel("north (km)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    ax.set_title("Formation tracks (o = start)")
    return _save(fig, path)


def _jammer_marks(ax: Axes, record: RunRecord, scenario: Scenario, km: float,
                  every_s: float = 20.0) -> None:
    """Each jammer: a star where its task starts and a thin line to its radar every
    `every_s` of the task (the jamming beam), labelled "UAVj jams EWR1"."""
    colours = {"ewr": "tab:red", "adr": "tab:purple"}
    col = {int(v): c for c, v in enumerate(record.ids)}
    for r, key in enumerate(radar_keys(scenario)):
        jam = record.jammer[:, r] if record.jammer.shape[1] > r else np.zeros(0, int)
        rn, re = radar_north_east(scenario, key)
        last_t, current = -math.inf, 0
        for k, jid in enumerate(jam):
            jid = int(jid)
            if jid == 0 or jid not in col:
                current = 0
                continue
            n, e = record.states[k, col[jid], 0], record.states[k, col[jid], 1]
            if not (np.isfinite(n) and np.isfinite(e)):
                continue
            name = f"{key[:3].upper()}{int(key[3:]) + 1}"
            if jid != current:
                ax.plot(e * km, n * km, marker="*", markersize=12, color=colours[key[:3]],
                        markeredgecolor="black", linestyle="none")
                ax.annotate(f"UAV{jid} jams {name}", (e * km, n * km), fontsize=7,
                            xytext=(6, -10), textcoords="offset points")
                current, last_t = jid, -math.inf
            if record.t_s[k] - last_t >= every_s:
                ax.plot([e * km, re * km], [n * km, rn * km], color=colours[key[:3]],
                        linewidth=0.6, alpha=0.5, linestyle=":")
                last_t = float(record.t_s[k])


def command_figures(record: RunRecord, out_dir: Path, uav: int | None) -> list[Path]:
    """Figs. 10-11: speed and heading command vs response of one UAV."""
    j = _uav_index(record, uav)
    vid = int(record.ids[j]) if len(record.ids) else 0
    t = record.t_s
    fig, ax = _new()
    ax.plot(t, record.commands[:, j, 0], label="command", drawstyle="steps-post")
    ax.plot(t, record.states[:, j, 2], label="response")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("speed (m/s)")
    ax.set_title(f"UAV{vid} speed: command and response")
    ax.grid(True, alpha=0.3)
    _phase_shading(ax, record)
    ax.legend(fontsize=8)
    _timeline_marks(ax, record)
    speed = _save(fig, out_dir / "speed_cmd.png")

    fig, ax = _new()
    resp = unwrap_deg(record.states[:, j, 3])
    cmd = follow_deg(resp, record.commands[:, j, 1])
    missing = ~np.isfinite(resp)
    if missing.any():  # no response sample to follow: unwrap the command on its own
        cmd[missing] = unwrap_deg(record.commands[:, j, 1])[missing]
    ax.plot(t, cmd, label="command", drawstyle="steps-post")
    ax.plot(t, resp, label="response")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("heading (deg, clockwise from north)")
    ax.set_title(f"UAV{vid} heading: command and response")
    ax.grid(True, alpha=0.3)
    _phase_shading(ax, record)
    ax.legend(fontsize=8)
    _timeline_marks(ax, record)
    heading = _save(fig, out_dir / "heading_cmd.png")
    return [speed, heading]


def tracking_errors(record: RunRecord) -> NDArray[np.float64]:
    """(T, n) distance from each UAV to its desired slot position (NaN when unknown)."""
    d = record.states[:, :, :2] - record.desired[:, :, :2]
    return np.hypot(d[..., 0], d[..., 1])


def tracking_figure(record: RunRecord, path: Path) -> Path:
    """Fig. 12: distance to the desired slot position over time, per UAV."""
    fig, ax = _new()
    err = tracking_errors(record)
    any_data = False
    for j, vid in enumerate(record.ids):
        if np.isfinite(err[:, j]).any():
            ax.plot(record.t_s, err[:, j], label=f"UAV{vid}")
            any_data = True
    if not any_data:
        ax.text(0.5, 0.5, "desired slot positions not recorded", ha="center", va="center",
                transform=ax.transAxes, color="0.4")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance to desired position (m)")
    ax.set_title("Tracking deviation")
    ax.grid(True, alpha=0.3)
    if any_data:
        ax.legend(fontsize=8)
    _timeline_marks(ax, record)
    return _save(fig, path)


def pair_distances(record: RunRecord) -> dict[tuple[int, int], NDArray[np.float64]]:
    """{(id_a, id_b): (T,) distance} for every pair, NaN where either is not alive."""
    out = {}
    n = len(record.ids)
    for a in range(n):
        for b in range(a + 1, n):
            d = np.hypot(record.states[:, a, 0] - record.states[:, b, 0],
                         record.states[:, a, 1] - record.states[:, b, 1])
            d = np.where(record.alive[:, a] & record.alive[:, b], d, np.nan)
            out[(int(record.ids[a]), int(record.ids[b]))] = d
    return out


def distances_figure(record: RunRecord, scenario: Scenario, path: Path) -> Path:
    """Fig. 13: every pairwise distance with d_safe and d_com."""
    fig, ax = _new(7.5, 5.0)
    for (a, b), d in pair_distances(record).items():
        ax.plot(record.t_s, d, linewidth=1.0, label=f"UAV{a}-UAV{b}")
    ax.axhline(scenario.formation.d_safe_m, color="tab:red", linestyle="--",
               label=f"d_safe {scenario.formation.d_safe_m:.0f} m")
    ax.axhline(scenario.formation.d_com_m, color="tab:blue", linestyle="--",
               label=f"d_com {scenario.formation.d_com_m:.0f} m")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance (m)")
    ax.set_title("Pairwise distances")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=6, ncol=3, loc="best")
    _timeline_marks(ax, record)
    return _save(fig, path)


def convergence_figure(record: RunRecord, path: Path) -> Path:
    """Fig. 14: best cost per iteration of each optimiser (log scale)."""
    fig, ax = _new()
    for name, trace in record.traces.items():
        y = np.asarray(trace, float)
        ax.plot(np.arange(1, len(y) + 1), y, label=name.upper())
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("best cost")
    ax.set_title("Optimiser convergence")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def render_figures(record: RunRecord, scenario: Scenario, out_dir: Path,
                   uav_for_commands: int | None = None) -> list[Path]:
    """Write map, speed_cmd, heading_cmd, tracking, distances (and convergence) PNGs.

    `uav_for_commands` selects the UAV of Figs. 10-11 (default: the first id, UAV1 in the
    paper). Returns the paths written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [map_figure(record, scenario, out / "map.png")]
    paths += command_figures(record, out, uav_for_commands)
    paths.append(tracking_figure(record, out / "tracking.png"))
    paths.append(distances_figure(record, scenario, out / "distances.png"))
    if record.traces:
        paths.append(convergence_figure(record, out / "convergence.png"))
    return paths
