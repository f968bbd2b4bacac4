"""The lockstep clock protocol: its payloads on zenoh (docs/SITL.md, "Lockstep").

One clock authority releases simulated time one control step at a time; vehicles integrate
exactly the steps they are released for, agents act on each, and the clock releases the
next step only when every live UAV has acted. Three messages, all JSON on zenoh:

- :class:`Tick` on the tick key: step ``k`` (t_s = k * dt) is released.
  It names the agents the clock counts as alive and the plans they published in step k-1
  (sender -> seq, and the cell each was put in), and the vehicles that broadcast step k-1
  (with their cells), so that every agent knows what it hears (wire/cells.py) and so must
  wait for before it polls.
- :class:`VehicleStep` on the vehicle's step key: the vehicle reached t_s
  (its exact plant state, its mode and, in FAILSAFE, the loiter it flies), and later in the
  same step that it applied the agent's setpoint stamped with that step. It is also the
  vehicle's own position broadcast (as ADS-B is): agents hear it through the radio model
  and avoid every vehicle they have news of, member or not.
- :class:`AgentStep` on the agent's step key: the agent acted on step k (its
  setpoint left, its plan was put before this message) and what it decided, for the record.

Liveliness tokens: the agent's (the mesh's own), the vehicle's and the clock's. The keys
are wire/keys.py's. Payloads that fail a check raise :class:`LockstepPayloadError`;
receivers count and drop them.
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from formation_core.errors import PayloadError
from formation_core.limits import MAX_UAV_ID
from formation_core.scenario import Scenario
from wire.cells import ORIGIN, Cell

__all__ = [
    "VERSION",
    "AgentStep",
    "LockstepPayloadError",
    "Order",
    "Tick",
    "TickBox",
    "VehicleStep",
    "crash_steps",
    "decode_agent_step",
    "decode_tick",
    "decode_vehicle_step",
    "encode",
]

VERSION = 1
MAX_BYTES = 65536


class LockstepPayloadError(PayloadError):
    """A lockstep message failed a check (the receiver drops and counts it)."""


# an accepted upload: (uav, MAV_MISSION_TYPE, items as formation_core.orders.WireItem)
Order = tuple[int, int, tuple[tuple[int, int, float, float, float, float, int, int, float], ...]]


@dataclass(frozen=True)
class Tick:
    """Step `k` is released (simulated time `t_s`); `end`: the run's last sample, no step."""

    k: int
    t_s: float
    alive: tuple[int, ...]  # agents counted alive for this step
    plans: tuple[tuple[int, int], ...] = ()  # (sender, seq) put in step k-1
    end: bool = False
    # what the clock's view shows (step k-1): (id, fsm state, plans heard)
    view: tuple[tuple[int, int, int], ...] = ()
    vehicles: tuple[int, ...] = ()  # vehicles in the air: each broadcast its step k-1
    # the cell of each of `plans` and of `vehicles`' broadcasts (wire/cells.py); empty:
    # not known, every one counts as heard (a clock without cells)
    plan_cells: tuple[Cell, ...] = ()
    vehicle_cells: tuple[Cell, ...] = ()
    # a new value asks every participant to put its last reports and plans again: what a
    # router outage or a clock restart lost in flight (clock/cli.py); never in the record
    resend: int = 0
    # the run's record is whole (after the last step): the vehicles may leave. A clock that
    # dies at the end, or a router outage, takes the clock's token too: that is no leave
    done: bool = False
    # uploads a vehicle accepted in step k-1 (or the scenario's mission events), each for
    # the agent of its vehicle to adopt in this step (formation_core/orders.py)
    orders: tuple[Order, ...] = ()

    def __post_init__(self) -> None:
        if len(self.plan_cells) not in (0, len(self.plans)) or len(self.vehicle_cells) not in (
                0, len(self.vehicles)):
            raise ValueError("tick: one cell for each plan and each vehicle, or none")

    def heard_plans(self, hears: Callable[[Cell], bool]) -> list[tuple[int, int]]:
        """The (sender, seq) of `plans` in the cells `hears` accepts."""
        if not self.plan_cells:
            return list(self.plans)
        return [p for p, c in zip(self.plans, self.plan_cells, strict=True) if hears(c)]

    def heard_vehicles(self, hears: Callable[[Cell], bool]) -> list[int]:
        """The `vehicles` whose broadcasts were put in the cells `hears` accepts."""
        if not self.vehicle_cells:
            return list(self.vehicles)
        return [v for v, c in zip(self.vehicles, self.vehicle_cells, strict=True) if hears(c)]


