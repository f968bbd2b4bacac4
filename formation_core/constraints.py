"""Pair constraints between UAVs (paper (13)-(14), MODEL.md §4).

Like `threats`, each function runs on numpy arrays and compiled on scalars.
"""

from __future__ import annotations

import numpy as np

from formation_core.jitable import register_jitable

KD_TREE_FROM = 64  # points per step from which range links are found by a k-d tree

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


def _closure_labels(adjacency: np.ndarray) -> np.ndarray:
    """(K, N) labels from N (K, K) symmetric adjacencies with self-loops: each step's
    reachability by repeated squaring (at most log2 K products), then every point labelled
    by the rank of its component's lowest point - `components`' numbering."""
    reach = adjacency
    while True:
        nxt = reach @ reach  # boolean: reachable in twice the hops
        if np.array_equal(nxt, reach):
            break
        reach = nxt
    k = reach.shape[1]
    root = reach.argmax(axis=1)  # (N, K): lowest point each point reaches
    rank = np.cumsum(root == np.arange(k), axis=1) - 1
    return np.take_along_axis(rank, root, axis=1).T.astype(np.int64)


def link_components(points_ne: np.ndarray, d_com_m: float) -> np.ndarray:
    """(K, N) component label of each of K points at each of N steps, points linked when at
    most `d_com_m` apart (the same labels as `components` of each step's adjacency).

    Below KD_TREE_FROM points, every step's all-pairs matrix closed by squaring (a few
    small matrix products: no graph object, no per-call validation). From KD_TREE_FROM
    points a k-d tree finds the candidate pairs, and all steps go in one sparse graph (no
    edge joins two steps, so each step's labels are consecutive and only shifted). Either
    way a pair is linked by the same test, np.hypot <= d_com, so the labels do not depend
    on the method.
    """
    pts = np.asarray(points_ne, dtype=float)
    k, n = pts.shape[0], pts.shape[1]
    if k == 0 or n == 0:
        return np.zeros((k, n), dtype=np.int64)
    if k < KD_TREE_FROM:
        d = np.hypot(pts[:, None, :, 0] - pts[None, :, :, 0],
                     pts[:, None, :, 1] - pts[None, :, :, 1])  # (K, K, N)
        # every point its own neighbour, even one whose distances are NaN
        return _closure_labels(np.moveaxis(d <= d_com_m, 2, 0) | np.eye(k, dtype=bool))
    # scipy only here: the processes that never link this many points do not load it
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    ii, jj, ss = [], [], []
    for step in range(n):
        cand = cKDTree(pts[:, step]).query_pairs(d_com_m * (1 + 1e-9) + 1e-6,
                                                 output_type="ndarray")
        if len(cand):
            a, b = cand[:, 0], cand[:, 1]
            ok = np.hypot(pts[a, step, 0] - pts[b, step, 0],
                          pts[a, step, 1] - pts[b, step, 1]) <= d_com_m
            ii.append(a[ok])
            jj.append(b[ok])
            ss.append(np.full(int(ok.sum()), step))
    i = np.concatenate(ii) if ii else np.zeros(0, dtype=np.int64)
    j = np.concatenate(jj) if jj else np.zeros(0, dtype=np.int64)
    s = np.concatenate(ss) if ss else np.zeros(0, dtype=np.int64)
    node_i, node_j = s * k + i, s * k + j  # node of point q at step t: t * K + q
    graph = coo_matrix((np.ones(len(node_i), dtype=np.int8), (node_i, node_j)),
                       shape=(n * k, n * k))
    _, labels = connected_components(graph, directed=False)
    per_step = labels.reshape(n, k)
    return (per_step - per_step.min(axis=1, keepdims=True)).T.astype(np.int64)
