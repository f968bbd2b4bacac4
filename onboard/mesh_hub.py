"""One zenoh session per agent process, shared by the meshes of the agents it hosts.

A :class:`MeshHub` owns the session. For its meshes it subscribes to the plan (and, in
lockstep, the vehicle-broadcast) keys of the cells some mesh hears (wire/cells.py; one
subscriber per cell, declared as the meshes move and undeclared when none hears it any
more), the formation's liveliness tokens and the clock's ticks; each sample is decoded
once and handed in memory to the meshes that hear it (:func:`onboard.mesh.route_plan`). A
plan one of its agents puts goes to zenoh and, in memory, to its other agents (zenoh does
not hand a session its own samples back: the subscriptions are REMOTE). Each mesh keeps its
own checks, radio model, presence and counters.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable
from typing import Any

import zenoh

from onboard.mesh_config import MeshConfig, zenoh_config
from onboard.mesh_route import Receiver, route_plan, route_traffic
from wire.cells import Cell, union
from wire.keys import ANY, alive_key, parse_uav_key, plan_key, tick_key, vehicle_step_key
from wire.lockstep import Tick, decode_tick
from wire.plan_codec import MAX_PAYLOAD_BYTES
from wire.session import SessionLifetime, put_undeclared, undeclare_all

__all__ = ["HUB_COUNTER_KEYS", "MeshHub"]

log = logging.getLogger(__name__)

# what a hub counts (an agent's summary and the report carry them as "mesh_hub"): samples
# zenoh handed it, ticks, and what it dropped (a callback that raised: logged, first few)
HUB_COUNTER_KEYS = ("plan_samples", "traffic_samples", "ticks", "dropped_tick",
                    "callback_errors", "cell_subscriptions", "cell_unsubscriptions", "resends")
_LOGGED_ERRORS = 5


class MeshHub(SessionLifetime):
    """A process's zenoh session under its agents' meshes (see the module docstring).

    The session's fields (mode, endpoints, lease, lockstep) are `config`'s, the first
    agent's; its uav_id is not used."""

    _what = "mesh hub"

    def __init__(self, config: MeshConfig) -> None:
        self.config = config
        self._lock = threading.RLock()  # the meshes and tokens (zenoh's callbacks take it)
        # declarations (never while holding _lock: an undeclare may wait for a callback)
        self._declare_lock = threading.Lock()
        self._meshes: dict[int, Receiver] = {}
        self._tokens: dict[int, Any] = {}
        self._cells: dict[Cell, list[Any]] = {}  # subscribed cell -> its subscribers
        self._entities: list[Any] = []
        self._alive: set[str] = set()  # liveliness keys alive now (remote or local)
        # keys of tokens this hub declared: its own word on them is final, and zenoh's
        # echo of them may come late (a put after the local delete would revive a leaver)
        self._own_keys: set[str] = set()
        self._tick_listeners: list[Callable[[Tick], None]] = []
        # lockstep: each mesh's last two plan puts and the reporters, put again when a tick
        # asks (Tick.resend: after a router outage or a clock restart)
        self._said: dict[int, deque[tuple[str, bytes]]] = {}
        self._resend_listeners: list[Callable[[], None]] = []
        self._resend = 0
        self._closed = threading.Event()
        self.counters = dict.fromkeys(HUB_COUNTER_KEYS, 0)

    # ------------------------------------------------------------------ lifetime

    def open(self) -> MeshHub:
        if self._session is not None:
            raise RuntimeError("mesh hub already open")
        self._closed.clear()
        self._session = zenoh.open(zenoh_config(self.config))
        try:
            live = self._session.liveliness()
            self._entities.append(live.declare_subscriber(
                alive_key(self.config.formation_id, ANY), self._on_alive_sample, history=True))
            if self.config.lockstep:
                self._entities.append(self._session.declare_subscriber(
                    tick_key(self.config.formation_id), self._on_tick_sample))
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Undeclare tokens first (the others see these UAVs leave at once), then the
        rest, then close the session."""
        self._closed.set()
        session, self._session = self._session, None
        with self._declare_lock, self._lock:
            tokens, self._tokens = list(self._tokens.values()), {}
            subs = [s for group in self._cells.values() for s in group]
            self._cells = {}
            entities, self._entities = self._entities, []
            self._meshes = {}
        undeclare_all([*tokens, *subs, *entities])
        if session is not None:
            session.close()

    # ------------------------------------------------------------------ meshes

    def attach(self, mesh: Receiver) -> None:
        """Host `mesh`: its token, the cells it hears, the tokens alive now replayed to it."""
        uav = mesh.config.uav_id
        with self._lock:
            if uav in self._meshes:
                raise RuntimeError(f"mesh hub: uav {uav} is attached already")
            self._meshes[uav] = mesh
            alive = sorted(self._alive)
        for key in alive:
            mesh.handle_liveliness(key, True)
        key = alive_key(self.config.formation_id, uav)
        with self._lock:
            self._own_keys.add(key)
        # its cells first: zenoh keeps a session's declarations in order, so whoever sees
        # the token can already reach it (a plan put on seeing the join is not lost)
        self.listening_changed()
        self._tokens[uav] = self.session.liveliness().declare_token(key)
        self._alive_change(key, True)

    def detach(self, mesh: Receiver) -> None:
        uav = mesh.config.uav_id
        with self._lock:
            if self._meshes.get(uav) is not mesh:
                return
            del self._meshes[uav]
            token = self._tokens.pop(uav, None)
        undeclare_all([token])
        self._alive_change(alive_key(self.config.formation_id, uav), False)
        self.listening_changed()

    def linked(self) -> bool:
        """Whether the session reaches a router or a peer now (not during an outage)."""
        session = self._session
        if session is None:
            return False
        info = session.info
        return any(True for _ in info.routers_zid()) or any(True for _ in info.peers_zid())

    def meshes(self) -> list[Receiver]:
        with self._lock:
            return list(self._meshes.values())

    def listening_changed(self) -> None:
        """Subscribe to the cells some mesh hears now, drop the cells none does."""
        if self._session is None:
            return
        with self._declare_lock:
            with self._lock:
                want = union(m.listening for m in self._meshes.values())
            for cell in sorted(want - self._cells.keys()):
                self._cells[cell] = self._subscribe(cell)
                self._count("cell_subscriptions")
            for cell in sorted(self._cells.keys() - want):
                undeclare_all(self._cells.pop(cell))
                self._count("cell_unsubscriptions")

    def _subscribe(self, cell: Cell) -> list[Any]:
        cfg, session = self.config, self.session
        fid = cfg.formation_id
        subs = [session.declare_subscriber(
            plan_key(ANY if cfg.count_foreign else fid, ANY, cell), self._on_plan_sample,
            allowed_origin=zenoh.Locality.REMOTE)]
        if cfg.lockstep:  # the vehicles' position broadcasts are their step messages
            subs.append(session.declare_subscriber(vehicle_step_key(fid, ANY, cell),
                                                   self._on_traffic_sample))
        return subs

    # ------------------------------------------------------------------ out

    def put_plan(self, mesh: Receiver, key: str, data: bytes) -> None:
        """Put a plan on zenoh (no declared publisher: wire.session.put_undeclared) and hand
        it to this process's other meshes."""
        put_undeclared(self.session, key, data, lockstep=self.config.lockstep)
        if self.config.lockstep:
            with self._lock:
                self._said.setdefault(mesh.config.uav_id, deque(maxlen=2)).append((key, data))
        route_plan(self._others(mesh.config.uav_id), key, data, mesh.config.uav_id)

    def _others(self, uav: int) -> list[Receiver]:
        with self._lock:
            return [m for u, m in self._meshes.items() if u != uav]

    def add_tick_listener(self, listener: Callable[[Tick], None]) -> None:
        """`listener(tick)` for each tick (decoded once for every agent of the process)."""
        with self._lock:
            self._tick_listeners.append(listener)

    def remove_tick_listener(self, listener: Callable[[Tick], None]) -> None:
        with self._lock:
            if listener in self._tick_listeners:
                self._tick_listeners.remove(listener)

    def add_resend_listener(self, listener: Callable[[], None]) -> None:
        """`listener()` when a tick asks for the reports again (after the plans went)."""
        with self._lock:
            self._resend_listeners.append(listener)

    def remove_resend_listener(self, listener: Callable[[], None]) -> None:
        with self._lock:
            if listener in self._resend_listeners:
                self._resend_listeners.remove(listener)

    def _say_again(self) -> None:
        """Put each mesh's last two plans again, then have the reporters report again."""
        with self._lock:
            plans = [p for said in self._said.values() for p in said]
            listeners = list(self._resend_listeners)
        try:
            for key, data in plans:
                put_undeclared(self.session, key, data)
            for listener in listeners:
                listener()
        except Exception:  # a session closing under it
            self._callback_error("resend")
        self._count("resends")

    # ------------------------------------------------------------------ zenoh side

    def _on_plan_sample(self, sample: zenoh.Sample) -> None:
        if self._closed.is_set():
            return
        try:
            key = str(sample.key_expr)
            data = None
            if sample.kind == zenoh.SampleKind.PUT:
                # an oversize payload is not copied out: the meshes count it by its size
                data = (sample.payload.to_bytes() if len(sample.payload) <= MAX_PAYLOAD_BYTES
                        else bytes(MAX_PAYLOAD_BYTES + 1))
            self._count("plan_samples")
            route_plan(self.meshes(), key, data, None)
        except Exception:  # never let a payload take the agents down
            self._callback_error("plan")

    def _on_traffic_sample(self, sample: zenoh.Sample) -> None:
        if self._closed.is_set():
            return
        try:
            self._count("traffic_samples")
            route_traffic(self.meshes(), str(sample.key_expr), sample.payload.to_bytes())
        except Exception:
            self._callback_error("vehicle step")

    def _on_tick_sample(self, sample: zenoh.Sample) -> None:
        if self._closed.is_set():
            return
        try:
            tick = decode_tick(sample.payload.to_bytes())
        except Exception:  # never let a payload take the agents down
            self._count("dropped_tick")
            tick = None
        with self._lock:
            listeners = list(self._tick_listeners)
            if tick is not None:
                self.counters["ticks"] += 1
            again = tick is not None and tick.resend != self._resend
            if again:
                self._resend = tick.resend  # type: ignore[union-attr]
        if again:  # not on zenoh's thread: Block puts may wait
            threading.Thread(target=self._say_again, name="resend", daemon=True).start()
        for listener in listeners:
            if tick is not None:
                listener(tick)
        for mesh in self.meshes():
            mesh.wake()

    def _on_alive_sample(self, sample: zenoh.Sample) -> None:
        if self._closed.is_set():
            return
        try:
            key = str(sample.key_expr)
            with self._lock:
                if key in self._own_keys:
                    return  # an echo of this hub's own token
            self._alive_change(key, sample.kind == zenoh.SampleKind.PUT)
        except Exception:
            self._callback_error("liveliness")

    def _count(self, key: str) -> None:
        with self._lock:  # zenoh calls back on several threads
            self.counters[key] += 1

    def snapshot(self) -> dict[str, int]:
        """The counters now (:data:`HUB_COUNTER_KEYS`)."""
        with self._lock:
            return dict(self.counters)

    def _callback_error(self, what: str) -> None:
        """Count a sample a callback could not hand on; log the first few with their cause
        (called in an except block)."""
        with self._lock:
            self.counters["callback_errors"] += 1
            n = self.counters["callback_errors"]
        if n <= _LOGGED_ERRORS:
            log.exception("mesh hub: a %s sample was dropped (%d so far)", what, n)

    def _alive_change(self, key: str, put: bool) -> None:
        """A token appeared or went (a remote one, or a mesh of this process): each mesh
        hears the change once, however many ways it was reported."""
        parsed = parse_uav_key(key)
        if parsed is None:
            return
        with self._lock:
            if put == (key in self._alive):
                return
            if put:
                self._alive.add(key)
            else:
                self._alive.discard(key)
            meshes = [m for u, m in self._meshes.items() if u != parsed.uav_id]
        for mesh in meshes:
            mesh.handle_liveliness(key, put)
