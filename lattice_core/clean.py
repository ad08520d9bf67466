"""Repair a dense triangle mesh into a consistently oriented 2-manifold before conversion.

Steps, in order (each one counted in the :class:`CleanReport`):

1. merge vertices closer than ``merge_tolerance`` x diagonal (OBJ/STL seams split positions);
2. drop faces that repeat a vertex, have zero area, or duplicate another face's vertex set;
3. drop faces on non-manifold edges (edges with > 2 faces) until every edge has <= 2 faces,
   removing first the faces with the most defective edges (a stray face glued onto a closed
   sheet goes, the sheet stays);
4. re-orient faces consistently per component (a non-orientable component is an error);
5. split non-manifold vertices (several face fans meeting at one point) into one vertex per fan;
6. keep all components, or only the largest;
7. report holes (boundary loops): a Lattice mesh may have boundaries, so they are kept.

The result holds plain arrays ready for :func:`lattice_core.topology.build_topology`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components
from scipy.spatial import cKDTree

from lattice_core.distance import check_triangles
from lattice_core.topology import LatticeMeshError, _frozen


@dataclass(frozen=True)
class CleanReport:
    """What :func:`clean_mesh` found and changed (counts refer to the input unless stated)."""

    input_vertices: int
    input_faces: int
    merged_vertices: int
    unused_vertices: int
    degenerate_faces: int
    duplicate_faces: int
    nonmanifold_edges: int
    nonmanifold_faces_dropped: int
    flipped_faces: int
    nonmanifold_vertices: int
    components: tuple[int, ...]
    component_faces_dropped: int
    boundary_loops: tuple[int, ...]
    output_vertices: int
    output_faces: int

    @property
    def n_holes(self) -> int:
        return len(self.boundary_loops)

    @property
    def changed(self) -> bool:
        """Whether anything beyond removing unused vertices was altered."""
        return bool(
            self.merged_vertices
            or self.degenerate_faces
            or self.duplicate_faces
            or self.nonmanifold_faces_dropped
            or self.flipped_faces
            or self.nonmanifold_vertices
            or self.component_faces_dropped
        )

    def as_dict(self) -> dict:
        out = asdict(self)
        out["components"] = list(self.components)
        out["boundary_loops"] = list(self.boundary_loops)
        return out

    def summary(self) -> str:
        """One line per noteworthy finding, for the CLI's progress output."""
        lines = [
            f"input {self.input_vertices} vertices, {self.input_faces} faces -> "
            f"{self.output_vertices} vertices, {self.output_faces} faces"
        ]
        items = [
            (self.merged_vertices, "duplicate vertex positions merged"),
            (self.unused_vertices, "unused vertices dropped"),
            (self.degenerate_faces, "degenerate faces dropped"),
            (self.duplicate_faces, "duplicate faces dropped"),
            (self.nonmanifold_edges, "non-manifold edges found"),
            (self.nonmanifold_faces_dropped, "faces dropped to make edges manifold"),
            (self.flipped_faces, "faces re-oriented"),
            (self.nonmanifold_vertices, "non-manifold vertices split"),
            (self.component_faces_dropped, "faces of smaller components dropped"),
        ]
        lines += [f"{count} {text}" for count, text in items if count]
        if len(self.components) > 1:
            lines.append(f"{len(self.components)} components (faces: {list(self.components)})")
        if self.boundary_loops:
            more = " ..." if len(self.boundary_loops) > 10 else ""
            lines.append(
                f"{len(self.boundary_loops)} holes (boundary loop lengths: "
                f"{list(self.boundary_loops)[:10]}{more})"
            )
        return "\n".join(lines)


@dataclass(frozen=True)
class CleanMesh:
    """A cleaned triangle mesh: read-only (V, 3) float64 vertices, (F, 3) int64 faces."""

    vertices: np.ndarray
    faces: np.ndarray
    report: CleanReport


