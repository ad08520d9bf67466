"""Polygon-mesh connectivity as a frozen, validated value.

A :class:`Topology` holds faces of any size >= 3 in compressed form (CSR: ``offsets`` and
``indices``) together with the half-edge tables every later stage needs (twins, undirected edges,
boundary flags). It is built once by :func:`build_topology`, which checks everything and raises
:class:`LatticeMeshError` naming the offending face, edge or vertex. Positions are not part of it,
so a presenter dragging vertices never rebuilds it.

Half-edge conventions (as in docs/rounding.md §3.1): half-edge ``h`` of face ``f`` at corner
``i`` runs ``f[i] -> f[i+1]``; ``next``/``prev`` stay in the face; ``twin`` is the opposite
half-edge in the neighbouring face, ``-1`` on a boundary.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from lattice_core.errors import LatticeMeshError


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.ascontiguousarray(array)
    array.setflags(write=False)
    return array


def faces_to_csr(faces: Sequence[Sequence[int]] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pack faces given as index lists (or an (F, k) array) into (offsets, indices) int64 arrays."""
    if isinstance(faces, np.ndarray) and faces.ndim == 2:
        if not np.issubdtype(faces.dtype, np.integer):
            raise LatticeMeshError(f"faces must hold integers, got dtype {faces.dtype}")
        count, size = faces.shape
        offsets = np.arange(count + 1, dtype=np.int64) * size
        return offsets, faces.astype(np.int64).ravel()
    sizes = []
    flat: list[int] = []
    for face_id, face in enumerate(faces):
        try:
            items = [int(x) for x in face]
        except (TypeError, ValueError) as exc:
            raise LatticeMeshError(f"face {face_id} is not a list of integer indices") from exc
        if any(int(x) != x for x in face):
            raise LatticeMeshError(f"face {face_id} has non-integer indices {list(face)}")
        sizes.append(len(items))
        flat.extend(items)
    offsets = np.zeros(len(sizes) + 1, dtype=np.int64)
    np.cumsum(sizes, out=offsets[1:])
    return offsets, np.asarray(flat, dtype=np.int64)


