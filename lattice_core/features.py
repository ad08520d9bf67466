"""Sharp features and quad merging for the conversion.

* :func:`sharp_edges` finds the dense mesh's edges whose dihedral angle exceeds a threshold.
* :func:`crease_weights` maps them onto a coarse lattice: a lattice edge becomes a crease
  (edge weight 0, docs/rounding.md §3.8) when its chord runs along dense sharp edges for most of its
  length and the lattice itself folds there. Isolated crease edges (whose chain has one edge
  only) are dropped: they come from noise, and a dart on its own does not help the fit.
* :func:`merge_quads` pairs triangles into quads where the pair is nearly planar and the quad
  nearly rectangular, so that more sub-patches are regular biquadratic pieces (docs/rounding.md
  §5, last sentence) and the connectivity costs fewer bytes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from lattice_core.topology import Topology


@dataclass(frozen=True)
class SharpEdges:
    """Dense-mesh edges sharper than the threshold.

    Attributes:
        points: (S, 3) sample points along the sharp edges (a few per edge).
        directions: (S, 3) unit direction of the sharp edge at each sample.
        n_edges: number of sharp dense edges.
        angle_deg: the dihedral threshold used.
    """

    points: np.ndarray
    directions: np.ndarray
    n_edges: int
    angle_deg: float


def sharp_edges(vertices: np.ndarray, faces: np.ndarray, angle_deg: float = 50.0) -> SharpEdges:
    """Edges of a triangle mesh whose face normals differ by more than ``angle_deg``.

    Boundary edges do not count (a boundary is already a cut in the lattice surface).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    tri = v[f]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normals, axis=1)
    normals = normals / np.maximum(length, 1e-300)[:, None]
    src = f.ravel()
    dst = f[:, [1, 2, 0]].ravel()
    face = np.repeat(np.arange(len(f)), 3)
    key = np.minimum(src, dst) * len(v) + np.maximum(src, dst)
    order = np.argsort(key, kind="stable")
    pair = np.flatnonzero(key[order][1:] == key[order][:-1])
    h1, h2 = order[pair], order[pair + 1]
    cos = np.einsum("ij,ij->i", normals[face[h1]], normals[face[h2]])
    sharp = cos < np.cos(np.radians(angle_deg))
    a, b = v[src[h1[sharp]]], v[dst[h1[sharp]]]
    t = np.array([0.125, 0.375, 0.625, 0.875])
    points = (a[:, None, :] * (1 - t)[None, :, None] + b[:, None, :] * t[None, :, None]).reshape(
        -1, 3
    )
    d = b - a
    d = d / np.maximum(np.linalg.norm(d, axis=1), 1e-300)[:, None]
    return SharpEdges(points, np.repeat(d, len(t), axis=0), int(sharp.sum()), float(angle_deg))


def crease_weights(
    points: np.ndarray,
    topology: Topology,
    sharp: SharpEdges,
    *,
    min_fold_deg: float | None = None,
    coverage: float = 0.8,
) -> np.ndarray:
    """(E,) lattice edge weights: 0 on edges that follow dense sharp edges, 1 elsewhere.

    Args:
        points: (V, 3) surface points of the lattice vertices (where the lattice sits on the data).
        topology: the lattice topology (edges aligned with the result).
        sharp: from :func:`sharp_edges` on the dense mesh.
        min_fold_deg: the lattice's own dihedral angle at the edge must exceed this (default
            half of the sharp threshold): a crease needs the two sides to actually fold.
        coverage: fraction of the chord samples that must lie near an aligned sharp edge.
    """
    weights = np.ones(topology.n_edges)
    if len(sharp.points) == 0:
        return weights
    fold = sharp.angle_deg / 2 if min_fold_deg is None else min_fold_deg
    e = topology.edges
    a, b = points[e[:, 0]], points[e[:, 1]]
    chord = b - a
    length = np.linalg.norm(chord, axis=1)
    direction = chord / np.maximum(length, 1e-300)[:, None]
    t = np.linspace(0.1, 0.9, 5)
    samples = a[:, None, :] + t[None, :, None] * chord[:, None, :]
    tree = cKDTree(sharp.points)
    dist, idx = tree.query(samples.reshape(-1, 3))
    dist = dist.reshape(len(e), len(t))
    idx = idx.reshape(len(e), len(t))
    aligned = np.abs(np.einsum("ekd,ed->ek", sharp.directions[idx], direction)) > 0.85
    near = dist < 0.15 * length[:, None]
    follows = (near & aligned).mean(axis=1) >= coverage
    folded = _edge_fold_deg(points, topology) > fold
    crease = follows & folded & ~topology.edge_boundary
    # Drop crease edges with no crease neighbour at either end (isolated, noise-driven).
    count = np.bincount(e[crease].ravel(), minlength=topology.n_vertices)
    isolated = crease & (count[e[:, 0]] == 1) & (count[e[:, 1]] == 1)
    weights[crease & ~isolated] = 0.0
    return weights


