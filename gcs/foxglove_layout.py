"""The Foxglove layout shipped with the package (gcs/static/foxglove-layout.json): a map, a
3D view, the plots and an FSM panel over the topics of wire/foxglove_topics.py.

Built with foxglove-sdk's own layout model (`foxglove.layouts`). The shipped file is the
paper scenario's (UAVs 1-5); `python -m gcs.foxglove_layout SCENARIO [OUT]` writes the one of
another scenario's UAVs (tests/test_foxglove.py holds the shipped file to this generator).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import foxglove.layouts as fl

from formation_core.scenario import load_scenario
from wire.foxglove_topics import (
    FIX,
    FORMATION,
    LEADER,
    LOG,
    MAP,
    PLAN,
    SCENE,
    SOLVE,
    STATUS,
    THREATS,
)

__all__ = ["LAYOUT_FILE", "layout", "layout_json", "main"]

LAYOUT_FILE = Path(__file__).resolve().parent / "static" / "foxglove-layout.json"
FOCUS_UAV = 3  # the plots of one UAV: commanded against flown


def _plot(title: str, series: list[tuple[str, str]]) -> fl.PlotPanel:
    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=path, label=label) for path, label in series],
        show_legend=True, is_synced=True, x_axis_val="timestamp"))


def layout(ids: Sequence[int]) -> fl.Layout:
    """The layout for a run of UAVs `ids`."""
    focus = FOCUS_UAV if FOCUS_UAV in ids else ids[0]
    st = STATUS.format(id=focus)
    fixes = [FIX.format(id=i) for i in ids]
    map_panel = fl.MapPanel(title="formation", config=fl.MapConfig(
        follow_topic=fixes[0], layer="map",
        topic_config={t: fl.MapTopicSettings(history_mode="previous", show_heading=True)
                      for t in [*fixes, LEADER]} | {MAP: fl.MapTopicSettings(
                          history_mode="none")}))
    three_d = fl.ThreeDeePanel(title="3D (map frame, ENU metres)", config=fl.ThreeDeeConfig(
        follow_tf="map", topics={t: fl.BaseRendererSceneUpdateTopicSettings(visible=True)
                                 for t in [*(PLAN.format(id=i) for i in ids), SCENE,
                                           THREATS]}))
    fsm = fl.StateTransitionsPanel(title="FSM states", config=fl.StateTransitionsConfig(
        is_synced=True, paths=[fl.StateTransitionsSeries(value=f"{FORMATION}.fsm",
                                                         label="formation")]
        + [fl.StateTransitionsSeries(value=f"{STATUS.format(id=i)}.fsm", label=f"UAV{i}")
           for i in ids]))
    plots = [
        _plot(f"UAV{focus} speed (m/s)", [(f"{st}.speed_cmd_mps", "commanded"),
                                          (f"{st}.speed_mps", "flown")]),
        _plot(f"UAV{focus} heading (deg)", [(f"{st}.heading_cmd_deg", "commanded"),
                                            (f"{st}.heading_deg", "flown")]),
        _plot("tracking error (m)", [(f"{STATUS.format(id=i)}.tracking_error_m", f"UAV{i}")
                                     for i in ids]),
        _plot("formation cost (16)", [(f"{FORMATION}.formation_cost", "formation")]),
        _plot("solve time (ms, wall)", [(f"{SOLVE.format(id=i)}.solve_ms", f"UAV{i}")
                                        for i in ids]),
    ]
    log = fl.LogPanel(title="FSM transitions and status texts",
                      config=fl.LogConfig(topic_to_render=LOG))
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=p) for p in [*plots, fsm]])
    left = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=2, content=map_panel), fl.SplitItem(content=three_d),
        fl.SplitItem(content=log)])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=1, content=left), fl.SplitItem(proportion=1, content=right)]))


def layout_json(ids: Sequence[int]) -> str:
    return layout(ids).to_json() + "\n"


def main(argv: Sequence[str]) -> int:
    if not 1 <= len(argv) <= 2:
        print("usage: python -m gcs.foxglove_layout SCENARIO [OUT]", file=sys.stderr)
        return 2
    text = layout_json(load_scenario(Path(argv[0])).ids)
    if len(argv) == 2:
        Path(argv[1]).write_text(text, encoding="utf-8")
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
