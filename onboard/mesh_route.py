"""How a transport hands samples to the meshes that hear them: the one rule of `up`'s
MeshHub and of `sim`'s memory bus (wire/cells.py), each payload decoded once."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable
from typing import Any, Protocol

from formation_core.errors import PayloadError
from formation_core.plan import Plan
from wire.cells import Cell, ListenPlan
from wire.keys import parse_uav_key
from wire.lockstep import VehicleStep, decode_vehicle_step
from wire.plan_codec import MAX_PAYLOAD_BYTES, PlanPayloadError, decode_plan

__all__ = ["Once", "Receiver", "route_plan", "route_traffic"]


class Receiver(Protocol):
    """What a transport needs of a mesh (onboard.mesh.Mesh)."""

    config: Any  # its MeshConfig: uav_id, cells
    listening: ListenPlan  # the cells it hears, step by step

    def hears(self, cell: Cell, step: int | None) -> bool: ...

    def wake(self) -> None: ...

    def handle_liveliness(self, key: str, put: bool) -> int | None: ...

    def handle_plan_bytes(self, key: str, data: bytes | None,
                          decode: Callable[[bytes], Plan] | None = None) -> Plan | None: ...

    def handle_traffic_bytes(self, key: str, data: bytes,
                             decode: Callable[[bytes], VehicleStep] | None = None,
                             ) -> VehicleStep | None: ...


class Once:
    """Decodes a payload once for every mesh a transport hands it to (at 20 UAVs `sim`
    spent a quarter of its time decoding the same bytes 19 times). The decoded plan is
    shared, so its arrays are made read-only: a receiver cannot change another's copy.
    A failed decode raises the same error to each (each mesh counts its drop)."""

    def __init__(self, decode: Callable[[bytes], Any]) -> None:
        self._decode = decode
        self._data: bytes | None = None
        self._out: Any = None
        self._error: Exception | None = None

    def __call__(self, data: bytes) -> Any:
        if data is not self._data:
            self._data, self._out, self._error = data, None, None
            try:
                self._out = _read_only(self._decode(data))
            except Exception as exc:  # the same drop, counted by every mesh
                self._error = exc
        if self._error is not None:
            raise self._error
        return self._out


def _read_only(obj: Any) -> Any:
    if isinstance(obj, Plan):
        obj.state0.flags.writeable = False
        obj.states.flags.writeable = False
    return obj


def route_plan(meshes: Iterable[Receiver], key: str, data: bytes | None, sender: int | None,
               decode: Callable[[bytes], Plan] = decode_plan) -> None:
    """Hand a sample on a plan key to each mesh (but the sender's) that hears its cell in
    the plan's step (a payload that does not decode: in the newest step; a key without a
    cell: every mesh, to count it)."""
    parsed = parse_uav_key(key)
    once = Once(decode)
    t0_s: float | None = None
    if data is not None and len(data) <= MAX_PAYLOAD_BYTES:
        with contextlib.suppress(PlanPayloadError):
            t0_s = once(data).t0_s
    for mesh in meshes:
        if mesh.config.uav_id == sender:
            continue
        step = None if t0_s is None else mesh.config.cells.step_of(t0_s)
        if parsed is None or parsed.cell is None or mesh.hears(parsed.cell, step):
            mesh.handle_plan_bytes(key, data, once)


def route_traffic(meshes: Iterable[Receiver], key: str, data: bytes,
                  decode: Callable[[bytes], VehicleStep] = decode_vehicle_step) -> None:
    """Hand a vehicle's broadcast to each mesh that hears its cell in its step."""
    parsed = parse_uav_key(key)
    once = Once(decode)
    k: int | None = None
    with contextlib.suppress(PayloadError):
        k = once(data).k
    for mesh in meshes:
        if parsed is None or parsed.cell is None or mesh.hears(parsed.cell, k):
            mesh.handle_traffic_bytes(key, data, once)