def _edge_fold_deg(points: np.ndarray, topology: Topology) -> np.ndarray:
    """(E,) angle between the Newell normals of the two faces at each edge (0 on boundaries)."""
    top = topology
    src, dst = points[top.he_src], points[top.he_dst]
    normal = np.zeros((top.n_faces, 3))
    np.add.at(normal, top.he_face, np.cross(src, dst))
    normal /= np.maximum(np.linalg.norm(normal, axis=1), 1e-300)[:, None]
    he = np.arange(top.n_halfedges)
    inner = (top.he_twin >= 0) & (top.he_twin > he)
    h = he[inner]
    cos = np.einsum("ij,ij->i", normal[top.he_face[h]], normal[top.he_face[top.he_twin[h]]])
    out = np.zeros(top.n_edges)
    out[top.he_edge[h]] = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return out


def merge_quads(
    points: np.ndarray,
    faces: np.ndarray,
    *,
    max_dihedral_deg: float = 25.0,
    angle_range_deg: tuple[float, float] = (45.0, 135.0),
    keep_edges: np.ndarray | None = None,
) -> list[np.ndarray]:
    """Pair adjacent triangles into quads where the pair is flat and the quad near-rectangular.

    Args:
        points: (V, 3) positions the criteria are measured on (the lattice's surface points).
        faces: (F, 3) oriented manifold triangles.
        max_dihedral_deg: largest angle between the two triangles' normals.
        angle_range_deg: every quad corner angle must lie in this range (convex, no slivers).
        keep_edges: (K, 2) vertex pairs that must stay edges (for example creases).

    Returns:
        Faces as a list of index arrays (quads and leftover triangles). Merging never leaves an
        interior vertex with fewer than three faces. Greedy by quality: the most rectangular,
        flattest pairs merge first.
    """
    f = np.asarray(faces, dtype=np.int64)
    n_v = len(points)
    src = f.ravel()
    dst = f[:, [1, 2, 0]].ravel()
    opp = f[:, [2, 0, 1]].ravel()
    face = np.repeat(np.arange(len(f)), 3)
    key = src * n_v + dst
    rev = dst * n_v + src
    order = np.argsort(key)
    pos = np.minimum(np.searchsorted(key[order], rev), len(key) - 1)
    twin = np.where(key[order][pos] == rev, order[pos], -1)
    h = np.flatnonzero((twin > np.arange(len(key))) & (twin >= 0))
    if keep_edges is not None and len(keep_edges):
        ke = np.asarray(keep_edges, dtype=np.int64)
        kept = np.minimum(ke[:, 0], ke[:, 1]) * n_v + np.maximum(ke[:, 0], ke[:, 1])
        h = h[~np.isin(np.minimum(src[h], dst[h]) * n_v + np.maximum(src[h], dst[h]), kept)]
    a, b, c, d = src[h], dst[h], opp[h], opp[twin[h]]
    quad = np.stack([a, d, b, c], axis=1)  # a -> d -> b -> c closes both triangles' outer edges
    q = points[quad]
    normals = np.cross(q[:, 2] - q[:, 0], q[:, 3] - q[:, 1])
    t1 = np.cross(points[b] - points[a], points[c] - points[a])
    t2 = np.cross(points[a] - points[b], points[d] - points[b])
    cos_dihedral = np.einsum("ij,ij->i", t1, t2) / np.maximum(
        np.linalg.norm(t1, axis=1) * np.linalg.norm(t2, axis=1), 1e-300
    )
    e_next = np.roll(q, -1, axis=1) - q
    e_prev = np.roll(q, 1, axis=1) - q
    cosang = np.einsum("qkd,qkd->qk", e_next, e_prev) / np.maximum(
        np.linalg.norm(e_next, axis=2) * np.linalg.norm(e_prev, axis=2), 1e-300
    )
    angles = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
    # Convexity: every corner turns the same way as the quad's normal.
    turn = np.einsum("qkd,qd->qk", np.cross(-e_prev, e_next), normals)
    lo, hi = angle_range_deg
    ok = (cos_dihedral >= np.cos(np.radians(max_dihedral_deg))) & (turn > 0).all(axis=1)
    ok &= ((angles >= lo) & (angles <= hi)).all(axis=1)
    score = np.abs(angles - 90.0).sum(axis=1) + np.degrees(np.arccos(np.clip(cos_dihedral, -1, 1)))
    cand = np.flatnonzero(ok)
    cand = cand[np.argsort(score[cand], kind="stable")]
    faces_at = np.bincount(src, minlength=n_v)
    boundary_vertex = np.zeros(n_v, dtype=bool)
    boundary_vertex[src[twin < 0]] = True
    min_faces = np.where(boundary_vertex, 1, 3)
    used = np.zeros(len(f), dtype=bool)
    merged: list[np.ndarray] = []
    for i in cand.tolist():
        f1, f2 = face[h[i]], face[twin[h[i]]]
        if used[f1] or used[f2]:
            continue
        ai, bi = a[i], b[i]
        if faces_at[ai] - 1 < min_faces[ai] or faces_at[bi] - 1 < min_faces[bi]:
            continue
        used[f1] = used[f2] = True
        faces_at[ai] -= 1
        faces_at[bi] -= 1
        merged.append(quad[i])
    return merged + [row for row in f[~used]]
