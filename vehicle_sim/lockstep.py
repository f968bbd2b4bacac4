"""Vehicles under the lockstep clock (wire/lockstep.py, docs/SITL.md "Lockstep").

A vehicle integrates exactly the steps it is released for: on tick k it sends every stream
sample due up to t_k (each with the state at its own time), integrates to t_k, sends its
agent the step sample (LOCAL_POSITION_NED at t_k) and tells the clock it is there; once it
has applied the setpoint its agent stamped with t_k it tells the clock again. Its MAVLink face
is unchanged; `time_boot_ms` is simulated time. :class:`LockstepFleet` is that logic for the
vehicles of one process (pure: the clock messages go to a callback); :func:`run_lockstep` is
the process loop over UDP and zenoh; `sim` drives a LockstepFleet in memory.
"""

from __future__ import annotations

import contextlib
import gc
import selectors
import time
from collections.abc import Callable, Sequence
from typing import Any

import zenoh

from vehicle_sim.host import API, DueQueue, VehicleNode, catch_up
from vehicle_sim.messages import FAILSAFE, mavlink, telemetry
from wire.cells import NO_CELLS, CellGrid
from wire.keys import clock_alive_key, tick_key, vehicle_alive_key, vehicle_step_key
from wire.link import WakePipe
from wire.lockstep import Order, Tick, TickBox, VehicleStep, encode
from wire.session import client_config, put_undeclared, undeclare_all

__all__ = ["ClockLink", "LockstepFleet", "run_lockstep"]

MAX_BATCH = 64
CLOCK_GONE_GRACE_S = 30.0  # wall
STEP_SAMPLE = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED


class LockstepFleet:
    """The vehicles of one process, released one control step at a time."""

    def __init__(self, nodes: Sequence[VehicleNode],
                 publish: Callable[[VehicleStep], None]) -> None:
        self.nodes = list(nodes)
        self.queue = DueQueue(self.nodes)
        self.publish = publish
        self.k = -1
        self.t_s = 0.0
        self.applied = {n.sysid: -1 for n in self.nodes}
        self.ended = False
        # each vehicle's last word on its last two steps: put again on the clock's request
        # (Tick.resend: a router outage or a clock restart may have lost them in flight)
        self._said: dict[int, dict[int, VehicleStep]] = {n.sysid: {} for n in self.nodes}
        self.resend = 0
        # uploads accepted since the step's first report go with every report of the step
        # after (the clock keeps a step's last); each goes with one step only
        self._orders: dict[int, tuple[int, tuple[Order, ...]]] = {}

    def release(self, tick: Tick) -> None:
        """Step `tick.k`: streams and plants up to t_k, the step sample, the status."""
        self.k, self.t_s = tick.k, tick.t_s
        catch_up(self.nodes, self.queue, tick.t_s)
        for node in self.nodes:
            ap = node.autopilot
            if len(node.links) > API:
                node.send_on(API, telemetry(STEP_SAMPLE, ap.snapshot()))
            self._status(node)
        self.ended = tick.end

    def on_datagrams(self, node: VehicleNode, li: int,
                     datagrams: Sequence[tuple[bytes, tuple[str, int]]]) -> None:
        for data, addr in datagrams:
            node.on_datagram(li, data, addr, self.t_s)
        self.queue.update(self.nodes.index(node))
        ap = node.autopilot
        if (self.k >= 0 and self.applied[node.sysid] < self.k
                and ap.setpoint_stamp_ms == round(self.t_s * 1000)):
            self.applied[node.sysid] = self.k
            self._status(node)

    def _status(self, node: VehicleNode) -> None:
        ap = node.autopilot
        loiter = None
        if ap.mode == FAILSAFE and ap.loiter is not None:
            cn, ce, radius, _ = ap.loiter  # radius signed: negative is counter-clockwise
            loiter = (cn, ce, radius * ap.loiter_direction)
        k, orders = self._orders.get(node.sysid, (self.k, ()))
        if k != self.k:
            orders = ()
        for t, rows in ap.mission.take_orders():  # one of each type a step, the newest
            orders = (*(o for o in orders if o[1] != t), (node.sysid, t, rows))
        self._orders[node.sysid] = (self.k, orders)
        step = VehicleStep(uav=node.sysid, k=self.k,
                           state=tuple(map(float, ap.state)),  # type: ignore[arg-type]
                           applied=self.applied[node.sysid], mode=ap.mode,
                           t_s=self.t_s, loiter=loiter, orders=orders)
        said = self._said[node.sysid]
        said[self.k] = step
        for k in [k for k in said if k < self.k - 1]:
            del said[k]
        self.publish(step)

    def say_again(self, resend: int) -> int:
        """Put each vehicle's last word on its last two steps again, once per request
        (`resend`, the ticks' Tick.resend); how many messages went."""
        if resend == self.resend:
            return 0
        self.resend = resend
        steps = [said[k] for said in self._said.values() for k in sorted(said)]
        for step in steps:
            self.publish(step)
        return len(steps)


