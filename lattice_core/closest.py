"""Exact closest points on a triangle mesh: a bounding-volume hierarchy walked per query point.

The hierarchy splits the triangles at the median centroid along the longest axis until four or
fewer remain, so its depth is at most log2(F) and a walk needs a fixed stack. A query visits the
nearer child first and skips every box farther than the best distance found, so it measures a
handful of triangles. The distance to a triangle is exact: the foot on its plane when that falls
inside, else the nearest clamped foot on its three edges (which also covers degenerate
triangles, whose plane foot is undefined).

Build and queries are compiled (numba, cached on disk next to this module) because the hot loop
is per point; imported on first use, as ``lattice_core.kernels`` is.
"""

from __future__ import annotations

import numba
import numpy as np

LEAF_SIZE = 4
# Slivers (sine of the corner angle below 1e-6) get no plane foot: their barycentrics are noise,
# and their edges are as close as any point on them.
SLIVER = 1e-12

_jit = numba.njit(cache=True, nogil=True, boundscheck=False)


@_jit
def _build(corners):  # pragma: no cover - compiled
    """Node boxes (N, 2, 3), children (N, 2) (-1 for leaves), leaf ranges (N, 2), triangle order."""
    n_tri = len(corners)
    centroid = np.empty((n_tri, 3))
    for t in range(n_tri):
        for k in range(3):
            centroid[t, k] = (corners[t, 0, k] + corners[t, 1, k] + corners[t, 2, k]) / 3.0
    order = np.arange(n_tri)
    capacity = 2 * n_tri  # a binary tree with leaves of >= 1 triangle
    box = np.empty((capacity, 2, 3))
    child = np.full((capacity, 2), -1, dtype=np.int64)
    span = np.empty((capacity, 2), dtype=np.int64)
    todo = np.empty((128, 3), dtype=np.int64)  # (node, start, end); depth <= log2(F) + 1
    todo[0, 0], todo[0, 1], todo[0, 2] = 0, 0, n_tri
    depth = 1
    n_nodes = 1
    while depth > 0:
        depth -= 1
        node, start, end = todo[depth, 0], todo[depth, 1], todo[depth, 2]
        span[node, 0], span[node, 1] = start, end
        lo = np.full(3, np.inf)
        hi = np.full(3, -np.inf)
        clo = np.full(3, np.inf)
        chi = np.full(3, -np.inf)
        for i in range(start, end):
            t = order[i]
            for k in range(3):
                for c in range(3):
                    lo[k] = min(lo[k], corners[t, c, k])
                    hi[k] = max(hi[k], corners[t, c, k])
                clo[k] = min(clo[k], centroid[t, k])
                chi[k] = max(chi[k], centroid[t, k])
        box[node, 0], box[node, 1] = lo, hi
        if end - start <= LEAF_SIZE:
            continue
        axis = np.argmax(chi - clo)
        part = order[start:end]
        order[start:end] = part[np.argsort(centroid[part, axis], kind="mergesort")]
        middle = (start + end) // 2
        left, right = n_nodes, n_nodes + 1
        n_nodes += 2
        child[node, 0], child[node, 1] = left, right
        todo[depth, 0], todo[depth, 1], todo[depth, 2] = left, start, middle
        todo[depth + 1, 0], todo[depth + 1, 1], todo[depth + 1, 2] = right, middle, end
        depth += 2
    return box[:n_nodes].copy(), child[:n_nodes].copy(), span[:n_nodes].copy(), order


@_jit
def _box_distance2(box, node, px, py, pz):  # pragma: no cover - compiled
    d = 0.0
    for k, x in ((0, px), (1, py), (2, pz)):
        if x < box[node, 0, k]:
            d += (box[node, 0, k] - x) ** 2
        elif x > box[node, 1, k]:
            d += (x - box[node, 1, k]) ** 2
    return d


@_jit
def _segment(px, py, pz, sx, sy, sz, ex, ey, ez):  # pragma: no cover - compiled
    """Squared distance and foot of p on the segment from s along e."""
    length2 = ex * ex + ey * ey + ez * ez
    t = 0.0
    if length2 > 0.0:
        t = ((px - sx) * ex + (py - sy) * ey + (pz - sz) * ez) / length2
        t = min(1.0, max(0.0, t))
    fx, fy, fz = sx + t * ex, sy + t * ey, sz + t * ez
    return (fx - px) ** 2 + (fy - py) ** 2 + (fz - pz) ** 2, fx, fy, fz