@dataclass(frozen=True)
class VehicleStep:
    """Vehicle `uav` is at step `k` (exact plant state); `applied`: the step whose setpoint it
    applied last (-1: none yet); `mode` its custom_mode."""

    uav: int
    k: int
    state: tuple[float, float, float, float]  # north_m, east_m, speed_mps, heading_rad
    applied: int = -1
    mode: int = 0
    t_s: float = 0.0  # simulated time of step k
    # FAILSAFE: the loiter it flies, centre north_m, east_m and radius_m; the radius is
    # signed as PX4's NAV_LOITER_RAD: negative is counter-clockwise
    loiter: tuple[float, float, float] | None = None
    # a mission or fence upload it accepted since the last step (the clock hands it to its
    # agent with the next tick, and keeps it in the record)
    orders: tuple[Order, ...] = ()


@dataclass(frozen=True)
class AgentStep:
    """Agent `uav` acted on step `k`: the outputs that go into the run record."""

    uav: int
    k: int
    seq: int  # of the plan it put in this step
    t_s: float
    command: tuple[float, float]  # speed_mps, heading_rad sent as the setpoint
    desired: tuple[float, float, float, float]  # slot state (NaN when not in formation)
    fsm: int
    jammers: tuple[tuple[str, int], ...]
    transitions: tuple[tuple[int, int, int], ...]  # (from, to, event) made in this step
    solved: bool
    cost: float
    violation: float
    solve_ms: float  # wall: measured, never compared
    reference: tuple[float, float, float, float]  # the virtual leader at t_s
    heard: int = 0  # plans it used in this step
    formation_cost: float = math.nan  # (16): own cost + alpha * the neighbours' term
    cell: Cell = ORIGIN  # where its plan of this step was put (wire/cells.py)
    # the plan it put, (north_m, east_m) step 0 first, and whose plans it used: for the
    # record's picture of the run (run.mcap), nothing the clock decides by
    plan: tuple[tuple[float, float], ...] = ()
    heard_ids: tuple[int, ...] = ()
    extra: dict[str, Any] = field(default_factory=dict, compare=False)


def encode(msg: Tick | VehicleStep | AgentStep) -> bytes:
    if isinstance(msg, Tick):
        body: dict[str, Any] = {"k": msg.k, "t": msg.t_s, "alive": list(msg.alive),
                                "plans": [list(p) for p in msg.plans], "end": msg.end,
                                "view": [list(v) for v in msg.view],
                                "vehicles": list(msg.vehicles),
                                "pc": [list(c) for c in msg.plan_cells],
                                "vc": [list(c) for c in msg.vehicle_cells], "r": msg.resend,
                                "done": msg.done}
        if msg.orders:
            body["orders"] = _orders_json(msg.orders)
    elif isinstance(msg, VehicleStep):
        body = {"id": msg.uav, "k": msg.k, "x": list(msg.state), "applied": msg.applied,
                "mode": msg.mode, "t": msg.t_s,
                "loiter": None if msg.loiter is None else list(msg.loiter)}
        if msg.orders:
            body["orders"] = _orders_json(msg.orders)
    else:
        body = {"id": msg.uav, "k": msg.k, "seq": msg.seq, "t": msg.t_s,
                "cmd": list(msg.command), "des": list(msg.desired), "fsm": msg.fsm,
                "jam": [list(j) for j in msg.jammers], "tr": [list(t) for t in msg.transitions],
                "solved": msg.solved, "cost": msg.cost, "viol": msg.violation,
                "ms": msg.solve_ms, "ref": list(msg.reference), "heard": msg.heard,
                "fcost": msg.formation_cost, "cell": list(msg.cell),
                "plan": [list(p) for p in msg.plan], "hid": list(msg.heard_ids)}
    # Python's float repr round-trips exactly: the record gets the sender's bits
    return json.dumps({"v": VERSION, **body}, separators=(",", ":")).encode()


def _orders_json(orders: tuple[Order, ...]) -> list[Any]:
    return [[u, t, [list(r) for r in rows]] for u, t, rows in orders]


_INT_COLUMNS = (0, 1, 6, 7)  # frame, command, x, y of an item
_INT_RANGES = ((0, 255), (0, 65535), (-2**31, 2**31 - 1), (-2**31, 2**31 - 1))