def clean_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    merge_tolerance: float = 1e-9,
    keep: Literal["all", "largest"] = "all",
) -> CleanMesh:
    """Clean a triangle soup into an oriented 2-manifold triangle mesh (see the module docstring).

    Args:
        vertices: (V, 3) positions.
        faces: (F, 3) vertex indices.
        merge_tolerance: vertices closer than this fraction of the bounding-box diagonal merge
            (0 merges exact duplicates only).
        keep: ``"all"`` components or only the ``"largest"`` (by face count).

    Raises:
        LatticeMeshError for empty input, non-finite positions, bad indices, a non-orientable
        component, or when nothing is left after cleaning.
    """
    if keep not in ("all", "largest"):
        raise LatticeMeshError(f"keep must be 'all' or 'largest', got {keep!r}")
    if not merge_tolerance >= 0:
        raise LatticeMeshError(f"merge_tolerance must be >= 0, got {merge_tolerance}")
    v, f = check_triangles(vertices, faces, "input mesh")
    n_in_v, n_in_f = len(v), len(f)

    v, f, merged = _merge_vertices(v, f, merge_tolerance)
    f, degenerate = _drop_degenerate(v, f)
    f, duplicate = _drop_duplicates(f)
    f, bad_edges, dropped_nm = _fix_nonmanifold_edges(f)
    if len(f) == 0:
        raise LatticeMeshError("no faces left after removing degenerate and duplicate faces")
    f, flipped = _orient(f, len(v))
    v, f, split = _split_nonmanifold_vertices(v, f)
    v, f, unused = _drop_unused(v, f)
    labels, sizes = _face_components(f, len(v))
    dropped_comp = 0
    if keep == "largest" and len(sizes) > 1:
        big = int(np.argmax(sizes))
        dropped_comp = int(len(f) - sizes[big])
        f = f[labels == big]
        v, f, _ = _drop_unused(v, f)
        sizes = sizes[big : big + 1]
    loops = _boundary_loop_lengths(f)
    report = CleanReport(
        input_vertices=n_in_v,
        input_faces=n_in_f,
        merged_vertices=merged,
        unused_vertices=unused,
        degenerate_faces=degenerate,
        duplicate_faces=duplicate,
        nonmanifold_edges=bad_edges,
        nonmanifold_faces_dropped=dropped_nm,
        flipped_faces=flipped,
        nonmanifold_vertices=split,
        components=tuple(int(s) for s in np.sort(sizes)[::-1]),
        component_faces_dropped=dropped_comp,
        boundary_loops=tuple(sorted(loops, reverse=True)),
        output_vertices=len(v),
        output_faces=len(f),
    )
    return CleanMesh(_frozen(v), _frozen(f), report)


def _merge_vertices(v: np.ndarray, f: np.ndarray, tolerance: float):
    _, first, inverse = np.unique(v, axis=0, return_index=True, return_inverse=True)
    # Keep the input order (first occurrence) so that clean input passes through unchanged.
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    unique = v[first[order]]
    inverse = rank[inverse.reshape(-1)]
    diagonal = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    if tolerance > 0 and diagonal > 0 and len(unique) > 1:
        pairs = cKDTree(unique).query_pairs(tolerance * diagonal, output_type="ndarray")
        if len(pairs):
            graph = sp.coo_matrix(
                (np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])),
                shape=(len(unique), len(unique)),
            )
            _, groups = connected_components(graph, directed=False)
            # Each cluster takes the position of its lowest-index member (deterministic).
            first = np.full(groups.max() + 1, len(unique))
            np.minimum.at(first, groups, np.arange(len(unique)))
            unique = unique[first]
            inverse = groups[inverse]
    return unique, inverse[f], len(v) - len(unique)


def _drop_degenerate(v: np.ndarray, f: np.ndarray):
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    longest = np.max(
        [
            np.linalg.norm(b - a, axis=1),
            np.linalg.norm(c - b, axis=1),
            np.linalg.norm(a - c, axis=1),
        ],
        axis=0,
    )
    flat = area2 <= 1e-12 * longest**2
    bad = repeated | flat
    return f[~bad], int(bad.sum())


def _drop_duplicates(f: np.ndarray):
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    keep = np.sort(first)
    return f[keep], len(f) - len(keep)


def _edge_table(f: np.ndarray):
    """Per face corner: undirected edge id; plus the edge keys and their face counts."""
    src = f.ravel()
    dst = np.roll(f, -1, axis=1).ravel()
    lo, hi = np.minimum(src, dst), np.maximum(src, dst)
    keys, edge_of, counts = np.unique(
        np.stack([lo, hi], axis=1), axis=0, return_inverse=True, return_counts=True
    )
    return edge_of.reshape(-1), keys, counts


def _fix_nonmanifold_edges(f: np.ndarray):
    edge_of, _, counts = _edge_table(f)
    n_bad = int((counts > 2).sum())
    if n_bad == 0:
        return f, 0, 0
    alive = np.ones(len(f), dtype=bool)
    counts = counts.copy()
    face_edges = edge_of.reshape(-1, 3)
    candidates = np.flatnonzero((counts[face_edges] > 2).any(axis=1))
    # Greedy: the face touching the most over-full or open edges is the likeliest stray. Only
    # faces on non-manifold edges take part, so this loop runs over a handful of faces.
    while True:
        live = candidates[alive[candidates]]
        fe = face_edges[live]
        over = (counts[fe] > 2).sum(axis=1)
        if not over.any():
            break
        score = over * 4 + (counts[fe] == 1).sum(axis=1)
        worst = live[np.lexsort((live, -score))[0]]
        alive[worst] = False
        np.subtract.at(counts, face_edges[worst], 1)
    return f[alive], n_bad, int((~alive).sum())