@dataclass(frozen=True, eq=False)
class Topology:
    """Validated connectivity of a consistently oriented 2-manifold polygon mesh (with boundary).

    Attributes (all read-only int64 arrays):
        n_vertices: number of vertices V.
        offsets: (F+1,) start of each face in ``indices``.
        indices: (H,) vertex of every face corner, faces concatenated; H = number of half-edges.
        he_face, he_corner: (H,) owning face and corner index of each half-edge.
        he_src, he_dst, he_next, he_prev, he_twin: (H,) half-edge tables (twin -1 on boundary).
        he_edge: (H,) undirected edge id of each half-edge.
        edges: (E, 2) undirected edges, each (a, b) with a < b, sorted lexicographically.
    """

    n_vertices: int
    offsets: np.ndarray
    indices: np.ndarray
    he_face: np.ndarray
    he_corner: np.ndarray
    he_src: np.ndarray
    he_dst: np.ndarray
    he_next: np.ndarray
    he_prev: np.ndarray
    he_twin: np.ndarray
    he_edge: np.ndarray
    edges: np.ndarray

    @property
    def n_faces(self) -> int:
        return len(self.offsets) - 1

    @property
    def n_edges(self) -> int:
        return len(self.edges)

    @property
    def n_halfedges(self) -> int:
        return len(self.indices)

    @cached_property
    def face_sizes(self) -> np.ndarray:
        return _frozen(np.diff(self.offsets))

    @cached_property
    def digest(self) -> str:
        """sha256 over the vertex count and the face lists: equal digests mean equal topology."""
        h = hashlib.sha256()
        h.update(np.int64(self.n_vertices).tobytes())
        h.update(self.offsets.astype("<i8").tobytes())
        h.update(self.indices.astype("<i8").tobytes())
        return h.hexdigest()

    @cached_property
    def edge_boundary(self) -> np.ndarray:
        """(E,) bool: edge has a single face."""
        count = np.bincount(self.he_edge, minlength=self.n_edges)
        return _frozen(count == 1)

    @cached_property
    def vertex_boundary(self) -> np.ndarray:
        """(V,) bool: vertex lies on a boundary edge."""
        flags = np.zeros(self.n_vertices, dtype=bool)
        flags[self.edges[self.edge_boundary].ravel()] = True
        return _frozen(flags)

    @cached_property
    def valence(self) -> np.ndarray:
        """(V,) number of edges at each vertex."""
        return _frozen(np.bincount(self.edges.ravel(), minlength=self.n_vertices))

    def faces(self) -> list[np.ndarray]:
        """The faces as a list of (k,) index arrays (read-only views)."""
        return [self.indices[a:b] for a, b in zip(self.offsets[:-1], self.offsets[1:], strict=True)]

    def euler_characteristic(self) -> int:
        return self.n_vertices - self.n_edges + self.n_faces

    def n_components(self) -> int:
        labels = component_labels(self.n_vertices, self.edges[:, 0], self.edges[:, 1])
        return len(np.unique(labels))

    def boundary_loops(self) -> list[np.ndarray]:
        """Boundary loops as vertex index arrays, in the direction of their boundary half-edges."""
        boundary = np.flatnonzero(self.he_twin < 0)
        if len(boundary) == 0:
            return []
        next_boundary: dict[int, int] = {}
        for edge in boundary:
            next_boundary[int(self.he_src[edge])] = int(edge)
        loops: list[np.ndarray] = []
        seen: set[int] = set()
        for start in boundary:
            if int(start) in seen:
                continue
            loop: list[int] = []
            h = int(start)
            while h not in seen:
                seen.add(h)
                loop.append(int(self.he_src[h]))
                h = next_boundary[int(self.he_dst[h])]
            loops.append(np.asarray(loop, dtype=np.int64))
        return loops

    def genus(self) -> int | None:
        """Genus for a connected mesh (holes counted as boundary loops); None if disconnected."""
        if self.n_components() != 1:
            return None
        return (2 - self.euler_characteristic() - len(self.boundary_loops())) // 2