class ClockLink:
    """The vehicles' zenoh session: ticks in, VehicleStep out, a liveliness token each."""

    def __init__(self, connect: Sequence[str], formation_id: str, ids: Sequence[int],
                 config_file: str | None = None, grid: CellGrid = NO_CELLS) -> None:
        self.ticks = TickBox()
        self._fid, self._grid = formation_id, grid
        self.clock_seen = self.clock_gone = False
        self.clock_gone_at: float | None = None  # monotonic s
        self._wake = WakePipe()
        self.session = zenoh.open(client_config(connect, config_file))
        self._entities: list[Any] = []
        try:
            self._entities.append(self.session.declare_subscriber(
                tick_key(formation_id), self._on_tick))
            live = self.session.liveliness()
            self._entities.append(live.declare_subscriber(
                clock_alive_key(formation_id), self._on_clock, history=True))
            self._entities.extend(live.declare_token(vehicle_alive_key(formation_id, i))
                                  for i in ids)
        except BaseException:
            self.close()
            raise

    @property
    def wake_fd(self) -> int:
        return self._wake.fileno()

    def _on_clock(self, sample: zenoh.Sample) -> None:
        self.clock_seen = True
        self.clock_gone = sample.kind != zenoh.SampleKind.PUT
        self.clock_gone_at = time.monotonic() if self.clock_gone else None
        self._wake.set()

    def _on_tick(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(Exception):  # a bad payload never takes the vehicle down
            self.ticks.add_bytes(sample.payload.to_bytes())
        self._wake.set()

    def clear_wake(self) -> None:
        self._wake.clear()

    def publish(self, step: VehicleStep) -> None:
        """On the key of the cell the vehicle is in (wire/cells.py: agents hear nearby
        cells only; the clock hears every cell)."""
        key = vehicle_step_key(self._fid, step.uav,
                               self._grid.cell(step.state[0], step.state[1]))
        put_undeclared(self.session, key, encode(step))  # its subscribers change
        self.ticks.counters["reports"] += 1

    def close(self) -> None:
        undeclare_all(reversed(self._entities))
        self._entities = []
        self.session.close()
        self._wake.close()


def run_lockstep(nodes: Sequence[VehicleNode], clock: ClockLink,
                 should_stop: Callable[[], bool] = lambda: False) -> float:
    """Serve `nodes` tick by tick until the clock's last tick or `should_stop()`; returns the
    final simulated time. Between ticks only datagrams are handled, at the step's time."""
    gc.freeze()
    fleet = LockstepFleet(nodes, clock.publish)
    sel = selectors.DefaultSelector()
    sel.register(clock.wake_fd, selectors.EVENT_READ, None)
    for node in nodes:
        for li, link in enumerate(node.links):
            sel.register(link.sock, selectors.EVENT_READ, (node, li))
    def over() -> bool:
        """After the last tick the vehicles stay (MAVLink up, state final) until the clock
        says the record is whole (Tick.done); a clock gone without saying so (it died at
        the end, or a router outage took its token) may come back: CLOCK_GONE_GRACE_S."""
        gone = clock.clock_gone_at
        return fleet.ended and (clock.ticks.done or (
            gone is not None and time.monotonic() - gone > CLOCK_GONE_GRACE_S))

    try:
        while not should_stop() and not over():
            if fleet.say_again(clock.ticks.resend):
                clock.ticks.counters["resends"] += 1
            tick = clock.ticks.tick(fleet.k + 1)
            if tick is not None:
                fleet.release(tick)
                continue
            for key, _ in sel.select(0.2):
                if key.data is None:
                    clock.clear_wake()
                    continue
                node, li = key.data
                fleet.on_datagrams(node, li, node.links[li].recv_batch(MAX_BATCH))
    finally:
        sel.close()
    return fleet.t_s
