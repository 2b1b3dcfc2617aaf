"""Exact k nearest neighbours on a uniform voxel grid, compiled with numba.

The pipeline asks for the nearest neighbours of a few thousand points per
person and frame (SOR of the person cloud; ICP/MICP correspondences). Open3D's
tree answers exactly but costs a tensor conversion per call and runs a TBB
team that competes with the segmentation thread on 2 cores. A person cloud
is a surface with near-uniform spacing, so a dense voxel grid finds the k
nearest of a point near it among a few dozen candidates.

Exactness: a query that has searched every cell within Chebyshev distance
``r`` of its own cell has seen every point closer than ``r * cell`` (the
faces of the searched cube lie at least that far away), so once the k-th
best squared distance is below ``(r * cell)^2`` the answer is the exact k
nearest (up to the order of exact ties, which no two trees share either).
A query that would need more than ``max_shells`` further shells (a point
far from the cloud) is reported unresolved, and the caller asks a tree.
"""

from __future__ import annotations

import math

import numpy as np

try:
    import numba
except ImportError:  # pragma: no cover - exercised where numba is absent
    numba = None

AVAILABLE = numba is not None
"""Without numba the grid is not used: the callers keep their tree (the loops in Python would be far slower)."""

_MAX_CELLS = 1 << 21
"""Cap on the dense grid (2 M cells, 16 MB of starts); a cloud spread over a room gets bigger cells."""
_TRIAL_CELL_M = 0.01
_PER_CELL = 3.0
"""Points per occupied cell, per neighbour asked for. Larger cells cost more distances, smaller ones more
cell visits; on the bench trial's clouds (CPU per 2000 queries) k=4: 1.7 ms at 1 per cell, 0.97 at 4,
0.75 at 12; k=10 (SOR): 4.1 at 1, 1.5 at 10, 1.24 at 30."""


def _build_loop(points, per_cell):  # type: ignore[no-untyped-def]
    """Cell size, origin, dims, cell starts and the points sorted by cell (a counting sort)."""
    n = points.shape[0]
    low = np.empty(3)
    high = np.empty(3)
    for a in range(3):
        low[a], high[a] = points[0, a], points[0, a]
    for i in range(n):
        for a in range(3):
            low[a] = min(low[a], points[i, a])
            high[a] = max(high[a], points[i, a])
    extent = np.maximum(high - low, 1e-6)
    floor_cell = (extent[0] * extent[1] * extent[2] / _MAX_CELLS) ** (1.0 / 3.0)
    # Occupied cells of a trial grid give the spacing; on a surface the points per occupied cell grow with
    # the square of the cell size, so one trial gives the size that holds ``per_cell`` points.
    trial = max(_TRIAL_CELL_M, floor_cell)
    dims = np.empty(3, np.int64)
    for a in range(3):
        dims[a] = int(extent[a] / trial) + 1
    seen = np.zeros(dims[0] * dims[1] * dims[2], np.bool_)
    occupied = 0
    for i in range(n):
        c = _cell(points[i, 0], points[i, 1], points[i, 2], low, trial, dims)
        if not seen[c]:
            seen[c] = True
            occupied += 1
    cell = max(trial * math.sqrt(per_cell / (n / occupied)), floor_cell, 1e-4)
    for a in range(3):
        dims[a] = int(extent[a] / cell) + 1
    cells = dims[0] * dims[1] * dims[2]
    starts = np.zeros(cells + 1, np.int64)
    ids = np.empty(n, np.int64)
    for i in range(n):
        ids[i] = _cell(points[i, 0], points[i, 1], points[i, 2], low, cell, dims)
        starts[ids[i] + 1] += 1
    for c in range(cells):
        starts[c + 1] += starts[c]
    fill = starts[:-1].copy()
    order = np.empty(n, np.int64)
    sorted_points = np.empty((n, 3))
    for i in range(n):
        s = fill[ids[i]]
        fill[ids[i]] += 1
        order[s] = i
        for a in range(3):
            sorted_points[s, a] = points[i, a]
    return cell, low, dims, starts, order, sorted_points


def _cell_loop(x, y, z, low, cell, dims):  # type: ignore[no-untyped-def]
    i = min(max(int((x - low[0]) / cell), 0), dims[0] - 1)
    j = min(max(int((y - low[1]) / cell), 0), dims[1] - 1)
    m = min(max(int((z - low[2]) / cell), 0), dims[2] - 1)
    return (i * dims[1] + j) * dims[2] + m


