"""`up`'s view of a lockstep run: the clock's ticks, shown as they come.

It joins the mesh read-only (a zenoh client of the same router) and follows the tick key:
simulated time, progress and, per UAV, the FSM state and how many plans it used in the last
step. In a terminal it is a live table (rich); otherwise one progress line every tenth of
the run, so that logs and CI show that the run moves.
"""

from __future__ import annotations

import contextlib
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

from formation_core.plan import STATE_NAMES
from formation_core.scenario import Scenario
from wire.keys import tick_key
from wire.lockstep import Tick, decode_tick
from wire.session import client_config

__all__ = ["LiveView"]


class LiveView:
    def __init__(self, scenario: Scenario, endpoints: Sequence[str], *, live: bool,
                 formation_id: str | None = None, config_file: Path | None = None) -> None:
        """`config_file`: a zenoh config (the run's observer certificate, wire/mesh_keys.py)."""
        self.scenario = scenario
        self.steps = scenario.steps
        self._lock = threading.Lock()
        self._latest: Tick | None = None
        self._printed = -1
        self._live: Any = None
        self._session: zenoh.Session | None = None
        self._sub: Any = None
        try:
            self._session = zenoh.open(client_config(list(endpoints), config_file))
            self._sub = self._session.declare_subscriber(
                tick_key(formation_id or scenario.name), self._on_tick)
        except Exception as exc:  # the view is a convenience: never stop the run for it
            print(f"formation-sitl up: no live view ({str(exc).splitlines()[0]})",
                  file=sys.stderr)
        if live and self._session is not None:
            from rich.live import Live

            self._live = Live(self._render(), refresh_per_second=4, transient=False)
            self._live.start()

    def _on_tick(self, sample: zenoh.Sample) -> None:
        """The newest step seen (ticks may be missed: a router outage loses some)."""
        with contextlib.suppress(Exception):
            tick = decode_tick(sample.payload.to_bytes())
            with self._lock:
                if self._latest is None or tick.k >= self._latest.k:
                    self._latest = tick

    def linked(self) -> bool:
        """Whether the view's session has its router now (True without a session)."""
        session = self._session
        return session is None or any(True for _ in session.info.routers_zid())

    @property
    def latest(self) -> Tick | None:
        with self._lock:
            return self._latest

    def _render(self) -> Any:
        from rich.table import Table

        tick = self.latest
        k = tick.k if tick is not None else 0
        table = Table(title=f"{self.scenario.name}: t = {k * self.scenario.dt_s:.0f} / "
                            f"{self.scenario.duration_s:.0f} s simulated "
                            f"({100 * k / max(self.steps, 1):.0f} %)  lockstep", min_width=64)
        for col in ("UAV", "FSM", "link", "plans heard"):
            table.add_column(col)
        view = {i: (fsm, heard) for i, fsm, heard in (tick.view if tick else ())}
        alive = set(tick.alive) if tick else set(self.scenario.ids)
        for i in self.scenario.ids:
            fsm, heard = view.get(i, (0, 0))
            table.add_row(f"UAV{i}", STATE_NAMES.get(fsm, "-"),
                          "up" if i in alive else "GONE", str(heard) if i in view else "-")
        return table

    def line(self, tick: Tick) -> str:
        states = " ".join(f"UAV{i} {STATE_NAMES.get(f, '-')}" for i, f, _ in tick.view)
        gone = sorted(set(self.scenario.ids) - set(tick.alive))
        return (f"formation-sitl up: t = {tick.t_s:.0f}/{self.scenario.duration_s:.0f} s  "
                f"{states}" + (f"  gone: {gone}" if gone else ""))

    def refresh(self) -> None:
        tick = self.latest
        if tick is None:
            return
        if self._live is not None:
            self._live.update(self._render())
            return
        tenth = max(1, self.steps // 10)
        if tick.k // tenth > self._printed:
            self._printed = tick.k // tenth
            print(self.line(tick), flush=True)

    def close(self) -> None:
        if self._live is not None:
            self._live.update(self._render())
            self._live.stop()
            self._live = None
        if self._sub is not None:
            with contextlib.suppress(zenoh.ZError):
                self._sub.undeclare()
        if self._session is not None:
            self._session.close()
            self._session = None
