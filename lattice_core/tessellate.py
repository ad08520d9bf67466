"""Index-shared tessellation plans: which sub-patch sample becomes which output vertex.

A plan depends only on the rounding stencil (topology and weights) and the tessellation number n,
never on positions, so it is built once and reused for every frame. Output vertices are keyed
as in docs/rounding.md §3.9: sub-patch corners by their M1 face, side samples by (M1 edge, index
counted from the lower-id end face), inner samples by (patch, i, j). Two keyings are built:

* the *split* keying, where the two sheets of a crease have their own vertices (for rendering
  with the normal jump), and
* the *welded* keying, where crease and boundary keys are canonical (lattice edge or lattice
  vertex), so a closed lattice gives a closed 2-manifold triangle mesh.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import scipy.sparse as sp

from lattice_core import gregory
from lattice_core.rounding import RoundingStencil


@dataclass(frozen=True, eq=False)
class TessellationPlan:
    """Everything tessellation number n needs besides the control points.

    Split vertices come in two blocks. The *rim* (sub-patch corners and side samples, shared
    between patches) comes first; the *inner* block follows, patch-major: inner sample ``k`` of
    patch ``p`` is split vertex ``n_rim + p * (n - 1)^2 + k`` (and welded vertex
    ``n_rim_welded + p * (n - 1)^2 + k``), in the order of ``inner_samples``. So the inner block is
    one dense product with no gather, and only the rim needs gathering and welding.

    Attributes:
        n: tessellation number.
        rim_basis: (3 Kr, 20) Gregory basis at the rim samples: values, d/du, d/dv.
        inner_basis: (20, 3 Ki) the basis at the inner samples, transposed: values, d/du, d/dv.
        inner_samples: (Ki,) grid samples s = j (n+1) + i with 0 < i, j < n, in block order.
        home_patch, home_sample: (Ns,) where each split vertex is evaluated.
        n_rim: split vertices in the rim block.
        rim_flat: (n_rim,) ``rim sample index * P + home_patch``, the column of each rim vertex
            in a (rim samples x patches) grid flattened sample-major.
        rim_order: (n_rim,) rim vertices by increasing ``rim_flat``.
        split_faces: (T, 3) triangles over split vertices (consistently oriented).
        weld: (Ns,) welded vertex of each split vertex (the identity without creases/boundaries
            that merge anything).
        n_welded: number of welded vertices; n_rim_welded of them weld rim vertices.
        faces: (T, 3) triangles over welded vertices.
        rim_weld_matrix: (n_rim_welded, n_rim) CSR summing split rim rows into welded rows, None
            if the weld is the identity.
        corner_rows, corner_faces: split vertices that are sub-patch corners, and their M1 face.
    """

    n: int
    rim_basis: np.ndarray
    inner_basis: np.ndarray
    inner_samples: np.ndarray
    home_patch: np.ndarray
    home_sample: np.ndarray
    n_rim: int
    rim_flat: np.ndarray
    rim_order: np.ndarray
    split_faces: np.ndarray
    weld: np.ndarray
    n_welded: int
    n_rim_welded: int
    faces: np.ndarray
    rim_weld_matrix: sp.csr_matrix | None
    corner_rows: np.ndarray
    corner_faces: np.ndarray

    def bases_as(self, dtype: npt.DTypeLike) -> tuple[np.ndarray, np.ndarray]:
        """(rim_basis, inner_basis) in ``dtype`` (float64 as built; others converted once)."""
        if np.dtype(dtype) == self.rim_basis.dtype:
            return self.rim_basis, self.inner_basis
        cache = self.__dict__.setdefault("_bases_by_dtype", {})
        key = np.dtype(dtype).str
        if key not in cache:
            cache[key] = (self.rim_basis.astype(dtype), self.inner_basis.astype(dtype))
        return cache[key]


def build_plan(stencil: RoundingStencil, n: int) -> TessellationPlan:
    if int(n) != n or n < 1:
        raise ValueError(f"tessellation number n={n!r} must be an integer >= 1")
    n = int(n)
    m1 = stencil.m1
    n_real = stencil.n_real_m1_faces
    is_ghost_face = np.arange(m1.n_faces) >= n_real

    # Split keying: faces and edges as they are.
    split_ids = _grid_ids(stencil, n, np.arange(m1.n_faces), np.arange(m1.n_edges))
    split, first = _compact(split_ids)
    n_split = len(first)
    samples = (n + 1) ** 2
    P = stencil.n_patches
    home_patch, home_sample = np.divmod(first, samples)
    if is_ghost_face.any():
        weld = _weld(stencil, n, is_ghost_face, first)
        n_welded = int(weld.max()) + 1
    else:  # no boundary and no crease: the welded keying is the split one
        weld, n_welded = np.arange(n_split), n_split

    # Inner samples have keys of their own, numbered after every rim key (see _grid_ids), so
    # they form the patch-major tail of both keyings.
    t = np.arange(1, n)
    inner_samples = (t[:, None] * (n + 1) + t[None, :]).ravel()
    n_inner = P * len(inner_samples)
    n_rim, n_rim_welded = n_split - n_inner, n_welded - n_inner
    tail = np.arange(n_inner)
    if not (
        np.array_equal(split[:, inner_samples].ravel(), n_rim + tail)
        and np.array_equal(weld[n_rim:], n_rim_welded + tail)
    ):
        raise AssertionError("inner samples are not the patch-major tail of the keying")
    is_rim_sample = np.ones(samples, dtype=bool)
    is_rim_sample[inner_samples] = False
    rim_samples = np.flatnonzero(is_rim_sample)
    rim_index = np.cumsum(is_rim_sample) - 1
    rim_weld_matrix = None
    if n_welded != n_split:
        rim_weld_matrix = sp.csr_matrix(
            (np.ones(n_rim), (weld[:n_rim], np.arange(n_rim))), shape=(n_rim_welded, n_rim)
        )
    corner_face = np.full(n_split, -1, dtype=np.int64)
    for k, s in enumerate([0, n, samples - 1, samples - 1 - n]):  # (0,0), (n,0), (n,n), (0,n)
        corner_face[split[:, s]] = stencil.patch_faces[:, k]
    corner_rows = np.flatnonzero(corner_face >= 0)

    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="xy")
    s00 = (j * (n + 1) + i).ravel()
    s10, s01, s11 = s00 + 1, s00 + n + 1, s00 + n + 2
    # Each grid quad (s00, s10, s11, s01) as the triangles (s00, s10, s11), (s00, s11, s01).
    corners = np.stack([s00, s10, s11, s00, s11, s01], axis=1)
    tris = split[:, corners].reshape(-1, 3)
    u, v = gregory.grid(n)
    rim_u, rim_v = u[rim_samples], v[rim_samples]
    rim_flat = rim_index[home_sample[:n_rim]] * P + home_patch[:n_rim]
    inner_u, inner_v = u[inner_samples], v[inner_samples]
    return TessellationPlan(
        n=n,
        rim_basis=np.concatenate(gregory.basis(rim_u, rim_v)),
        inner_basis=np.ascontiguousarray(np.concatenate(gregory.basis(inner_u, inner_v)).T),
        inner_samples=inner_samples,
        home_patch=home_patch,
        home_sample=home_sample,
        n_rim=n_rim,
        rim_flat=rim_flat,
        rim_order=np.argsort(rim_flat),
        split_faces=tris,
        weld=weld,
        n_welded=n_welded,
        n_rim_welded=n_rim_welded,
        faces=weld[tris],
        rim_weld_matrix=rim_weld_matrix,
        corner_rows=corner_rows,
        corner_faces=corner_face[corner_rows],
    )


def _compact(ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ids renumbered 0.. in increasing key order, flat index of each key's first sample).

    What ``np.unique(ids, return_index=True, return_inverse=True)`` gives, by counting: the
    keys are dense (below the number of samples plus the shared keys), so no sort is needed.
    """
    flat = ids.ravel()
    present = np.zeros(int(flat.max()) + 1, dtype=bool)
    present[flat] = True
    rank = np.cumsum(present) - 1
    renumbered = rank[flat]
    first = np.full(int(rank[-1]) + 1, len(flat))
    np.minimum.at(first, renumbered, np.arange(len(flat)))
    return renumbered.reshape(ids.shape), first