def build_topology(
    faces: Sequence[Sequence[int]] | np.ndarray | tuple[np.ndarray, np.ndarray],
    n_vertices: int,
    *,
    fix_orientation: bool = False,
    check_vertex_fans: bool = True,
) -> Topology:
    """Validate polygon faces and build their half-edge tables.

    Args:
        faces: a sequence of index lists (any size >= 3), an (F, k) int array, or an
            ``(offsets, indices)`` CSR pair.
        n_vertices: number of vertices the indices refer to.
        fix_orientation: re-orient faces consistently (per connected component, keeping the
            orientation of each component's first face) instead of rejecting inconsistent input.
        check_vertex_fans: check that the faces at each vertex form one fan; only internal
            meshes that are manifold by construction (the rounding's M1) skip it.

    Raises:
        LatticeMeshError naming the first offending face, edge or vertex: out-of-range index,
        face with fewer than 3 vertices, repeated vertex in a face, an edge shared by more than
        two faces, inconsistent orientation, a non-manifold vertex, an unused vertex, or an empty
        face list. Accepts untrusted input.
    """
    if isinstance(faces, tuple) and len(faces) == 2 and isinstance(faces[0], np.ndarray):
        offsets = np.asarray(faces[0], dtype=np.int64)
        indices = np.asarray(faces[1], dtype=np.int64)
    else:
        offsets, indices = faces_to_csr(faces)
    n_faces = len(offsets) - 1
    if n_faces < 1:
        raise LatticeMeshError("mesh has no faces")
    sizes = np.diff(offsets)
    if offsets[0] != 0 or offsets[-1] != len(indices) or np.any(sizes < 0):
        raise LatticeMeshError("face offsets are not a valid CSR layout")
    small = np.flatnonzero(sizes < 3)
    if len(small):
        raise LatticeMeshError(f"face {small[0]} has {sizes[small[0]]} vertices; faces need >= 3")
    bad = np.flatnonzero((indices < 0) | (indices >= n_vertices))
    if len(bad):
        face = int(np.searchsorted(offsets, bad[0], side="right") - 1)
        raise LatticeMeshError(
            f"face {face} refers to vertex {indices[bad[0]]}, outside 0..{n_vertices - 1}"
        )

    he_face = np.repeat(np.arange(n_faces, dtype=np.int64), sizes)
    he_corner = np.arange(len(indices), dtype=np.int64) - offsets[he_face]
    he_next = np.arange(1, len(indices) + 1, dtype=np.int64)
    he_next[offsets[1:] - 1] = offsets[:-1]
    he_prev = np.empty_like(he_next)
    he_prev[he_next] = np.arange(len(indices))
    he_src = indices
    he_dst = indices[he_next]

    # A repeated vertex inside one face shows up as a duplicate (face, vertex) pair.
    pair = he_face * n_vertices + he_src
    order = np.argsort(pair, kind="stable")
    dup = np.flatnonzero(pair[order][1:] == pair[order][:-1])
    if len(dup):
        h = order[dup[0]]
        raise LatticeMeshError(f"face {he_face[h]} repeats vertex {he_src[h]}")

    lo = np.minimum(he_src, he_dst)
    hi = np.maximum(he_src, he_dst)
    undirected = lo * n_vertices + hi
    edge_keys, he_edge, edge_count = np.unique(undirected, return_inverse=True, return_counts=True)
    over = np.flatnonzero(edge_count > 2)
    if len(over):
        e = edge_keys[over[0]]
        faces_at = np.unique(he_face[undirected == e])
        raise LatticeMeshError(
            f"edge ({e // n_vertices}, {e % n_vertices}) is non-manifold: it has "
            f"{edge_count[over[0]]} faces {faces_at.tolist()}"
        )

    directed = he_src * n_vertices + he_dst
    if fix_orientation:
        flip = _orientation_flips(he_face, he_edge, directed, n_faces)
        if np.any(flip):
            offsets, indices = _flip_faces(offsets, indices, flip)
            return build_topology((offsets, indices), n_vertices)
    d_order = np.argsort(directed, kind="stable")
    d_sorted = directed[d_order]
    same = np.flatnonzero(d_sorted[1:] == d_sorted[:-1])
    if len(same):
        h1, h2 = d_order[same[0]], d_order[same[0] + 1]
        raise LatticeMeshError(
            f"inconsistent orientation: faces {he_face[h1]} and {he_face[h2]} both run edge "
            f"{he_src[h1]} -> {he_dst[h1]} in the same direction "
            "(pass fix_orientation=True to re-orient the faces)"
        )
    reverse = he_dst * n_vertices + he_src
    pos = np.searchsorted(d_sorted, reverse)
    pos = np.minimum(pos, len(d_sorted) - 1)
    found = d_sorted[pos] == reverse
    he_twin = np.where(found, d_order[pos], -1).astype(np.int64)

    used = np.zeros(n_vertices, dtype=bool)
    used[indices] = True
    unused = np.flatnonzero(~used)
    if len(unused):
        raise LatticeMeshError(f"vertex {unused[0]} is not used by any face")

    if check_vertex_fans:
        _check_vertex_manifold(he_src, he_next, he_twin, he_prev, n_vertices)

    edges = np.stack([edge_keys // n_vertices, edge_keys % n_vertices], axis=1)
    return Topology(
        n_vertices=int(n_vertices),
        offsets=_frozen(offsets),
        indices=_frozen(indices),
        he_face=_frozen(he_face),
        he_corner=_frozen(he_corner),
        he_src=_frozen(he_src),
        he_dst=_frozen(he_dst),
        he_next=_frozen(he_next),
        he_prev=_frozen(he_prev),
        he_twin=_frozen(he_twin),
        he_edge=_frozen(he_edge.astype(np.int64)),
        edges=_frozen(edges.astype(np.int64)),
    )


def component_labels(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n,) the connected component of each of ``n`` nodes joined by the edges ``a[i]-b[i]``,
    labelled by its smallest node.

    Min-label hooking with full path compression, in numpy (every node's parent is at most the
    node, so no cycle forms): a few passes over the edges, and no scipy import, which would
    cost a command such as ``lattice info`` more than the rest of its work.
    """
    a = np.asarray(a, dtype=np.int64)
    b = np.asarray(b, dtype=np.int64)
    parent = np.arange(n)
    while True:
        root_a, root_b = parent[a], parent[b]
        differ = root_a != root_b
        if not differ.any():
            return parent
        high = np.maximum(root_a, root_b)[differ]
        low = np.minimum(root_a, root_b)[differ]
        np.minimum.at(parent, high, low)  # each root hooks under the smallest root it meets
        while True:
            jumped = parent[parent]
            if np.array_equal(jumped, parent):
                break
            parent = jumped


def _check_vertex_manifold(he_src, he_next, he_twin, he_prev, n_vertices) -> None:
    """Faces around each vertex must form a single fan (one cycle or one open chain)."""
    # Corner of half-edge h (its source vertex in its face) touches, across edge h, the corner
    # of next(twin(h)) in the neighbouring face: same vertex, adjacent face in the fan.
    h = np.flatnonzero(he_twin >= 0)
    neighbour = he_next[he_twin[h]]
    n = len(he_src)
    labels = component_labels(n, h, neighbour)
    fans = np.unique(he_src * n + labels)
    fans_per_vertex = np.bincount(fans // n, minlength=n_vertices)
    bad = np.flatnonzero(fans_per_vertex > 1)
    if len(bad):
        raise LatticeMeshError(
            f"vertex {bad[0]} is non-manifold: its faces form {fans_per_vertex[bad[0]]} "
            "separate fans"
        )


def _orientation_flips(he_face, he_edge, directed, n_faces) -> np.ndarray:
    """Per face, whether to reverse it so that each component is consistently oriented."""
    # Faces sharing an edge must run it in opposite directions: "same direction" edges are odd
    # constraints. Breadth-first search assigns parities; a contradiction means non-orientable.
    order = np.argsort(he_edge, kind="stable")
    e_sorted = he_edge[order]
    pairs = np.flatnonzero(e_sorted[1:] == e_sorted[:-1])
    h1, h2 = order[pairs], order[pairs + 1]
    f1, f2 = he_face[h1], he_face[h2]
    same_direction = directed[h1] == directed[h2]
    adjacency: list[list[tuple[int, bool]]] = [[] for _ in range(n_faces)]
    for a, b, s in zip(f1.tolist(), f2.tolist(), same_direction.tolist(), strict=True):
        adjacency[a].append((b, s))
        adjacency[b].append((a, s))
    flip = np.full(n_faces, -1, dtype=np.int8)
    for root in range(n_faces):
        if flip[root] >= 0:
            continue
        flip[root] = 0
        stack = [root]
        while stack:
            f = stack.pop()
            for g, s in adjacency[f]:
                want = flip[f] ^ int(s)
                if flip[g] < 0:
                    flip[g] = want
                    stack.append(g)
                elif flip[g] != want:
                    raise LatticeMeshError(
                        f"mesh is not orientable: faces {f} and {g} cannot be oriented consistently"
                    )
    return flip.astype(bool)


def _flip_faces(offsets: np.ndarray, indices: np.ndarray, flip: np.ndarray):
    indices = indices.copy()
    for f in np.flatnonzero(flip):
        a, b = offsets[f], offsets[f + 1]
        indices[a:b] = indices[a:b][::-1]
    return offsets, indices
