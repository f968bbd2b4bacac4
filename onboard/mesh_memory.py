"""The agent's mesh in process, for `sim`: a :class:`MemoryBus` stands in for zenoh, and a
:class:`MemoryMesh` is a :class:`~onboard.mesh.Mesh` on it (docs/SITL.md: the same shells
over memory transports). The bus hands a message to the meshes that hear its cell, by the
rule `up`'s MeshHub applies (onboard.mesh.route_plan), so both count alike."""

from __future__ import annotations

from formation_core.radio import RadioModel
from onboard.mesh import Mesh, MeshConfig
from onboard.mesh_route import route_plan, route_traffic
from wire.plan_codec import decode_plan

__all__ = ["MemoryBus", "MemoryMesh"]


class MemoryBus:
    """zenoh's stand-in for `sim`: a put reaches every other mesh on the bus that hears it
    at once, as the same bytes (the plan payload, decoded once), in order. Lossless: the
    radio model does the losing."""

    def __init__(self) -> None:
        self.meshes: list[Mesh] = []
        self.decode_plan = decode_plan  # decoded once a put (onboard.mesh_route.Once)

    def attach(self, mesh: Mesh) -> None:
        self.meshes.append(mesh)

    def detach(self, mesh: Mesh) -> None:
        if mesh in self.meshes:
            self.meshes.remove(mesh)

    def listening_changed(self) -> None:
        pass  # the bus asks each mesh what it hears, message by message

    def put_plan(self, mesh: Mesh, key: str, data: bytes) -> None:
        route_plan(self.meshes, key, data, mesh.config.uav_id, self.decode_plan)

    def broadcast(self, key: str, data: bytes) -> None:
        """A vehicle's position broadcast (its step message), to every mesh that hears it."""
        route_traffic(self.meshes, key, data)


class MemoryMesh(Mesh):
    """A :class:`Mesh` on a :class:`MemoryBus` instead of a zenoh session; everything past
    the transport (checks, radio model, presence, counters) is the Mesh's own."""

    def __init__(self, config: MeshConfig, radio: RadioModel | None, bus: MemoryBus) -> None:
        super().__init__(config, radio, clock=lambda: 0.0, transport=bus)  # no wall clock

    def wake(self) -> None:
        pass  # nobody waits in sim