def _weld(stencil: RoundingStencil, n: int, is_ghost_face: np.ndarray, first: np.ndarray):
    """Welded vertex of every split vertex (``first``: a sample of each, flat in (P, samples)).

    The welded keying keys ghost faces and the boundary curves between two ghost faces
    canonically (lattice edge or vertex), so the sheets of a crease and the two sides of a
    boundary share their vertices. Welded ids are numbered in order of first appearance among
    split vertices, so that the weld is the identity wherever nothing merges.
    """
    m1 = stencil.m1
    n_real = stencil.n_real_m1_faces
    face_key = np.where(is_ghost_face, n_real + stencil.ghost_key, np.arange(m1.n_faces))
    e_faces = _edge_faces(m1)
    ghost_edge = is_ghost_face[e_faces[:, 0]] & is_ghost_face[e_faces[:, 1]]
    ends = m1.edges
    real_end = np.where(ends[:, 0] < len(stencil.patch_vertex), ends[:, 0], ends[:, 1])
    edge_key = np.arange(m1.n_edges)
    edge_key[ghost_edge] = m1.n_edges + stencil.vertex_key_of_m1[real_end[ghost_edge]]
    weld_key = _grid_ids(stencil, n, face_key, edge_key).ravel()[first]
    _, first_of_key, key_of_split = np.unique(weld_key, return_index=True, return_inverse=True)
    rank = np.empty(len(first_of_key), dtype=np.int64)
    rank[np.argsort(first_of_key, kind="stable")] = np.arange(len(first_of_key))
    return rank[key_of_split]


