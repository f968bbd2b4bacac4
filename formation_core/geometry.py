"""Plane geometry in the local tangent frame (north_m, east_m), headings clockwise from north.

MODEL.md §1: heading chi is clockwise from north, so a unit vector along chi is
(north, east) = (cos chi, sin chi); every heading difference is wrapped to (-pi, pi].
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

EARTH_RADIUS_M = 6371000.0  # mean radius, as PX4's map projection; flat-earth LTP is fine
# over the ~100 km of a scenario


def wrap_pi(angle_rad: ArrayLike) -> NDArray[np.float64] | float:
    """Wrap to (-pi, pi]: a turn through north never goes the long way round."""
    a = np.asarray(angle_rad, dtype=float)
    w = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    return float(w) if w.ndim == 0 else w


def wrap_2pi(angle_rad: ArrayLike) -> NDArray[np.float64] | float:
    """Wrap to [0, 2 pi), the range MAVLink headings use."""
    w = np.mod(np.asarray(angle_rad, dtype=float), 2.0 * np.pi)
    return float(w) if w.ndim == 0 else w


def body_to_map(
    ref_north_m: ArrayLike, ref_east_m: ArrayLike, ref_heading_rad: ArrayLike,
    right_m: ArrayLike, forward_m: ArrayLike,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Slot offset (right, forward) in the reference's body frame -> map (north, east).

    MODEL.md §3 (replaces the paper's inconsistent matrix of (6)):
        north = ref_north + forward cos(chi_r) - right sin(chi_r)
        east  = ref_east  + forward sin(chi_r) + right cos(chi_r)
    """
    c, s = np.cos(ref_heading_rad), np.sin(ref_heading_rad)
    f, r = np.asarray(forward_m, float), np.asarray(right_m, float)
    return (np.asarray(ref_north_m) + f * c - r * s, np.asarray(ref_east_m) + f * s + r * c)


def map_to_body(
    ref_north_m: float, ref_east_m: float, ref_heading_rad: float,
    north_m: ArrayLike, east_m: ArrayLike,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Inverse of :func:`body_to_map`: map point -> (right_m, forward_m)."""
    dn = np.asarray(north_m, float) - ref_north_m
    de = np.asarray(east_m, float) - ref_east_m
    c, s = math.cos(ref_heading_rad), math.sin(ref_heading_rad)
    return (-dn * s + de * c, dn * c + de * s)


def assign_slots(
    positions_ne: NDArray[np.float64], slots_ne: NDArray[np.float64]
) -> NDArray[np.int64]:
    """Slot index for each UAV minimising the summed squared UAV-to-slot distance (MODEL.md §3).

    `positions_ne` is (n, 2), `slots_ne` is (m, 2) with m >= n; returns (n,) slot indices.
    Ties are broken deterministically by scipy's Hungarian solver, so agents with the same
    data reach the same assignment.
    """
    # scipy only where an assignment is solved: a vehicle process never loads it
    from scipy.optimize import linear_sum_assignment

    p = np.asarray(positions_ne, float)
    s = np.asarray(slots_ne, float)
    cost = ((p[:, None, :] - s[None, :, :]) ** 2).sum(axis=2)
    rows, cols = linear_sum_assignment(cost)
    out = np.empty(len(p), dtype=np.int64)
    out[rows] = cols
    return out


def min_enclosing_circle(points: Sequence[tuple[float, float]]) -> tuple[float, float, float]:
    """Smallest circle containing all points (the paper's "minimum circumnavigation").

    Deterministic Welzl-style incremental algorithm (expected O(n) after a fixed shuffle is
    not needed for the handful of vertices a no-fly zone has). Returns (x, y, radius) in the
    coordinates given.
    """
    pts = [(float(x), float(y)) for x, y in points]
    if not pts:
        raise ValueError("min_enclosing_circle needs at least one point")

    def inside(c: tuple[float, float, float], p: tuple[float, float]) -> bool:
        return math.hypot(p[0] - c[0], p[1] - c[1]) <= c[2] * (1 + 1e-12) + 1e-9

    def two(a: tuple[float, float], b: tuple[float, float]) -> tuple[float, float, float]:
        cx, cy = (a[0] + b[0]) / 2, (a[1] + b[1]) / 2
        return (cx, cy, math.hypot(a[0] - cx, a[1] - cy))

    def three(a, b, c) -> tuple[float, float, float] | None:  # type: ignore[no-untyped-def]
        ax, ay = a
        bx, by = b
        cx, cy = c
        d = 2 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
        if abs(d) < 1e-12:
            return None
        ux = ((ax**2 + ay**2) * (by - cy) + (bx**2 + by**2) * (cy - ay)
              + (cx**2 + cy**2) * (ay - by)) / d
        uy = ((ax**2 + ay**2) * (cx - bx) + (bx**2 + by**2) * (ax - cx)
              + (cx**2 + cy**2) * (bx - ax)) / d
        return (ux, uy, math.hypot(ax - ux, ay - uy))

    circle = (pts[0][0], pts[0][1], 0.0)
    for i, p in enumerate(pts):
        if inside(circle, p):
            continue
        circle = (p[0], p[1], 0.0)
        for j in range(i):
            q = pts[j]
            if inside(circle, q):
                continue
            circle = two(p, q)
            for k in range(j):
                r = pts[k]
                if inside(circle, r):
                    continue
                c3 = three(p, q, r)
                if c3 is None:  # collinear: the farthest pair spans them
                    cands = [two(p, q), two(p, r), two(q, r)]
                    c3 = max(cands, key=lambda c: c[2])
                circle = c3
    return circle


def ned_to_geodetic(
    lat0_deg: float, lon0_deg: float, north_m: ArrayLike, east_m: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Local tangent plane -> (lat_deg, lon_deg), equirectangular about the origin."""
    lat = lat0_deg + np.degrees(np.asarray(north_m, float) / EARTH_RADIUS_M)
    lon = lon0_deg + np.degrees(
        np.asarray(east_m, float) / (EARTH_RADIUS_M * math.cos(math.radians(lat0_deg)))
    )
    return lat, lon


def geodetic_to_ned(
    lat0_deg: float, lon0_deg: float, lat_deg: ArrayLike, lon_deg: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Inverse of :func:`ned_to_geodetic`."""
    north = np.radians(np.asarray(lat_deg, float) - lat0_deg) * EARTH_RADIUS_M
    east = np.radians(np.asarray(lon_deg, float) - lon0_deg) * (
        EARTH_RADIUS_M * math.cos(math.radians(lat0_deg))
    )
    return north, east


def pairwise_distances(north_m: ArrayLike, east_m: ArrayLike) -> NDArray[np.float64]:
    """(n, n) matrix of distances between points."""
    n = np.asarray(north_m, float)
    e = np.asarray(east_m, float)
    return np.hypot(n[:, None] - n[None, :], e[:, None] - e[None, :])


def is_connected(adjacency: NDArray[np.bool_]) -> bool:
    """Whether an undirected graph given by its boolean adjacency matrix is connected."""
    n = adjacency.shape[0]
    if n <= 1:
        return True
    seen = np.zeros(n, dtype=bool)
    seen[0] = True
    frontier = [0]
    while frontier:
        k = frontier.pop()
        for j in np.flatnonzero(adjacency[k] & ~seen):
            seen[j] = True
            frontier.append(int(j))
    return bool(seen.all())