@_jit
def _triangle(corners, t, px, py, pz):  # pragma: no cover - compiled
    """Squared distance and foot of p on triangle t."""
    ax, ay, az = corners[t, 0, 0], corners[t, 0, 1], corners[t, 0, 2]
    ux, uy, uz = corners[t, 1, 0] - ax, corners[t, 1, 1] - ay, corners[t, 1, 2] - az
    vx, vy, vz = corners[t, 2, 0] - ax, corners[t, 2, 1] - ay, corners[t, 2, 2] - az
    nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    nn = nx * nx + ny * ny + nz * nz
    qx, qy, qz = px - ax, py - ay, pz - az
    if nn > SLIVER * (ux * ux + uy * uy + uz * uz) * (vx * vx + vy * vy + vz * vz):
        # Barycentrics of the plane foot from the sub-triangle areas (Ericson 3.4).
        b = ((qy * vz - qz * vy) * nx + (qz * vx - qx * vz) * ny + (qx * vy - qy * vx) * nz) / nn
        c = ((uy * qz - uz * qy) * nx + (uz * qx - ux * qz) * ny + (ux * qy - uy * qx) * nz) / nn
        if b >= 0.0 and c >= 0.0 and b + c <= 1.0:
            fx, fy, fz = ax + b * ux + c * vx, ay + b * uy + c * vy, az + b * uz + c * vz
            return (fx - px) ** 2 + (fy - py) ** 2 + (fz - pz) ** 2, fx, fy, fz
    best = _segment(px, py, pz, ax, ay, az, ux, uy, uz)
    other = _segment(px, py, pz, ax, ay, az, vx, vy, vz)
    if other[0] < best[0]:
        best = other
    bx, by, bz = ax + ux, ay + uy, az + uz
    other = _segment(px, py, pz, bx, by, bz, vx - ux, vy - uy, vz - uz)
    if other[0] < best[0]:
        best = other
    return best


@_jit
def _query(corners, box, child, span, order, points, feet, tri, d2):  # pragma: no cover
    stack = np.empty(128, dtype=np.int64)
    for i in range(len(points)):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        best = np.inf
        bx = by = bz = 0.0
        bt = -1
        stack[0] = 0
        top = 1
        while top > 0:
            top -= 1
            node = stack[top]
            if _box_distance2(box, node, px, py, pz) >= best:
                continue
            left = child[node, 0]
            if left < 0:
                for j in range(span[node, 0], span[node, 1]):
                    t = order[j]
                    dist2, fx, fy, fz = _triangle(corners, t, px, py, pz)
                    if dist2 < best:
                        best, bx, by, bz, bt = dist2, fx, fy, fz, t
                continue
            right = child[node, 1]
            # Push the farther child first so the nearer one is walked first.
            if _box_distance2(box, left, px, py, pz) <= _box_distance2(box, right, px, py, pz):
                stack[top], stack[top + 1] = right, left
            else:
                stack[top], stack[top + 1] = left, right
            top += 2
        feet[i, 0], feet[i, 1], feet[i, 2] = bx, by, bz
        tri[i] = bt
        d2[i] = best


class TriangleClosestPoints:
    """Exact closest points on a fixed triangle mesh (hierarchy built once, many queries).

    Args:
        vertices: (V, 3) float64; faces: (F, 3) int64, already validated (at least one face).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self._corners = np.ascontiguousarray(vertices[faces], dtype=np.float64)
        self._box, self._child, self._span, self._order = _build(self._corners)

    def __call__(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closest points (n, 3), their triangles (n,) and distances (n,) of finite points."""
        points = np.ascontiguousarray(points, dtype=np.float64)
        n = len(points)
        feet = np.empty((n, 3))
        tri = np.empty(n, dtype=np.int64)
        d2 = np.empty(n)
        _query(
            self._corners, self._box, self._child, self._span, self._order, points, feet, tri, d2
        )
        return feet, tri, np.sqrt(d2)