def _orient(f: np.ndarray, n_vertices: int):
    """Flip faces so that each component is consistently oriented; keeps each root's orientation."""
    src = f.ravel()
    dst = np.roll(f, -1, axis=1).ravel()
    directed = src * n_vertices + dst
    if len(np.unique(directed)) == len(directed):
        return f, 0
    edge_of, _, _ = _edge_table(f)
    face = np.repeat(np.arange(len(f)), 3)
    order = np.argsort(edge_of, kind="stable")
    pair = np.flatnonzero(edge_of[order][1:] == edge_of[order][:-1])
    h1, h2 = order[pair], order[pair + 1]
    same = (directed[h1] == directed[h2]).astype(np.int8)
    f1, f2 = face[h1], face[h2]
    graph = sp.coo_matrix(
        (np.ones(2 * len(f1)), (np.r_[f1, f2], np.r_[f2, f1])), shape=(len(f), len(f))
    ).tocsr()
    parity_of = {}
    for a, b, s in zip(f1.tolist(), f2.tolist(), same.tolist(), strict=True):
        parity_of[(a, b)] = s
        parity_of[(b, a)] = s
    flip = np.full(len(f), -1, dtype=np.int8)
    _, labels = connected_components(graph, directed=False)
    roots = np.unique(labels, return_index=True)[1]
    for root in roots:
        nodes, pred = breadth_first_order(graph, root, directed=False, return_predecessors=True)
        flip[root] = 0
        for node in nodes[1:]:
            p = pred[node]
            flip[node] = flip[p] ^ parity_of[(p, node)]
    # Verify every adjacency (tree edges hold by construction; the others reveal a Moebius band).
    wrong = np.flatnonzero((flip[f1] ^ flip[f2]) != same)
    if len(wrong):
        a, b = f1[wrong[0]], f2[wrong[0]]
        raise LatticeMeshError(
            f"input mesh is not orientable: faces {a} and {b} cannot be oriented consistently"
        )
    flipped = flip.astype(bool)
    out = f.copy()
    out[flipped] = out[flipped][:, ::-1]
    return out, int(flipped.sum())


def _split_nonmanifold_vertices(v: np.ndarray, f: np.ndarray):
    """Give each separate face fan at a vertex its own copy of the vertex."""
    n_he = f.size
    src = f.ravel()
    nxt = (np.arange(n_he).reshape(-1, 3)[:, [1, 2, 0]]).ravel()
    dst = src[nxt]
    key = src * len(v) + dst
    order = np.argsort(key)
    rev = dst * len(v) + src
    pos = np.minimum(np.searchsorted(key[order], rev), n_he - 1)
    found = key[order][pos] == rev
    twin = np.where(found, order[pos], -1)
    # The corner at src(h) touches the corner at src(next(twin(h))) across edge h.
    h = np.flatnonzero(twin >= 0)
    graph = sp.coo_matrix((np.ones(len(h)), (h, nxt[twin[h]])), shape=(n_he, n_he))
    _, fan = connected_components(graph, directed=False)
    pairs, new_index = np.unique(np.stack([src, fan], axis=1), axis=0, return_inverse=True)
    new_index = new_index.reshape(-1)
    split = len(pairs) - len(np.unique(src))
    if split == 0:
        return v, f, 0
    n_split_vertices = int((np.bincount(pairs[:, 0], minlength=len(v)) > 1).sum())
    return v[pairs[:, 0]], new_index.reshape(-1, 3), n_split_vertices


def _drop_unused(v: np.ndarray, f: np.ndarray):
    used = np.zeros(len(v), dtype=bool)
    used[f.ravel()] = True
    if used.all():
        return v, f, 0
    remap = np.cumsum(used) - 1
    return v[used], remap[f], int((~used).sum())


def _face_components(f: np.ndarray, n_vertices: int):
    """Component label per face (faces connected through shared vertices) and faces per label."""
    a = f.ravel()
    b = np.roll(f, -1, axis=1).ravel()
    graph = sp.coo_matrix((np.ones(len(a)), (a, b)), shape=(n_vertices, n_vertices))
    _, vertex_label = connected_components(graph, directed=False)
    labels = vertex_label[f[:, 0]]
    _, labels = np.unique(labels, return_inverse=True)
    return labels, np.bincount(labels)


def _boundary_loop_lengths(f: np.ndarray) -> list[int]:
    _, keys, counts = _edge_table(f)
    boundary = np.flatnonzero(counts == 1)
    if len(boundary) == 0:
        return []
    edges = keys[boundary]
    nodes, compact = np.unique(edges, return_inverse=True)
    compact = compact.reshape(-1, 2)
    graph = sp.coo_matrix(
        (np.ones(len(compact)), (compact[:, 0], compact[:, 1])), shape=(len(nodes), len(nodes))
    )
    _, label = connected_components(graph, directed=False)
    # A loop is a cycle of boundary edges; count edges per connected cycle.
    return [int(c) for c in np.bincount(label[compact[:, 0]])]