def _decode_orders(v: Any) -> tuple[Order, ...]:
    if not isinstance(v, list) or len(v) > 16:
        raise LockstepPayloadError("orders: want at most 16 [uav, type, items]")
    out = []
    for o in v:
        if not (isinstance(o, list) and len(o) == 3 and isinstance(o[2], list)
                and len(o[2]) <= 256):
            raise LockstepPayloadError("orders: want [uav, type, items of 9 numbers]")
        uav = _int({"u": o[0]}, "u", 1, MAX_UAV_ID)
        kind = _int({"t": o[1]}, "t", 0, 2)
        rows = []
        for r in o[2]:
            if not isinstance(r, list) or len(r) != 9:
                raise LockstepPayloadError("orders: an item is 9 numbers")
            row: list[Any] = [_float(x, "orders", finite=False) for x in r]
            for c, (lo, hi) in zip(_INT_COLUMNS, _INT_RANGES, strict=True):
                row[c] = _int({"i": r[c]}, "i", lo, hi)
            rows.append(tuple(row))
        out.append((uav, kind, tuple(rows)))
    return tuple(out)  # type: ignore[return-value]


def _load(data: bytes) -> dict[str, Any]:
    if not isinstance(data, bytes | bytearray | memoryview) or len(data) > MAX_BYTES:
        raise LockstepPayloadError("not a payload of at most 64 KiB")
    try:
        obj = json.loads(bytes(data))
    except (ValueError, UnicodeDecodeError):
        raise LockstepPayloadError("not JSON") from None
    if not isinstance(obj, dict) or obj.get("v") != VERSION:
        raise LockstepPayloadError(f"not a version-{VERSION} object")
    return obj


def _int(obj: dict[str, Any], key: str, lo: int, hi: int) -> int:
    v = obj.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise LockstepPayloadError(f"{key}: want an integer in {lo}..{hi}")
    return v


def _float(v: Any, key: str, finite: bool = True) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise LockstepPayloadError(f"{key}: want a number")
    if finite and not math.isfinite(v):
        raise LockstepPayloadError(f"{key}: want a finite number")
    return float(v)


def _floats(obj: dict[str, Any], key: str, n: int, finite: bool = True) -> tuple[float, ...]:
    v = obj.get(key)
    if not isinstance(v, list) or len(v) != n:
        raise LockstepPayloadError(f"{key}: want {n} numbers")
    return tuple(_float(x, key, finite) for x in v)


def _ids(v: Any, key: str) -> tuple[int, ...]:
    if not isinstance(v, list) or not all(
            isinstance(i, int) and not isinstance(i, bool) and 1 <= i <= MAX_UAV_ID for i in v):
        raise LockstepPayloadError(f"{key}: want UAV ids")
    return tuple(v)


def _rows(v: Any, key: str, width: int) -> tuple[tuple[int, ...], ...]:
    if not isinstance(v, list):
        raise LockstepPayloadError(f"{key}: want a list")
    out = []
    for row in v:
        if not isinstance(row, list) or len(row) != width or not all(
                isinstance(x, int) and not isinstance(x, bool) and 0 <= x < 2**32 for x in row):
            raise LockstepPayloadError(f"{key}: want rows of {width} integers")
        out.append(tuple(row))
    return tuple(out)


def _cell(v: Any, key: str) -> Cell:
    if not isinstance(v, list) or len(v) != 2 or not all(
            isinstance(x, int) and not isinstance(x, bool) and abs(x) < 10**9 for x in v):
        raise LockstepPayloadError(f"{key}: want a cell [north_ix, east_ix]")
    return Cell(v[0], v[1])


def _cells(v: Any, key: str, n: int) -> tuple[Cell, ...]:
    if not isinstance(v, list) or len(v) not in (0, n):
        raise LockstepPayloadError(f"{key}: want {n} cells")
    return tuple(_cell(c, key) for c in v)


def decode_tick(data: bytes) -> Tick:
    obj = _load(data)
    end = obj.get("end")
    if not isinstance(end, bool):
        raise LockstepPayloadError("end: want true or false")
    plans = _rows(obj.get("plans"), "plans", 2)
    vehicles = _ids(obj.get("vehicles", []), "vehicles")
    return Tick(k=_int(obj, "k", 0, 2**31), t_s=_float(obj.get("t"), "t"),
                alive=_ids(obj.get("alive"), "alive"),
                plans=plans,  # type: ignore[arg-type]
                end=end, view=_rows(obj.get("view", []), "view", 3),  # type: ignore[arg-type]
                vehicles=vehicles, plan_cells=_cells(obj.get("pc", []), "pc", len(plans)),
                vehicle_cells=_cells(obj.get("vc", []), "vc", len(vehicles)),
                resend=_int({"r": obj.get("r", 0)}, "r", 0, 2**31),
                done=obj.get("done", False) is True,
                orders=_decode_orders(obj.get("orders", [])))


