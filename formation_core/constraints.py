"""Pair constraints between UAVs (paper (13)-(14), MODEL.md §4).

Like `threats`, each function runs on numpy arrays and compiled on scalars.
"""

from __future__ import annotations

import numpy as np
from numba.extending import register_jitable

COMM_NONE, COMM_ALL_PAIRS, COMM_CONNECTED = 0, 1, 2
COMM_MODES = {"all_pairs": COMM_ALL_PAIRS, "connected": COMM_CONNECTED}


@register_jitable
def collision_violation(d_m, d_safe_m, margin_m):  # type: ignore[no-untyped-def]
    """(13): d_ij >= d_safe (+ margin). Metres short of it, 0 when safe."""
    return np.maximum(0.0, d_safe_m + margin_m - d_m)


@register_jitable
def comm_violation(d_m, d_com_m, margin_m):  # type: ignore[no-untyped-def]
    """(14): d_ij <= d_com (- margin). Metres beyond it, 0 when in range."""
    return np.maximum(0.0, d_m - (d_com_m - margin_m))


def components(adjacency: np.ndarray) -> np.ndarray:
    """Connected-component label of every node of an undirected graph (labels 0..C-1,
    numbered in order of their lowest node)."""
    n = adjacency.shape[0]
    label = np.full(n, -1, dtype=np.int64)
    c = 0
    for start in range(n):
        if label[start] >= 0:
            continue
        stack = [start]
        label[start] = c
        while stack:
            k = stack.pop()
            for j in np.flatnonzero(adjacency[k] & (label < 0)):
                label[j] = c
                stack.append(int(j))
        c += 1
    return label
