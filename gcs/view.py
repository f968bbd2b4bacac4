"""Rich rendering of the :class:`~gcs.model.GcsModel`: one table, a formation line, texts.

`render` builds a renderable for `rich.live.Live`; `render_text` renders the same thing
off-screen to a plain string (tests, logs, `--snapshot`-style checks).
"""

from __future__ import annotations

import io
import time

from rich.console import Console, Group
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from gcs.model import SEVERITY_NAMES, GcsModel, UavRow

FSM_STYLE = {1: "white", 2: "yellow", 3: "bold green", 4: "cyan", 5: "magenta"}
FSM_LABEL = {1: "S1 free", 2: "S2 forming", 3: "S3 keeping", 4: "S4 reconf", 5: "S5 avoid"}
LINK_STYLE = {"OK": "green", "STALE": "yellow", "LOST": "bold red", "NONE": "dim"}
VEHICLE_MODES = {7: "HOLD", 15: "GUIDED", 9: "FAILSAFE"}  # docs/WIRE.md, vehicle custom_mode


def _num(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def _fsm_cell(row: UavRow) -> Text:
    if row.fsm_state is None:
        return Text("-", style="dim")
    label = FSM_LABEL.get(row.fsm_state, f"S{row.fsm_state}")
    return Text(label, style=FSM_STYLE.get(row.fsm_state, ""))


def _mode_cell(mode: int | None) -> Text:
    if mode is None:
        return Text("-", style="dim")
    name = VEHICLE_MODES.get(mode, str(mode))
    return Text(name, style="bold red" if name == "FAILSAFE" else "")


def _setpoint(row: UavRow) -> str:
    if row.setpoint_speed_mps is None:
        return "-"
    hdg = _num(row.setpoint_heading_deg, ".0f")
    return f"{row.setpoint_speed_mps:.0f} m/s {hdg}° ({row.setpoint_source})"


def uav_table(model: GcsModel, now_s: float) -> Table:
    table = Table(title=None, expand=False, pad_edge=False)
    for name, justify in (
        ("UAV", "right"), ("FSM", "left"), ("mode", "left"), ("role", "left"), ("slot", "right"),
        ("north km", "right"), ("east km", "right"), ("speed m/s", "right"),
        ("hdg °", "right"), ("setpoint", "left"), ("HB age s", "right"),
        ("link", "left"), ("agent", "left"), ("t sim s", "right"),
    ):
        table.add_column(name, justify=justify, no_wrap=True)
    for r in model.rows(now_s):
        table.add_row(
            str(r.id),
            _fsm_cell(r),
            _mode_cell(r.vehicle_mode),
            r.role_text,
            _num(r.slot, "d"),
            _num(None if r.north_m is None else r.north_m / 1000, ".2f"),
            _num(None if r.east_m is None else r.east_m / 1000, ".2f"),
            _num(r.speed_mps, ".0f"),
            _num(r.heading_deg, ".0f"),
            _setpoint(r),
            _num(r.heartbeat_age_s, ".1f"),
            Text(r.link, style=LINK_STYLE.get(r.link, "")),
            Text(r.agent_link, style=LINK_STYLE.get(r.agent_link, "")),
            _num(r.sim_time_s, ".1f"),
        )
    return table


def formation_line(model: GcsModel, now_s: float) -> Text:
    f = model.formation(now_s)
    t = Text()
    if f.min_separation_m is None:
        t.append(f"formation: {f.n} UAV(s) with a position, no pair to measure", style="dim")
        return t
    ok = "bold red" if f.separation_alarm else "green"
    t.append(f"min separation {f.min_separation_m:.0f} m (UAV{f.min_pair[0]}-UAV{f.min_pair[1]})",
             style=ok)
    if f.d_safe_m is not None:
        t.append(f" vs d_safe {f.d_safe_m:.0f} m")
    t.append("   ")
    t.append(f"max pair {f.max_pair_distance_m:.0f} m (UAV{f.max_pair[0]}-UAV{f.max_pair[1]})",
             style="bold red" if f.comm_alarm else "green")
    if f.d_com_m is not None:
        t.append(f" vs d_com {f.d_com_m:.0f} m, links {'connected' if f.connected else 'SPLIT'}"
                 f" ({f.comm})")
    for a in f.alarms:
        t.append(f"\nALARM {a}", style="bold red")
    return t


def status_lines(model: GcsModel) -> Text:
    t = Text()
    lines = list(model.statustexts)
    if not lines:
        t.append("no STATUSTEXT yet", style="dim")
    for k, s in enumerate(lines):
        if k:
            t.append("\n")
        sev = SEVERITY_NAMES.get(s.severity, str(s.severity))
        style = "red" if s.severity <= 3 else ("yellow" if s.severity == 4 else "")
        t.append(f"[{s.sysid}/{s.compid}] {sev:<6} {s.text}", style=style)
    return t


def render(model: GcsModel, now_s: float, header: str = "") -> Group:
    gcs = ", ".join(f"{s}/{c}" for (s, c), t in sorted(model.other_gcs.items())
                    if now_s - t <= model.lost_s)
    title = Text(header or "formation-sitl gcs", style="bold")
    title.append(f"   {len(model.uav_ids())} UAV(s), {model.messages} msgs")
    if gcs:
        title.append(f", GCS heard: {gcs}")
    return Group(
        title,
        uav_table(model, now_s),
        formation_line(model, now_s),
        Panel(status_lines(model), title="recent STATUSTEXT", title_align="left"),
    )


def render_text(model: GcsModel, now_s: float | None = None, width: int = 160,
                header: str = "") -> str:
    """Render off-screen to plain text (no colour codes)."""
    buf = io.StringIO()
    console = Console(file=buf, width=width, color_system=None, record=True,
                      force_terminal=False, legacy_windows=False)
    console.print(render(model, time.monotonic() if now_s is None else now_s, header))
    return buf.getvalue()
