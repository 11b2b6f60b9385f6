"""Optimal box-to-track matching without scipy: the tracker's matrices are small and sparse.

The tracker matched with scipy's `linear_sum_assignment`, and `import scipy.optimize` takes
0.5-0.8 s of a 2-core CPU: it landed on a video's second frame (the first with tracks), a stall
of several frames on a live stream and a third of `detect`'s start-up. The problems it solves
are tiny: a pair counts only at IoU >= the gate, so the matrix splits into groups of
overlapping tracks and boxes, nearly all one track and one box. Each group is solved exactly:
a lone pair is kept, one track or one box takes its best partner, larger groups go through the
Hungarian method below (vectorised over columns).
"""

from __future__ import annotations

import numpy as np


def max_iou_matching(iou: np.ndarray, min_iou: float) -> tuple[np.ndarray, np.ndarray]:
    """The one-to-one matching of rows to columns with the largest total IoU among pairs with
    IoU >= min_iou: (rows, cols) index arrays, sorted by row.

    Pairs under the gate never count, so a pair below it is never bought at the cost of one
    above it (a full assignment with the misses dropped afterwards can do that).
    """
    iou = np.asarray(iou, np.float64)
    weight = np.where(iou >= min_iou, iou, 0.0)
    edges = weight > 0
    # a pair whose row and column have no other edge is matched as it stands (most of them)
    alone = edges & (edges.sum(1, keepdims=True) == 1) & (edges.sum(0, keepdims=True) == 1)
    pairs = list(zip(*(a.tolist() for a in np.nonzero(alone)), strict=True))
    for rows, cols in _groups(edges & ~alone):
        sub = weight[np.ix_(rows, cols)]
        if len(rows) == 1 or len(cols) == 1:  # one side alone: its best partner is optimal
            r, c = np.unravel_index(np.argmax(sub), sub.shape)
            pairs.append((rows[r], cols[c]))
        else:
            r, c = _min_cost_assignment(-sub)
            keep = sub[r, c] > 0  # a zero-weight pair filled a slot: not a match
            pairs.extend(zip(rows[r[keep]].tolist(), cols[c[keep]].tolist(), strict=True))
    out = np.array(sorted(pairs), np.int64).reshape(-1, 2)
    return out[:, 0], out[:, 1]


def _groups(edges: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Connected components of the bipartite graph `edges` (R, C) bool: (rows, cols) each."""
    n_rows = edges.shape[0]
    parent = list(range(n_rows + edges.shape[1]))  # rows, then columns as n_rows + c

    def root(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    rows, cols = np.nonzero(edges)
    for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
        parent[root(r)] = root(n_rows + c)
    members: dict[int, tuple[list[int], list[int]]] = {}
    for r in np.unique(rows).tolist():
        members.setdefault(root(r), ([], []))[0].append(r)
    for c in np.unique(cols).tolist():
        members.setdefault(root(n_rows + c), ([], []))[1].append(c)
    return [(np.array(r, np.int64), np.array(c, np.int64)) for r, c in members.values()]


def _min_cost_assignment(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-cost assignment of every row of the smaller side (Hungarian method with
    potentials, O(n^2 m), the inner loop over columns in numpy): (rows, cols) sorted by row."""
    if cost.shape[0] > cost.shape[1]:
        cols, rows = _min_cost_assignment(cost.T)
        order = np.argsort(rows)
        return rows[order], cols[order]
    n, m = cost.shape
    # 1-based as in the textbook form: column 0 is a virtual start, row_of[j] == 0 means free
    cost = np.hstack([np.zeros((n, 1)), cost])  # (n, m + 1), column 0 never chosen
    u = np.zeros(n + 1)
    v = np.zeros(m + 1)
    row_of = np.zeros(m + 1, np.int64)
    way = np.zeros(m + 1, np.int64)
    for i in range(1, n + 1):
        row_of[0] = i
        j0 = 0
        min_v = np.full(m + 1, np.inf)
        used = np.zeros(m + 1, bool)
        while True:  # grow a shortest augmenting path from row i until it reaches a free column
            used[j0] = True
            reduced = cost[row_of[j0] - 1] - u[row_of[j0]] - v  # (m + 1,)
            free = ~used
            free[0] = False
            better = free & (reduced < min_v)
            min_v[better] = reduced[better]
            way[better] = j0
            j1 = int(np.argmin(np.where(free, min_v, np.inf)))
            delta = min_v[j1]
            u[row_of[used]] += delta
            v[used] -= delta
            min_v[free] -= delta
            j0 = j1
            if row_of[j0] == 0:
                break
        while j0:  # flip the path
            j1 = way[j0]
            row_of[j0] = row_of[j1]
            j0 = j1
    cols = np.flatnonzero(row_of[1:])
    rows = row_of[1:][cols] - 1
    order = np.argsort(rows)
    return rows[order], cols[order]
