"""The agent's mesh in process, for `sim`: a :class:`MemoryBus` stands in for zenoh, and a
:class:`MemoryMesh` is a :class:`~onboard.mesh.Mesh` on it (docs/SITL.md: the same shells
over memory transports)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from formation_core.plan import Plan
from formation_core.radio import RadioModel
from onboard.mesh import Mesh, MeshConfig
from wire.lockstep import decode_vehicle_step
from wire.plan_codec import decode_plan

__all__ = ["MemoryBus", "MemoryMesh"]


class _Once:
    """Decodes the payload the bus hands every mesh once, not once per mesh (at 20 UAVs
    `sim` spent a quarter of its time decoding the same bytes 19 times). The decoded plan is
    shared, so its arrays are made read-only: a receiver cannot change another's copy."""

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


class MemoryBus:
    """zenoh's stand-in for `sim`: a put reaches every other mesh on the bus at once, as the
    same bytes (the plan payload), in order. Lossless: the radio model does the losing."""

    def __init__(self) -> None:
        self.meshes: list[MemoryMesh] = []
        self.decode_plan = _Once(decode_plan)
        self.decode_traffic = _Once(decode_vehicle_step)

    def put(self, key: str, data: bytes, sender: MemoryMesh) -> None:
        for mesh in self.meshes:
            if mesh is not sender:
                mesh.handle_plan_bytes(key, data)

    def broadcast(self, key: str, data: bytes) -> None:
        """A vehicle's position broadcast (its step message), to every agent's mesh."""
        for mesh in self.meshes:
            mesh.handle_traffic_bytes(key, data)


class MemoryMesh(Mesh):
    """A :class:`Mesh` on a :class:`MemoryBus` instead of a zenoh session; everything past
    the transport (checks, radio model, presence, counters) is the Mesh's own."""

    def __init__(self, config: MeshConfig, radio: RadioModel | None, bus: MemoryBus) -> None:
        super().__init__(config, radio, clock=lambda: 0.0)  # no wall clock in sim
        self.bus = bus
        self._decode_plan = bus.decode_plan
        self._decode_traffic = bus.decode_traffic
        self._on_bus = False

    def open(self) -> MemoryMesh:
        if not self._on_bus:
            self.bus.meshes.append(self)
            self._on_bus = True
        return self

    def close(self) -> None:
        if self._on_bus:
            self.bus.meshes.remove(self)
            self._on_bus = False

    @property
    def is_open(self) -> bool:
        return self._on_bus

    def wake(self) -> None:
        pass  # nobody waits in sim

    def _put(self, key: str, data: bytes) -> None:
        self.bus.put(key, data, self)