def _scan_loop(c, q0, q1, q2, starts, order, sorted_points, k, best_idx, best_sq, found):  # type: ignore[no-untyped-def]
    """Merge one cell's points into the sorted k best; returns how many are held."""
    for s in range(starts[c], starts[c + 1]):
        e0, e1, e2 = sorted_points[s, 0] - q0, sorted_points[s, 1] - q1, sorted_points[s, 2] - q2
        d = e0 * e0 + e1 * e1 + e2 * e2
        if found < k:
            found += 1
        elif d >= best_sq[k - 1]:
            continue
        j = found - 1
        while j > 0 and best_sq[j - 1] > d:
            best_sq[j] = best_sq[j - 1]
            best_idx[j] = best_idx[j - 1]
            j -= 1
        best_sq[j] = d
        best_idx[j] = order[s]
    return found


def _knn_loop(queries, k, cell, low, dims, starts, order, sorted_points, max_shells, indices, squared):  # type: ignore[no-untyped-def]
    unresolved = np.zeros(queries.shape[0], np.bool_)
    best_idx = np.empty(k, np.int64)
    best_sq = np.empty(k)
    n0, n1, n2 = dims[0], dims[1], dims[2]
    for i in range(queries.shape[0]):
        q0, q1, q2 = queries[i, 0], queries[i, 1], queries[i, 2]
        c0 = int(math.floor((q0 - low[0]) / cell))
        c1 = int(math.floor((q1 - low[1]) / cell))
        c2 = int(math.floor((q2 - low[2]) / cell))
        # Shells nearer than the grid are empty: start at the query's Chebyshev cell distance to it.
        r = max(0, -c0, c0 - (n0 - 1), -c1, c1 - (n1 - 1), -c2, c2 - (n2 - 1))
        found = 0
        extra = 0
        while True:
            lo0, hi0 = max(c0 - r, 0), min(c0 + r, n0 - 1)
            lo1, hi1 = max(c1 - r, 0), min(c1 + r, n1 - 1)
            lo2, hi2 = max(c2 - r, 0), min(c2 + r, n2 - 1)
            for x in range(lo0, hi0 + 1):
                face_x = x == c0 - r or x == c0 + r
                for y in range(lo1, hi1 + 1):
                    row = (x * n1 + y) * n2
                    if face_x or y == c1 - r or y == c1 + r:
                        for z in range(lo2, hi2 + 1):
                            found = _scan(row + z, q0, q1, q2, starts, order, sorted_points, k, best_idx, best_sq, found)
                    else:  # inside the cube's x and y faces: only the two z faces belong to this shell
                        if 0 <= c2 - r <= n2 - 1:
                            found = _scan(row + c2 - r, q0, q1, q2, starts, order, sorted_points, k, best_idx, best_sq,
                                          found)
                        if r > 0 and 0 <= c2 + r <= n2 - 1:
                            found = _scan(row + c2 + r, q0, q1, q2, starts, order, sorted_points, k, best_idx, best_sq,
                                          found)
            covers = c0 - r <= 0 and c0 + r >= n0 - 1 and c1 - r <= 0 and c1 + r >= n1 - 1 and c2 - r <= 0 and c2 + r >= n2 - 1
            radius = r * cell
            if covers or (found == k and best_sq[k - 1] < radius * radius):
                break
            if extra >= max_shells:
                unresolved[i] = True
                break
            extra += 1
            r += 1
        for j in range(k):
            indices[i, j] = best_idx[j]
            squared[i, j] = best_sq[j]
    return unresolved


if numba is not None:
    _cell = numba.njit(cache=True, nogil=True, inline="always")(_cell_loop)
    _scan = numba.njit(cache=True, nogil=True, inline="always")(_scan_loop)
    _build = numba.njit(cache=True, nogil=True)(_build_loop)
    _knn = numba.njit(cache=True, nogil=True)(_knn_loop)


class VoxelGrid:
    """Points sorted into a dense grid of cubic cells sized for ``k`` neighbours (requires numba).

    ``per_cell`` overrides the points per occupied cell the size aims at (default 3 k)."""

    def __init__(self, points: np.ndarray, k: int = 4, per_cell: float | None = None) -> None:
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        if not len(self.points):
            raise ValueError("VoxelGrid of no points")
        self.cell_m, self.low, self.dims, self.starts, self.order, self.sorted_points = _build(self.points, float(per_cell or _PER_CELL * max(k, 3)))

    def knn(self, queries: np.ndarray, k: int, max_shells: int = 1 << 30) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Indices (M, k) into the points and squared distances (M, k), nearest first, and a bool (M,) of the
        queries that needed more than ``max_shells`` shells beyond the first (their rows are not valid)."""
        queries = np.ascontiguousarray(queries, dtype=np.float64)
        k = min(k, len(self.points))
        indices = np.empty((len(queries), k), np.int64)
        squared = np.empty((len(queries), k))
        unresolved = _knn(queries, k, self.cell_m, self.low, self.dims, self.starts, self.order, self.sorted_points,
                          max_shells, indices, squared)
        return indices, squared, unresolved
