"""Compiled inner loops (numba) of the hot paths: validating moved positions, and warm
tessellation's control points and frames.

Imported on first use (``from lattice_core import kernels`` inside the functions that need it),
so that importing lattice_core does not import numba (about 0.8 s).

Warm tessellation (new positions, same plan) is two sparse products (the M1 points, then the
control points), two dense products and then elementwise work per sample: a gather, a cross
product, a norm, a degeneracy test, a division and the writes into interleaved (N, 3) rows.
numpy makes one pass over memory for each of those, about twenty in all; at n = 4 they cost
more than the products. Here each is one pass. The dense products stay with BLAS, which is
much faster at them than a loop.

Control points accumulate in float64 whatever the output type (rounded once when stored);
frames are computed in the precision of the products. Compiled on first use and cached on disk
next to this module (``cache=True``).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_jit = numba.njit(cache=True, nogil=True, boundscheck=False)


@_jit
def first_degenerate_face(offsets, indices, vertices) -> int:  # pragma: no cover - compiled
    """The first face whose vector area is at most 1e-12 of its longest edge squared, or -1:
    the compiled twin of :func:`lattice_core.mesh.first_degenerate_face`, for moved positions.

    Every warm re-tessellation validates the moved positions, and numpy's dozen passes over
    the half-edges cost more than the rest of a small mesh's tessellation.
    """
    for f in range(len(offsets) - 1):
        start, end = offsets[f], offsets[f + 1]
        a = indices[start]
        ax, ay, az = vertices[a, 0], vertices[a, 1], vertices[a, 2]
        cx = cy = cz = 0.0
        longest2 = 0.0
        for h in range(start, end):
            i, j = indices[h], indices[h + 1 if h + 1 < end else start]
            sx, sy, sz = vertices[i, 0] - ax, vertices[i, 1] - ay, vertices[i, 2] - az
            dx, dy, dz = vertices[j, 0] - ax, vertices[j, 1] - ay, vertices[j, 2] - az
            cx += sy * dz - sz * dy
            cy += sz * dx - sx * dz
            cz += sx * dy - sy * dx
            ex, ey, ez = dx - sx, dy - sy, dz - sz
            longest2 = max(longest2, ex * ex + ey * ey + ez * ez)
        area = math.sqrt(cx * cx + cy * cy + cz * cz)
        if area <= 1e-12 * longest2:
            return f
    return -1


@_jit
def _csr_times(indptr, indices, data, vertices, out):  # pragma: no cover - compiled
    """out (R, 3) = M @ vertices for the CSR matrix M (R, V) given by its three arrays."""
    for r in range(len(indptr) - 1):
        x = 0.0
        y = 0.0
        z = 0.0
        for jj in range(indptr[r], indptr[r + 1]):
            j = indices[jj]
            w = data[jj]
            x += w * vertices[j, 0]
            y += w * vertices[j, 1]
            z += w * vertices[j, 2]
        out[r, 0] = x
        out[r, 1] = y
        out[r, 2] = z


@_jit
def control_points(
    m1_indptr, m1_indices, m1_data, indptr, indices, data, source, vertices, out
):  # pragma: no cover - compiled
    """out (3, P, 20): the control points of every sub-patch.

    First the M1 points (the ``m1_*`` CSR, over the lattice vertices), then each distinct
    control point once from them (the CSR over M1 points; sub-patches share about half their
    control points), copied into the slots that use it. Two stages cost fewer multiply-adds
    than the composed rows (spot: 44,584 against 61,686).
    """
    m1 = np.empty((len(m1_indptr) - 1, 3))
    _csr_times(m1_indptr, m1_indices, m1_data, vertices, m1)
    distinct = np.empty((len(indptr) - 1, 3))
    _csr_times(indptr, indices, data, m1, distinct)
    for p in range(out.shape[1]):
        for s in range(20):
            d = source[20 * p + s]
            for c in range(3):
                out[c, p, s] = distinct[d, c]


@_jit
def frame_limits(control, corner_slots, threshold, floor, usable, weak):  # pragma: no cover
    """Per sub-patch bounds on |du x dv|^2 (P,) from the corner-net diagonals of control
    (3, P, 20): a frame is usable above ``usable``, and weak at or below ``weak`` (both arrays
    in the products' type).

    For a square of side a both squared diagonals sum to 4 a^2, and (|du| + |dv|)^4 is about
    their square, so the bounds are threshold and 1e-6 times it, with no per-sample lengths.
    Patches whose diagonals are within ``floor`` of zero have no usable frame.
    """
    s0, s1, s2, s3 = corner_slots[0], corner_slots[1], corner_slots[2], corner_slots[3]
    for p in range(control.shape[1]):
        diagonals = 0.0
        for c in range(3):
            d02 = control[c, p, s0] - control[c, p, s2]
            d13 = control[c, p, s1] - control[c, p, s3]
            diagonals += d02 * d02 + d13 * d13
        scale4 = diagonals * diagonals
        usable[p] = threshold * scale4 if diagonals > floor * floor else np.inf
        weak[p] = 1e-6 * scale4


@_jit
def _cross(ux, uy, uz, vx, vy, vz):  # pragma: no cover - compiled
    """du x dv and its squared length."""
    nx = uy * vz - uz * vy
    ny = uz * vx - ux * vz
    nz = ux * vy - uy * vx
    return nx, ny, nz, nx * nx + ny * ny + nz * nz


@_jit
def _unit_if(nx, ny, nz, length2, ok, one):  # pragma: no cover - compiled
    """The normal made unit where ``ok``, else as it is (for the caller's fallbacks).

    ``one`` has the products' type, so single precision stays single: mixing in float64 would
    cost conversions whose false register dependencies serialise the samples (1.6x slower).
    """
    if ok:
        inverse = one / np.sqrt(length2)
        return nx * inverse, ny * inverse, nz * inverse
    return nx, ny, nz


@_jit
def rim_frames(
    grid, columns, order, home, usable_limit, weak_limit, points, normals, usable, weak, one
):  # pragma: no cover - compiled
    """Rim vertices from a sample-major product: grid (9, M) holds rows x, du_x, dv_x, y, ...,
    dv_z; vertex i is column ``columns[i]`` of sub-patch ``home[i]``, whose bounds are
    ``usable_limit`` and ``weak_limit`` (:func:`frame_limits`); ``one`` is 1 in grid's type.
    Writes points, normals (n, 3), usable and weak (n,); normals are unit where usable, du x dv
    otherwise.

    Visits the vertices in ``order`` (by column), so the reads from the product, which is larger
    than the cache, run forward; the writes, into smaller arrays, jump instead.
    """
    for i in order:
        c = columns[i]
        p = home[i]
        nx, ny, nz, length2 = _cross(
            grid[1, c], grid[4, c], grid[7, c], grid[2, c], grid[5, c], grid[8, c]
        )
        ok = length2 > usable_limit[p]
        nx, ny, nz = _unit_if(nx, ny, nz, length2, ok, one)
        points[i, 0] = grid[0, c]
        points[i, 1] = grid[3, c]
        points[i, 2] = grid[6, c]
        normals[i, 0] = nx
        normals[i, 1] = ny
        normals[i, 2] = nz
        usable[i] = ok
        weak[i] = length2 <= weak_limit[p]


@_jit
def inner_frames(grid, usable_limit, points, normals, usable, one):  # pragma: no cover - compiled
    """Inner samples of b patches from a patch-major product.

    grid (3 b, 3 K): row c b + p, column t K + k is coordinate c of kind t (value, d/du, d/dv)
    at inner sample k of patch p; usable_limit (b,) the patches' bounds (:func:`frame_limits`);
    ``one`` is 1 in grid's type. Writes points, normals (b, K, 3) and usable (b, K).
    """
    b = len(usable_limit)
    K = grid.shape[1] // 3
    for p in range(b):
        limit = usable_limit[p]
        rx, ry, rz = p, b + p, 2 * b + p
        for k in range(K):
            ux, uy, uz = grid[rx, K + k], grid[ry, K + k], grid[rz, K + k]
            vx, vy, vz = grid[rx, 2 * K + k], grid[ry, 2 * K + k], grid[rz, 2 * K + k]
            nx, ny, nz, length2 = _cross(ux, uy, uz, vx, vy, vz)
            ok = length2 > limit
            nx, ny, nz = _unit_if(nx, ny, nz, length2, ok, one)
            points[p, k, 0] = grid[rx, k]
            points[p, k, 1] = grid[ry, k]
            points[p, k, 2] = grid[rz, k]
            normals[p, k, 0] = nx
            normals[p, k, 1] = ny
            normals[p, k, 2] = nz
            usable[p, k] = ok
