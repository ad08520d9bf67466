"""Rounding: the linear construction from a Lattice mesh to Gregory sub-patch control points.

This is docs/rounding.md §3: one Doo-Sabin corner-point step with rounding weights
(the refined mesh "M1"), a ghost ring on M1's boundary, exact Doo-Sabin limit points and tangent
planes at M1 face centroids, one shared cubic per M1 edge, and one bicubic Gregory sub-patch per
non-ghost M1 vertex with the Loop-Schaefer-Ni-Castano G1 face points.

For fixed topology and weights every quantity is a fixed linear combination of the lattice
vertices, so the whole construction is built once as sparse matrices (:class:`RoundingStencil`)
and positions only flow through them. Every row sums to one (affine invariance).

M1 vertex numbering: corner points q_{f,v} take the id of the lattice half-edge leaving v in f
(0..H-1); each cut half-edge c (boundary or crease, in increasing half-edge order) adds two
boundary points, beta near its source (H + 2r) and near its target (H + 2r + 1); ghost vertices
follow, one per M1 boundary vertex.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from lattice_core.gregory import SLOT_F00_U, SLOT_F03_U, SLOT_F30_U, SLOT_F33_U, slot
from lattice_core.mesh import LatticeMesh
from lattice_core.topology import LatticeMeshError, Topology, build_topology


@dataclass(frozen=True, eq=False)
class RoundingStencil:
    """Sparse linear maps from lattice vertex positions (V, 3) to everything the surface needs.

    Attributes:
        control_over_m1: (D, nM1) CSR; the distinct control points (sub-patches share their
            corners and edge points, see :func:`_patch_controls`) from the M1 vertices.
        control_source: (20 P,) the row of the distinct control points in each sub-patch slot:
            ``control = control_rows[control_source]``.
        m1_point: (nM1, V) CSR; the M1 vertices (ghosts included) from the lattice vertices.
        centroid: (F1, V) CSR; M1 face centroids (exact limit points).
        fourier_cos, fourier_sin: (F1, V) CSR; the Fourier tangents T1, T2 of each M1 face, whose
            cross product is the exact limit normal there.
        vertex_point: (V, V) CSR; R with P0 = R @ X, where each lattice vertex lands.
        patch_faces: (P, 4) M1 faces at the sub-patch corners (0,0), (1,0), (1,1), (0,1).
        patch_edges: (P, 4) M1 edges of the sides v=0, u=1, v=1, u=0.
        patch_vertex: (P,) M1 vertex of each sub-patch.
        patch_lattice_face: (P,) lattice face each sub-patch belongs to.
        m1: topology of M1 with its ghost ring.
        n_real_m1_faces: M1 faces before the ghost quads (ids >= it are ghosts).
        ghost_key: (F1,) canonical id of each ghost face (shared by the two sheets of a crease),
            -1 for real faces.
        vertex_key_of_m1: (nM1,) canonical id of M1 boundary points (lattice edge, endpoint),
            -1 elsewhere.
    """

    control_over_m1: sp.csr_matrix
    control_source: np.ndarray
    m1_point: sp.csr_matrix
    centroid: sp.csr_matrix
    fourier_cos: sp.csr_matrix
    fourier_sin: sp.csr_matrix
    vertex_point: sp.csr_matrix
    patch_faces: np.ndarray
    patch_edges: np.ndarray
    patch_vertex: np.ndarray
    patch_lattice_face: np.ndarray
    m1: Topology
    n_real_m1_faces: int
    ghost_key: np.ndarray
    vertex_key_of_m1: np.ndarray

    @property
    def n_patches(self) -> int:
        return len(self.patch_vertex)

    @cached_property
    def control_rows(self) -> sp.csr_matrix:
        """(D, V) CSR; the distinct control points from the lattice vertices.

        Warm tessellation uses the two factors instead (fewer multiply-adds); fitting and the
        tessellation matrix use these composed rows.
        """
        return _without_round_off(self.control_over_m1 @ self.m1_point)

    @cached_property
    def control(self) -> sp.csr_matrix:
        """(20 P, V) CSR; rows 20 p .. 20 p + 19 are sub-patch p's control points in
        :mod:`lattice_core.gregory` slot order."""
        return self.control_rows[self.control_source]

    @cached_property
    def m1_face_sizes(self) -> np.ndarray:
        return self.m1.face_sizes


def _triplets(rows, cols, vals, shape) -> sp.csr_matrix:
    """CSR from lists of (row, column, value) blocks; duplicates are kept, not summed.

    The matrix is only multiplied and summed, which add duplicates up anyway; scipy's COO
    conversion would also sort and merge them. The blocks are runs of increasing rows, which
    the stable sort merges in a few passes.
    """
    r = np.concatenate(rows)
    order = np.argsort(r, kind="stable")
    indptr = np.zeros(shape[0] + 1, dtype=np.int64)
    np.cumsum(np.bincount(r, minlength=shape[0]), out=indptr[1:])
    return sp.csr_matrix(
        (np.concatenate(vals)[order], np.concatenate(cols)[order], indptr), shape=shape
    )


def _without_round_off(matrix: sp.spmatrix) -> sp.csr_matrix:
    """``matrix`` as sorted CSR without the round-off entries of terms that cancel.

    They are |c| < 1e-14 of coefficients summing to one, in a tenth of the slots; every warm
    product would pay for them.
    """
    out = sp.csr_matrix(matrix)
    out.data[np.abs(out.data) < 1e-14] = 0.0
    out.eliminate_zeros()
    out.sort_indices()
    return out


def ds_alpha(n: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Doo-Sabin mask alpha^(n)_k (docs/rounding.md §2.1)."""
    n = np.asarray(n, dtype=np.float64)
    return np.where(
        k == 0, 0.25 + 5.0 / (4.0 * n), (3.0 + 2.0 * np.cos(2 * np.pi * k / n)) / (4 * n)
    )