def _edge_faces(m1) -> np.ndarray:
    """(E1, 2) the faces on either side of every M1 edge (-1 where there is none)."""
    out = np.full((m1.n_edges, 2), -1, dtype=np.int64)
    order = np.argsort(m1.he_edge, kind="stable")
    e = m1.he_edge[order]
    first = np.ones(len(e), dtype=bool)
    first[1:] = e[1:] != e[:-1]
    out[e[first], 0] = m1.he_face[order[first]]
    out[e[~first], 1] = m1.he_face[order[~first]]
    return out


def _grid_ids(stencil: RoundingStencil, n: int, face_key, edge_key) -> np.ndarray:
    """(P, (n+1)^2) vertex key of every grid sample of every patch (not yet compacted)."""
    P = stencil.n_patches
    faces = face_key[stencil.patch_faces]  # (P, 4)
    edges = edge_key[stencil.patch_edges]  # (P, 4)
    n1 = n + 1
    ids = np.empty((P, n1 * n1), dtype=np.int64)
    n_face_keys = int(face_key.max()) + 1
    n_edge_keys = int(edge_key.max()) + 1
    curve_base = n_face_keys
    inner_base = curve_base + n_edge_keys * max(n - 1, 0)
    for k, s in enumerate([0, n, n1 * n1 - 1, n1 * n1 - 1 - n]):
        ids[:, s] = faces[:, k]
    if n > 1:
        t = np.arange(1, n)
        # (side, start corner, end corner, sample indices along the side)
        sides = [
            (0, 0, 1, t),  # v = 0: i = t, j = 0
            (1, 1, 2, t * n1 + n),  # u = 1: i = n, j = t
            (2, 3, 2, n * n1 + t),  # v = 1: i = t, j = n
            (3, 0, 3, t * n1),  # u = 0: i = 0, j = t
        ]
        for side, a, b, samples in sides:
            forward = faces[:, a] < faces[:, b]
            along = np.where(forward[:, None], t[None, :], n - t[None, :])
            ids[:, samples] = curve_base + edges[:, side, None] * (n - 1) + along - 1
        ii, jj = np.meshgrid(t, t, indexing="xy")
        inner = (jj * n1 + ii).ravel()
        local = ((jj - 1) * (n - 1) + (ii - 1)).ravel()
        ids[:, inner] = inner_base + np.arange(P)[:, None] * (n - 1) ** 2 + local[None, :]
    return ids
