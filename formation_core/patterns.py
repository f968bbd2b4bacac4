"""Formation patterns: slots generated from a shape, a count and a spacing. Pure.

A scenario may give ``[formation] pattern = "wedge" | "grid" | "line" | "circle"``,
``count`` and ``spacing_m`` instead of listing its slots. Slots are in the reference's body
frame (``right_m``, ``forward_m``), centred on the reference point (their mean is zero), in
a fixed order: slot k is UAV k + 1's when the scenario lists no vehicles.

- ``line``: abreast, neighbours `spacing` apart, left to right.
- ``grid``: rows of ceil(sqrt(count)) columns, `spacing` apart, front row first, each row
  left to right (a short last row is centred).
- ``wedge``: a leader in front; ranks behind it, one UAV on each arm per rank, the arms
  45 deg off the course on either side, neighbours on an arm `spacing` apart (an odd
  extra UAV closes the last rank on the left arm).
- ``circle``: on a circle whose chord between neighbours is `spacing`, the first in front,
  then clockwise seen from above.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["PATTERNS", "pattern_offsets", "start_positions"]

PATTERNS = ("wedge", "grid", "line", "circle")
WEDGE_HALF_ANGLE_RAD = math.radians(45.0)


def _line(count: int, spacing_m: float) -> list[tuple[float, float]]:
    return [((k - (count - 1) / 2.0) * spacing_m, 0.0) for k in range(count)]


def _grid(count: int, spacing_m: float) -> list[tuple[float, float]]:
    cols = math.ceil(math.sqrt(count))
    out = []
    for r in range(math.ceil(count / cols)):
        in_row = min(cols, count - r * cols)
        for c in range(in_row):
            out.append(((c - (in_row - 1) / 2.0) * spacing_m, -r * spacing_m))
    return out


def _wedge(count: int, spacing_m: float) -> list[tuple[float, float]]:
    s, c = math.sin(WEDGE_HALF_ANGLE_RAD), math.cos(WEDGE_HALF_ANGLE_RAD)
    out = [(0.0, 0.0)]
    rank = 1
    while len(out) < count:
        for side in (-1.0, 1.0):  # left arm first
            if len(out) < count:
                out.append((side * rank * spacing_m * s, -rank * spacing_m * c))
        rank += 1
    return out


def _circle(count: int, spacing_m: float) -> list[tuple[float, float]]:
    if count == 1:
        return [(0.0, 0.0)]
    radius = spacing_m / (2.0 * math.sin(math.pi / count))
    return [(radius * math.sin(2 * math.pi * k / count), radius * math.cos(2 * math.pi * k / count))
            for k in range(count)]


def pattern_offsets(pattern: str, count: int, spacing_m: float) -> NDArray[np.float64]:
    """(count, 2): right_m, forward_m of each slot, centred on the reference point."""
    if pattern not in PATTERNS:
        raise ValueError(f"pattern must be one of {', '.join(PATTERNS)} (got {pattern!r})")
    if count < 1:
        raise ValueError(f"count must be >= 1 (got {count})")
    if not spacing_m > 0:
        raise ValueError(f"spacing_m must be > 0 (got {spacing_m})")
    make = {"line": _line, "grid": _grid, "wedge": _wedge, "circle": _circle}[pattern]
    xy = np.array(make(count, spacing_m), dtype=float)
    return xy - xy.mean(axis=0)


def start_positions(offsets: NDArray[np.float64], ref_north_m: float, ref_east_m: float,
                    heading_rad: float, scatter_m: float, seed: int) -> NDArray[np.float64]:
    """(n, 2): north_m, east_m of each UAV at its slot about the reference start, plus a
    normal scatter of `scatter_m` per axis drawn from `seed` (the same scenario, the same
    start)."""
    right, forward = offsets[:, 0], offsets[:, 1]
    cos_h, sin_h = math.cos(heading_rad), math.sin(heading_rad)
    north = ref_north_m + forward * cos_h - right * sin_h
    east = ref_east_m + forward * sin_h + right * cos_h
    ne = np.column_stack([north, east])
    if scatter_m > 0:
        ne = ne + np.random.default_rng([int(seed), 12]).normal(0.0, scatter_m, ne.shape)
    return ne