def decode_vehicle_step(data: bytes) -> VehicleStep:
    obj = _load(data)
    loiter = None if obj.get("loiter") is None else _floats(obj, "loiter", 3)
    if loiter is not None and not abs(loiter[2]) >= 1.0:  # a circle, signed by its sense
        raise LockstepPayloadError(f"loiter: radius_m must be at least 1 m in size "
                                   f"(got {loiter[2]!r})")
    return VehicleStep(uav=_int(obj, "id", 1, MAX_UAV_ID), k=_int(obj, "k", 0, 2**31),
                       state=_floats(obj, "x", 4, finite=False),  # type: ignore[arg-type]
                       applied=_int(obj, "applied", -1, 2**31), mode=_int(obj, "mode", 0, 255),
                       t_s=_float(obj.get("t", 0.0), "t"), loiter=loiter,  # type: ignore[arg-type]
                       orders=_decode_orders(obj.get("orders", [])))


def decode_agent_step(data: bytes) -> AgentStep:
    obj = _load(data)
    jam = obj.get("jam")
    if not isinstance(jam, list) or not all(
            isinstance(j, list) and len(j) == 2 and isinstance(j[0], str)
            and isinstance(j[1], int) and not isinstance(j[1], bool) for j in jam):
        raise LockstepPayloadError("jam: want [radar, id] pairs")
    for name in ("solved",):
        if not isinstance(obj.get(name), bool):
            raise LockstepPayloadError(f"{name}: want true or false")
    return AgentStep(
        uav=_int(obj, "id", 1, MAX_UAV_ID), k=_int(obj, "k", 0, 2**31),
        seq=_int(obj, "seq", 0, 2**32 - 1), t_s=_float(obj.get("t"), "t"),
        command=_floats(obj, "cmd", 2, finite=False),  # type: ignore[arg-type]
        desired=_floats(obj, "des", 4, finite=False),  # type: ignore[arg-type]
        fsm=_int(obj, "fsm", 0, 255),
        jammers=tuple((str(j[0]), int(j[1])) for j in jam),
        transitions=_rows(obj.get("tr"), "tr", 3),  # type: ignore[arg-type]
        solved=obj["solved"], cost=_float(obj.get("cost"), "cost", finite=False),
        violation=_float(obj.get("viol"), "viol", finite=False),
        solve_ms=_float(obj.get("ms"), "ms", finite=False),
        reference=_floats(obj, "ref", 4, finite=False),  # type: ignore[arg-type]
        heard=_int(obj, "heard", 0, 2**31),
        formation_cost=math.nan if obj.get("fcost") is None
        else _float(obj.get("fcost"), "fcost", finite=False),
        cell=_cell(obj.get("cell", [0, 0]), "cell"),
        plan=_points(obj.get("plan", []), "plan"),
        heard_ids=_ids(obj.get("hid", []), "hid"),
    )


def _points(v: Any, key: str) -> tuple[tuple[float, float], ...]:
    if not isinstance(v, list) or not all(isinstance(p, list) and len(p) == 2 for p in v):
        raise LockstepPayloadError(f"{key}: want [north_m, east_m] points")
    return tuple((_float(p[0], key, False), _float(p[1], key, False)) for p in v)


def crash_steps(scenario: Scenario) -> list[tuple[int, int]]:
    """The scenario's agent_crash events as (step, uav), in order: the clock counts the
    agent gone from the tick of the first step at or after the event's t_s (the rule of the
    agents' own events); its last step is the one before."""
    return sorted((max(math.ceil(e.t_s / scenario.dt_s - 1e-9), 0), int(e.id))
                  for e in scenario.events if e.event == "agent_crash" and e.id is not None)


class TickBox:
    """The ticks a participant has received, by step (thread-safe: zenoh's callbacks add,
    the participant's loop takes). Only the last `keep` steps are kept."""

    def __init__(self, keep: int = 8) -> None:
        self._lock = threading.Lock()
        self._ticks: dict[int, Tick] = {}
        self._keep = keep
        self.counters = {"ticks": 0, "dropped_tick": 0, "reports": 0, "resends": 0}
        self.resend = 0  # the newest tick's resend request (Tick.resend)
        self.done = False  # a done tick came (Tick.done)

    def add(self, tick: Tick) -> None:
        with self._lock:
            self._ticks[tick.k] = tick
            self.counters["ticks"] += 1
            self.resend = tick.resend
            self.done = self.done or tick.done
            for k in [k for k in self._ticks if k < tick.k - self._keep]:
                del self._ticks[k]

    def add_bytes(self, data: bytes) -> None:
        """Decode and add; a bad payload is counted and dropped."""
        try:
            tick = decode_tick(data)
        except LockstepPayloadError:
            with self._lock:
                self.counters["dropped_tick"] += 1
            return
        self.add(tick)

    def tick(self, k: int) -> Tick | None:
        with self._lock:
            return self._ticks.get(k)