def build_stencil(mesh: LatticeMesh) -> RoundingStencil:
    """Build the rounding stencil of a Lattice mesh (cost O(sum of squared face sizes))."""
    top = mesh.topology
    nv, H = top.n_vertices, top.n_halfedges
    _reject_interior_valence_two(top)
    w_v = mesh.vertex_weights
    w_e = mesh.edge_weights
    cut_edge = top.edge_boundary | (w_e == 0)
    cut_count = np.bincount(top.edges[cut_edge].ravel(), minlength=nv)
    corner_vertex = (cut_count >= 3) | (w_v == 0)

    # ---- level-1 points -----------------------------------------------------------------
    he = np.arange(H)
    sizes = top.face_sizes[top.he_face]
    start = top.offsets[top.he_face]
    rep = np.repeat(he, sizes)
    k = np.arange(len(rep)) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    target = start[rep] + (top.he_corner[rep] + k) % sizes[rep]
    alpha = ds_alpha(sizes[rep], k)

    src, nxt, prv = top.he_src, top.he_dst, top.he_src[top.he_prev]
    edge_a, edge_b = top.he_edge[top.he_prev], top.he_edge
    wp = np.where(cut_edge, 1.0, w_e)
    s = 0.5 * w_v[src] * wp[edge_a]
    t = 0.5 * w_v[src] * wp[edge_b]
    c_self = (1 - s) * (1 - t) + 0.5 * s * (1 - t) + 0.5 * (1 - s) * t - 2 * s * t
    c_next = 0.5 * s * (1 - t) - 0.5 * s * t
    c_prev = 0.5 * (1 - s) * t - 0.5 * s * t
    c_ds = 4 * s * t

    cut_he = np.flatnonzero(cut_edge[top.he_edge])
    n_cut = len(cut_he)
    beta_src = H + 2 * np.arange(n_cut)
    beta_dst = beta_src + 1
    tau = np.where(corner_vertex, 0.0, w_v / 4.0)
    a, b = top.he_src[cut_he], top.he_dst[cut_he]
    n_points = H + 2 * n_cut
    w1 = _triplets(
        [he, he, he, rep, beta_src, beta_src, beta_dst, beta_dst],
        [src, nxt, prv, top.indices[target], a, b, b, a],
        [c_self, c_next, c_prev, c_ds[rep] * alpha, 1 - tau[a], tau[a], 1 - tau[b], tau[b]],
        (n_points, nv),
    )
    beta_of = np.full(H, -1)
    beta_of[cut_he] = np.arange(n_cut)

    # ---- M1 faces -------------------------------------------------------------------------
    face_lists: list[np.ndarray] = []
    face_sizes: list[np.ndarray] = []
    # F-faces: the corner points of each lattice face, in face order.
    face_lists.append(he)
    face_sizes.append(top.face_sizes)
    # E-faces of uncut edges (once per edge, from the half-edge with the smaller id).
    tw = top.he_twin
    uncut = np.flatnonzero((tw > he) & ~cut_edge[top.he_edge])
    face_lists.append(np.stack([top.he_next[uncut], uncut, top.he_next[tw[uncut]], tw[uncut]], 1))
    face_sizes.append(np.full(len(uncut), 4))
    # E-faces of cut half-edges.
    face_lists.append(np.stack([top.he_next[cut_he], cut_he, beta_src, beta_dst], axis=1).ravel())
    face_sizes.append(np.full(n_cut, 4))
    # V-faces, one per sector.
    v_lists, v_sizes, sector_vertex, sector_open = _vertex_faces(top, cut_edge, beta_of, H)
    face_lists.append(v_lists)
    face_sizes.append(v_sizes)
    m1_sizes = np.concatenate(face_sizes)
    m1_indices = np.concatenate([np.ravel(x) for x in face_lists])
    n_real_faces = len(m1_sizes)
    vface_ids = np.arange(n_real_faces - len(v_sizes), n_real_faces)

    # Ghost ring: for every M1 boundary edge a->b, ghost quad (b, a, g_a, g_b) with g_a at a.
    offsets = np.zeros(n_real_faces + 1, dtype=np.int64)
    np.cumsum(m1_sizes, out=offsets[1:])
    real = build_topology((offsets, m1_indices), n_points, check_vertex_fans=False)
    bnd = np.flatnonzero(real.he_twin < 0)
    ghost_of = np.full(n_points, -1)
    bnd_vertices = real.he_src[bnd]
    ghost_of[bnd_vertices] = n_points + np.arange(len(bnd))
    ga, gb = real.he_src[bnd], real.he_dst[bnd]
    ghost_quads = np.stack([gb, ga, ghost_of[ga], ghost_of[gb]], axis=1).ravel()
    n_m1 = n_points + len(bnd)
    all_indices = np.concatenate([m1_indices, ghost_quads])
    all_offsets = np.concatenate([offsets, offsets[-1] + 4 * np.arange(1, len(bnd) + 1)])
    if len(bnd):
        m1 = build_topology((all_offsets, all_indices), n_m1, check_vertex_fans=False)
        w1_full = sp.vstack([w1, w1[bnd_vertices]]).tocsr()
    else:  # no boundary and no crease: no ghost ring
        m1, w1_full = real, w1

    # Canonical keys of M1 boundary points: (lattice edge, which endpoint), equal on both sheets.
    vertex_key = np.full(n_m1, -1, dtype=np.int64)
    e_cut = top.he_edge[cut_he]
    vertex_key[beta_src] = 2 * e_cut + (a == top.edges[e_cut, 1])
    vertex_key[beta_dst] = 2 * e_cut + (b == top.edges[e_cut, 1])
    ghost_key = np.full(m1.n_faces, -1, dtype=np.int64)
    # A ghost across the M1 edge between the two betas of one lattice edge is keyed by that edge;
    # one across a V-face's closing edge (both betas near one lattice vertex) by the vertex, so
    # that all sheets meeting at a crease corner share it.
    ka, kb = vertex_key[ga], vertex_key[gb]
    along_edge = (ka // 2 == kb // 2) & (ka != kb)
    at_vertex = top.edges[ka // 2, ka % 2]
    canonical = np.where(along_edge, ka // 2, top.n_edges + at_vertex)
    _, ghost_key[n_real_faces:] = np.unique(canonical, return_inverse=True)

    # ---- sub-patches ------------------------------------------------------------------------
    patch_vertex = np.arange(n_points)  # every non-ghost M1 vertex
    c0 = _first_corner(m1, patch_vertex, n_real_faces)
    distinct_m1, control_source, patch_faces, patch_edges = _patch_controls(m1, c0)
    # All per-face rows in one matrix: [centroid; handle; nu; cos; sin], over M1 and then over
    # the lattice vertices.
    F1, H1 = m1.n_faces, m1.n_halfedges
    face_data = _face_data(m1)
    over_lattice = (face_data @ w1_full).tocsr()
    control_over_m1 = _without_round_off(distinct_m1 @ face_data)
    centroid = over_lattice[:F1]

    # Where lattice vertices land (docs/rounding.md §3.7): V-face centroid, or the crease or
    # boundary point.
    vertex_point = _vertex_point_rows(
        top, vface_ids, sector_vertex, sector_open, real, bnd, centroid
    )

    lattice_face = np.empty(n_points, dtype=np.int64)
    lattice_face[:H] = top.he_face
    lattice_face[beta_src] = top.he_face[cut_he]
    lattice_face[beta_dst] = top.he_face[cut_he]
    for matrix in (centroid, vertex_point):
        matrix.sort_indices()
    return RoundingStencil(
        control_over_m1=control_over_m1,
        control_source=control_source.ravel(),
        m1_point=w1_full,
        centroid=centroid,
        fourier_cos=over_lattice[F1 + 2 * H1 : 2 * F1 + 2 * H1],
        fourier_sin=over_lattice[2 * F1 + 2 * H1 :],
        vertex_point=vertex_point,
        patch_faces=patch_faces,
        patch_edges=patch_edges,
        patch_vertex=patch_vertex,
        patch_lattice_face=lattice_face,
        m1=m1,
        n_real_m1_faces=n_real_faces,
        ghost_key=ghost_key,
        vertex_key_of_m1=vertex_key,
    )


def _reject_interior_valence_two(top: Topology) -> None:
    faces_at = np.bincount(top.he_src, minlength=top.n_vertices)
    bad = np.flatnonzero((faces_at < 3) & ~top.vertex_boundary)
    if len(bad):
        raise LatticeMeshError(
            f"vertex {bad[0]} is interior with only {faces_at[bad[0]]} faces around it; "
            "rounding needs at least 3"
        )


def _vertex_faces(top: Topology, cut_edge, beta_of, H):
    """V-faces: corner points around each vertex sector in ccw order, betas closing open ones.

    Returns (flat M1 indices, sizes, vertex of each sector, whether the sector is open).
    """
    # Corner c (half-edge leaving v) is followed ccw by twin(prev(c)), unless prev(c) is cut.
    he = np.arange(H)
    incoming_cut = cut_edge[top.he_edge[top.he_prev]]
    succ = np.where(incoming_cut, -1, top.he_twin[top.he_prev])
    outgoing_cut = cut_edge[top.he_edge]
    # Sector starts: corners whose outgoing edge is cut; closed fans start at their first corner.
    has_cut = np.zeros(top.n_vertices, dtype=bool)
    has_cut[top.he_src[outgoing_cut]] = True
    first_corner = np.full(top.n_vertices, H)
    np.minimum.at(first_corner, top.he_src, he)
    starts = np.concatenate([he[outgoing_cut], first_corner[~has_cut]])
    starts.sort()
    is_open = outgoing_cut[starts]
    members = [starts]
    cur = starts.copy()
    alive = np.ones(len(starts), dtype=bool)
    while True:
        nxt = np.where(alive, succ[cur], -1)
        alive &= (nxt >= 0) & (nxt != starts)
        if not alive.any():
            break
        cur = np.where(alive, nxt, cur)
        members.append(np.where(alive, cur, -1))
    table = np.stack(members, axis=1)  # (sectors, max length), -1 padded
    count = (table >= 0).sum(axis=1)
    last = table[np.arange(len(starts)), count - 1]
    open_first = H + 2 * beta_of[np.where(is_open, starts, 0)]
    open_last = H + 2 * beta_of[np.where(is_open, top.he_prev[last], 0)] + 1
    lead = np.where(is_open, open_first, -1)[:, None]
    tail = np.where(is_open, open_last, -1)[:, None]
    full = np.concatenate([lead, table, tail], axis=1)
    sizes = (full >= 0).sum(axis=1)
    return full[full >= 0], sizes, top.he_src[starts], is_open


def _face_data(m1: Topology) -> sp.csr_matrix:
    """Rows over M1 points, stacked: centroid (F), handle (H), nu (H), Fourier cos, sin (F).

    Every row is a fixed combination of the points of one M1 face, so the rows are written
    straight into CSR arrays, in order (no triplets to sort).
    """
    F, Hm = m1.n_faces, m1.n_halfedges
    he = np.arange(Hm)
    k = m1.face_sizes[m1.he_face]
    kf = m1.face_sizes.astype(np.float64)
    # Every (half-edge h, corner of its face), the corner counted from h's own: offset off.
    rep = np.repeat(he, k)
    kr = k[rep].astype(np.float64)
    off = np.arange(len(rep)) - np.repeat(np.cumsum(k) - k, k)
    corner_src = m1.he_src[m1.offsets[m1.he_face[rep]] + (m1.he_corner[rep] + off) % k[rep]]
    # Handle h_j = (2/k) sum_l cos(2 pi (l - j)/k) (mu_l - c) over the edge midpoints mu_l =
    # (y_l + y_l+1)/2; the cosines sum to 0 (k >= 3), so c drops out and point y_m gets
    # (1/k) (cos(2 pi (m - j)/k) + cos(2 pi (m - 1 - j)/k)).
    angle = 2 * np.pi * off / kr
    handle = (np.cos(angle) + np.cos(angle - 2 * np.pi / kr)) / kr
    # nu(z, Phi) = c/9 + 2/9 (mu_z + mu_prev(z)) + 4/9 z: every point of the face gets c's
    # 1/(9 k), then z 6/9 and its two neighbours 1/9 each (k + 3 entries per row).
    nu_start = np.cumsum(k + 3) - (k + 3)
    nu_cols = np.empty(len(rep) + 3 * Hm, dtype=np.int64)
    nu_vals = np.empty(len(nu_cols))
    spread = nu_start[rep] + off
    nu_cols[spread], nu_vals[spread] = corner_src, 1.0 / (9.0 * kr)
    for t, (neighbour, weight) in enumerate(
        ((m1.he_src, 6 / 9), (m1.he_dst, 1 / 9), (m1.he_src[m1.he_prev], 1 / 9))
    ):
        nu_cols[nu_start + k + t], nu_vals[nu_start + k + t] = neighbour, weight
    corner_angle = 2 * np.pi * m1.he_corner / k
    face_sizes = m1.face_sizes
    lengths = np.concatenate([face_sizes, k, k + 3, face_sizes, face_sizes])
    indptr = np.zeros(len(lengths) + 1, dtype=np.int64)
    np.cumsum(lengths, out=indptr[1:])
    indices = np.concatenate([m1.he_src, corner_src, nu_cols, m1.he_src, m1.he_src])
    centroid = np.repeat(1.0 / kf, face_sizes)
    data = np.concatenate([centroid, handle, nu_vals, np.cos(corner_angle), np.sin(corner_angle)])
    return sp.csr_matrix((data, indices, indptr), shape=(3 * F + 2 * Hm, m1.n_vertices))


def _first_corner(m1: Topology, vertices: np.ndarray, n_real_faces: int) -> np.ndarray:
    """Half-edge leaving each patch vertex in its face Phi_0.

    Corner points (ids < H) start in their F-face, so the sub-patch corner (0,0) is the lattice
    face centre; boundary points start in their (real) E-face.
    """
    he = np.arange(m1.n_halfedges)
    key = np.where(m1.he_face < n_real_faces, m1.he_face, m1.n_faces + m1.he_face)
    best = np.full(m1.n_vertices, np.iinfo(np.int64).max)
    np.minimum.at(best, m1.he_src, key * m1.n_halfedges + he)
    return best[vertices] % m1.n_halfedges


def _patch_controls(m1: Topology, c0: np.ndarray):
    """The distinct control points of all sub-patches, and which one fills each slot.

    Sub-patches share most of their control points: the corners are M1 face centroids (shared
    by the sub-patches around the face) and the edge points are ``centroid + 2/3 handle`` of one
    M1 half-edge (shared by the two sub-patches along the M1 edge); only the eight face points
    are a sub-patch's own. Returns:

    * rows: sparse (F1 + H1 + 8 P, 3 F1 + 2 H1) map from the rows of :func:`_face_data`
      (centroids, handles, nus; the Fourier rows take no part) to the distinct points: the F1
      centroids, the H1 half-edge points, then sub-patch p's face points at F1 + H1 + 8 p + k;
    * source: (P, 20) the distinct point in each slot (:mod:`lattice_core.gregory` order);
    * patch_faces (P, 4) and patch_edges (P, 4).
    """
    F, Hm = m1.n_faces, m1.n_halfedges
    P = len(c0)
    nxt, prv, tw = m1.he_next, m1.he_prev, m1.he_twin
    c = [c0]
    for _ in range(3):
        c.append(tw[prv[c[-1]]])
    if np.any(np.stack(c) < 0) or np.any(tw[prv[c[3]]] != c0):
        raise AssertionError("M1 vertex without four faces: ghost ring is broken")
    face = [m1.he_face[ci] for ci in c]
    size = [m1.face_sizes[fi].astype(np.float64) for fi in face]
    cosk = [np.cos(2 * np.pi / s) for s in size]

    def C(f):  # centroid column
        return f

    def Hc(h):  # handle column
        return F + h

    def Nc(h):  # nu column
        return F + Hm + h

    # Distinct points 0..F-1 are the centroids, F..F+Hm-1 the half-edge points (centroid plus
    # 2/3 handle), then 8 face points per sub-patch of 7 terms each: written in row order.
    he = np.arange(Hm)
    face_cols = np.empty((P, 8, 7), dtype=np.int64)
    face_vals = np.empty((P, 8, 7))
    source = np.empty((P, 20), dtype=np.int64)
    # Boundary points (b_ij): the corners and the shared curves' handles, by their M1 half-edge.
    corners = {(0, 0): face[0], (3, 0): face[1], (3, 3): face[2], (0, 3): face[3]}
    edges = {
        (1, 0): prv[c[0]],
        (2, 0): c[1],
        (3, 1): prv[c[1]],
        (3, 2): c[2],
        (1, 3): c[3],
        (2, 3): prv[c[2]],
        (0, 1): c[0],
        (0, 2): prv[c[3]],
    }
    for (i, j), f in corners.items():
        source[:, slot(i, j)] = f
    for (i, j), h in edges.items():
        source[:, slot(i, j)] = F + h
    b = {ij: [(C(f), 1.0)] for ij, f in corners.items()}
    b |= {ij: [(C(m1.he_face[h]), 1.0), (Hc(h), 2 / 3)] for ij, h in edges.items()}

    # Face points: f = e_X (1 - c_Y/3 - 2 c_X/3) + X c_Y/3 + e_Y 2 c_X/3 + (nu_self - nu_other)/2.
    def face_point(k, target, X, eX, eY, kx, ky, nu_self, nu_other):
        terms = []
        terms += [(col, coef * (1 - cosk[ky] / 3 - 2 * cosk[kx] / 3)) for col, coef in eX]
        terms += [(col, coef * cosk[ky] / 3) for col, coef in X]
        terms += [(col, coef * 2 * cosk[kx] / 3) for col, coef in eY]
        terms += [(Nc(nu_self), 0.5), (Nc(nu_other), -0.5)]
        for t, (col, coef) in enumerate(terms):
            face_cols[:, k, t] = col
            face_vals[:, k, t] = coef
        source[:, target] = F + Hm + 8 * np.arange(P) + k

    face_point(0, slot(1, 1), b[0, 0], b[1, 0], b[2, 0], 0, 1, c[0], prv[c[0]])  # f00_v
    face_point(1, SLOT_F00_U, b[0, 0], b[0, 1], b[0, 2], 0, 3, c[0], nxt[c[0]])  # f00_u
    face_point(2, slot(2, 1), b[3, 0], b[2, 0], b[1, 0], 1, 0, c[1], nxt[c[1]])  # f30_v
    face_point(3, SLOT_F30_U, b[3, 0], b[3, 1], b[3, 2], 1, 2, c[1], prv[c[1]])  # f30_u
    face_point(4, SLOT_F33_U, b[3, 3], b[3, 2], b[3, 1], 2, 1, c[2], nxt[c[2]])  # f33_u
    face_point(5, slot(2, 2), b[3, 3], b[2, 3], b[1, 3], 2, 3, c[2], prv[c[2]])  # f33_v
    face_point(6, slot(1, 2), b[0, 3], b[1, 3], b[2, 3], 3, 2, c[3], nxt[c[3]])  # f03_v
    face_point(7, SLOT_F03_U, b[0, 3], b[0, 2], b[0, 1], 3, 0, c[3], prv[c[3]])  # f03_u

    indptr = np.concatenate([np.arange(F), F + 2 * he, F + 2 * Hm + 7 * np.arange(8 * P + 1)])
    edge_cols = np.stack([C(m1.he_face), Hc(he)], axis=1)
    indices = np.concatenate([np.arange(F), edge_cols.ravel(), face_cols.ravel()])
    data = np.concatenate([np.ones(F), np.tile([1.0, 2 / 3], Hm), face_vals.ravel()])
    distinct = sp.csr_matrix((data, indices, indptr), shape=(F + Hm + 8 * P, 3 * F + 2 * Hm))
    patch_faces = np.stack(face, axis=1)
    # Sides v=0, u=1, v=1, u=0 lie over the M1 edges (y, p_0), (y, p_1), (y, p_2), (y, p_3).
    patch_edges = np.stack([m1.he_edge[prv[ci]] for ci in c], axis=1)
    return distinct, source, patch_faces, patch_edges


def _vertex_point_rows(top, vface_ids, sector_vertex, sector_open, m1_real, bnd, centroid):
    """R: P0 of each lattice vertex as a row over lattice vertices (docs/rounding.md §3.7).

    An uncut vertex lands on its V-face centroid; a boundary, crease or corner vertex on the
    ghost centroid across the closing edge of its (first) open V-face, the midpoint of its two
    beta points.
    """
    closing_he = m1_real.offsets[vface_ids + 1] - 1  # last corner runs last -> first vertex
    ghost_face = m1_real.n_faces + np.searchsorted(bnd, closing_he)
    face = np.where(sector_open, ghost_face, vface_ids)
    rows = np.full(top.n_vertices, -1)
    order = np.argsort(sector_vertex, kind="stable")[::-1]  # first sector wins
    rows[sector_vertex[order]] = face[order]
    return centroid[rows].tocsr()
