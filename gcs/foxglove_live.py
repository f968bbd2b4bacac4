"""`gcs --foxglove HOST:PORT`: the ground station's live picture over the Foxglove WebSocket
protocol (foxglove-sdk's own server), the topics of `run.mcap` (wire/foxglove_topics.py).

Built from what the station hears (its live model: positions, the agents' named values,
PLAN and HEARD arrays, STATUSTEXTs), so it works for processes started by hand and across
hosts. One sample per control step the formation's simulated clock reaches (a loaded host
may skip steps: each sample is the newest); log times and the server's time (its `time`
capability, `broadcast_time`) are simulated.

Never in the run's way: the SDK's server runs in its own thread (a Rust runtime); `log`
only encodes and queues a message for each subscribed client, and a client's queue holds
`BACKLOG` messages, the oldest dropped when it is full (a stalled client loses data, the
station never waits). A client that stops reading its control messages is disconnected.
"""

from __future__ import annotations

import math
from typing import Any

import foxglove
from foxglove.websocket import Capability

from formation_core.jamming import radar_keys
from formation_core.record import Transition
from formation_core.scenario import Scenario
from gcs.livemap import live_timeline
from gcs.model import GcsModel, ModelEvent
from wire.foxglove_topics import (
    LogLine,
    Publisher,
    Sample,
    Scene,
    UavSample,
    formation_log_line,
    links_within,
)
from wire.telemetry import format_fsm_text

__all__ = ["BACKLOG", "FoxgloveLive"]

BACKLOG = 1024  # messages queued per client (the SDK's default, stated)


def _nan(x: float | None) -> float:
    return math.nan if x is None else float(x)


class FoxgloveLive:
    """The server and the station's samples; `publish` after each station step."""

    def __init__(self, host: str, port: int, scenario: Scenario) -> None:
        self.scenario = scenario
        self.context = foxglove.Context()  # its own: never mixed with an MCAP in-process
        self.server = foxglove.start_server(
            name=f"formation-sitl {scenario.name}", host=host, port=port,
            capabilities=[Capability.Time], context=self.context,
            message_backlog_size=BACKLOG)
        self.host = host
        self.publisher = Publisher(Scene.of(scenario), self.context)
        self._radars = radar_keys(scenario)
        self._step = -1
        self._transitions = 0
        self._timeline = 0
        self._texts: list[LogLine] = []
        self.samples = 0

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.server.port}"

    def close(self) -> None:
        self.server.stop()

    def note(self, events: list[ModelEvent], model: GcsModel) -> None:
        """Keep the STATUSTEXTs that are no FSM transition for the next sample's /log."""
        texts = [e for e in events if e.kind == "statustext"]
        if not texts:  # the common case: no look at the rows on every station step
            return
        t = self._sim_time(model) or 0.0
        self._texts += [LogLine(t, f"uav{e.uav}", e.text, "info") for e in texts]

    def publish(self, model: GcsModel, now_s: float) -> bool:
        """A sample when the formation's clock reached a new control step; whether one
        went out."""
        t_sim = self._sim_time(model)
        if t_sim is None:
            return False
        dt = self.scenario.dt_s
        step = math.floor(t_sim / dt + 1e-6)
        if step <= self._step:
            return False
        self._step = step
        sample = self.sample(model, now_s, step * dt)
        t_ns = round(sample.t_s * 1e9)
        self.server.broadcast_time(t_ns)
        self.publisher.log(sample)
        self.samples += 1
        return True

    @staticmethod
    def _sim_time(model: GcsModel) -> float | None:
        times = [u.sim_time_s for u in model.rows(0.0) if u.sim_time_s is not None]
        return max(times) if times else None

    def sample(self, model: GcsModel, now_s: float, t_s: float) -> Sample:
        """What the station knows now, as the sample at simulated time `t_s`."""
        uavs, heard, roles = [], {}, {}
        reference = None
        for row in model.rows(now_s):
            plan, hears, values = model.map_data(row.id)
            alive = row.link != "LOST" and row.north_m is not None
            heard[row.id] = set(hears)
            roles[row.id] = row.role
            uavs.append(UavSample(
                id=row.id, alive=alive, north_m=_nan(row.north_m), east_m=_nan(row.east_m),
                speed_mps=_nan(row.speed_mps),
                heading_rad=math.radians(_nan(row.heading_deg)),
                speed_cmd_mps=_nan(values.get("VCMD")),
                heading_cmd_rad=math.radians(_nan(values.get("HDGCMD"))),
                desired_north_m=_nan(values.get("DES_N")),
                desired_east_m=_nan(values.get("DES_E")),
                fsm=row.fsm_state or 0, plan=list(plan) if alive else [],
                formation_cost=_nan(values.get("FCOST")),
                solve_ms=_nan(values.get("SOLVE_MS")), role=row.role_text))
            if reference is None and "REF_N" in values and "REF_E" in values:
                reference = (values["REF_N"], values["REF_E"])
        jammers = [(key, uid) for uid, role in roles.items() for k, key in
                   enumerate(self._radars) if role and role >> k & 1]

        def held(a: int, b: int) -> bool:
            return b in heard.get(a, ()) or a in heard.get(b, ())

        timeline = live_timeline(model)
        fsm = timeline[-1].to_state if timeline else 1
        return Sample(t_s=t_s, uavs=uavs, reference=reference, jammers=jammers,
                      links=links_within(uavs, self.scenario.formation.d_com_m, held),
                      fsm=fsm, logs=self._new_logs(model, timeline))

    def _new_logs(self, model: GcsModel, timeline: list[Transition]) -> list[LogLine]:
        """The transitions and texts heard since the last sample, as run.mcap's /log."""
        out = [LogLine(tr.t_s, f"uav{tr.uav}", format_fsm_text(
            tr.from_state, tr.to_state, tr.event, tr.t_s))
            for tr in model.transitions[self._transitions:]]
        self._transitions = len(model.transitions)
        out += [formation_log_line(tr) for tr in timeline[self._timeline:]]
        self._timeline = len(timeline)
        out += self._texts
        self._texts = []
        return out

    def status(self) -> dict[str, Any]:
        return {"url": self.url, "samples": self.samples}
