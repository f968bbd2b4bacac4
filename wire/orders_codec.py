"""The view's orders in the plan payload (docs/WIRE.md, "The orders block"): a ground
station's route and fence (formation_core/orders.py), after the view's last field in every
version, present only when the view has one (a view without orders is the bytes it always
was). Little-endian; floats float64, so every agent rebuilds the same path bit for bit.

    tag      b"O"
    flags    u8: bit 0 route, bit 1 fence (no other bit)
    route    t_start_s f64, author u8, start north_m, east_m, heading_rad 3 x f64,
             count u8 (1..32), then count x (north_m, east_m, accept_m, speed_mps 4 x f64,
             seq u16)
    fence    t_start_s f64, author u8, count u8 (0..16), then count x (north_m, east_m,
             radius_m 3 x f64)
"""

from __future__ import annotations

import math
import struct

from formation_core.errors import PayloadError
from formation_core.limits import MAX_UAV_ID
from formation_core.mission import Waypoint
from formation_core.orders import MAX_FENCE_ZONES, MAX_ROUTE_WAYPOINTS, Fence, Route

__all__ = ["OrdersError", "decode_orders", "encode_orders"]

TAG = b"O"
_HEAD = struct.Struct("<cB")
_ROUTE = struct.Struct("<dB3dB")
_WAYPOINT = struct.Struct("<4dH")
_FENCE = struct.Struct("<dBB")
_ZONE = struct.Struct("<3d")


class OrdersError(PayloadError):
    """An orders block that does not decode (the plan codec reports it as `view`)."""


def encode_orders(route: Route | None, fence: Fence | None) -> bytes:
    """The block, or b"" without orders; OrdersError for what it cannot carry."""
    if route is None and fence is None:
        return b""
    out = [_HEAD.pack(TAG, (route is not None) | (fence is not None) << 1)]
    if route is not None:
        if not 1 <= len(route.waypoints) <= MAX_ROUTE_WAYPOINTS:
            raise OrdersError(f"route of {len(route.waypoints)} waypoints")
        out.append(_ROUTE.pack(route.t_start_s, _author(route.author), *route.start,
                               len(route.waypoints)))
        out += [_WAYPOINT.pack(w.north_m, w.east_m, w.accept_m, w.speed_mps, w.seq)
                for w in route.waypoints]
    if fence is not None:
        if len(fence.zones) > MAX_FENCE_ZONES:
            raise OrdersError(f"fence of {len(fence.zones)} zones")
        out.append(_FENCE.pack(fence.t_start_s, _author(fence.author), len(fence.zones)))
        out += [_ZONE.pack(*z) for z in fence.zones]
    return b"".join(out)


def _author(uid: int) -> int:
    if not 1 <= uid <= MAX_UAV_ID:
        raise OrdersError(f"author {uid} is not an id 1..{MAX_UAV_ID}")
    return uid


def decode_orders(buf: memoryview) -> tuple[Route | None, Fence | None]:
    """The orders of a block that fills `buf` exactly; OrdersError otherwise."""
    pos = 0

    def take(fmt: struct.Struct) -> tuple:
        nonlocal pos
        if pos + fmt.size > len(buf):
            raise OrdersError("orders block cut short")
        vals = fmt.unpack_from(buf, pos)
        pos += fmt.size
        if not all(math.isfinite(v) for v in vals if isinstance(v, float)):
            raise OrdersError("orders block with a non-finite number")
        return vals

    tag, flags = take(_HEAD)
    if tag != TAG or flags not in (1, 2, 3):
        raise OrdersError("not an orders block")
    route = fence = None
    if flags & 1:
        t0, author, n, e, chi, count = take(_ROUTE)
        if not 1 <= author <= MAX_UAV_ID or not 1 <= count <= MAX_ROUTE_WAYPOINTS:
            raise OrdersError("route: author or count out of range")
        wps = tuple(Waypoint(*v[:4], seq=v[4]) for v in (take(_WAYPOINT) for _ in range(count)))
        route = Route(t0, author, (n, e, chi), wps)
    if flags & 2:
        t0, author, count = take(_FENCE)
        if not 1 <= author <= MAX_UAV_ID or count > MAX_FENCE_ZONES:
            raise OrdersError("fence: author or count out of range")
        fence = Fence(t0, author, tuple(take(_ZONE) for _ in range(count)))
    if pos != len(buf):
        raise OrdersError(f"{len(buf) - pos} bytes after the orders block")
    return route, fence
