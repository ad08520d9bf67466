"""The Lattice mesh: a coarse polygon control mesh plus rounding weights."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from functools import cached_property

import numpy as np

from lattice_core.errors import LatticeMeshError
from lattice_core.topology import Topology, _frozen, build_topology

EdgeWeights = np.ndarray | Mapping[tuple[int, int], float] | None


class LatticeMesh:
    """A coarse polygon mesh with per-vertex and per-edge rounding weights.

    Args:
        vertices: (V, 3) float64 positions (any finite values; units are the model's, usually mm).
        faces: faces of any size >= 3 as a sequence of index lists, an (F, k) int array, an
            ``(offsets, indices)`` CSR pair, or an already built :class:`Topology`.
        vertex_weights: (V,) rounding weights in [0, 1]; default 1 (fully rounded). 0 keeps the
            surface at the polygon mesh around that vertex.
        edge_weights: (E,) weights aligned with :attr:`edges`, or a mapping ``{(a, b): w}`` over
            some edges (others default to 1). 0 makes the edge a crease.
        fix_orientation: re-orient faces consistently instead of rejecting inconsistent input.

    Raises:
        LatticeMeshError naming the element at fault (see :func:`build_topology`), for NaN/inf
        positions, degenerate faces and weights outside [0, 1]. Accepts untrusted input.

    The mesh is immutable: arrays are read-only, and :meth:`with_vertices` / :meth:`with_weights`
    return new meshes that share the topology (no re-validation of connectivity).
    """

    def __init__(
        self,
        vertices: np.ndarray | Sequence[Sequence[float]],
        faces: Sequence[Sequence[int]] | np.ndarray | tuple[np.ndarray, np.ndarray] | Topology,
        vertex_weights: np.ndarray | Sequence[float] | None = None,
        edge_weights: EdgeWeights = None,
        *,
        fix_orientation: bool = False,
    ) -> None:
        vertices = _check_vertices(vertices)
        if isinstance(faces, Topology):
            _check_count(faces, vertices)
            topology = faces
        else:
            topology = build_topology(faces, len(vertices), fix_orientation=fix_orientation)
        self.topology = topology
        self.vertices = _frozen(vertices)
        self.vertex_weights = _frozen(_check_vertex_weights(vertex_weights, len(vertices)))
        self.edge_weights = _frozen(_check_edge_weights(edge_weights, topology))
        # A new mesh is checked with numpy: the compiled twin would import numba (about 1 s)
        # for a check that runs once per model; moved positions take the compiled one.
        _raise_if_degenerate(first_degenerate_face(topology, self.vertices), topology)

    # -- views ------------------------------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        return self.topology.n_vertices

    @property
    def n_faces(self) -> int:
        return self.topology.n_faces

    @property
    def n_edges(self) -> int:
        return self.topology.n_edges

    @property
    def faces(self) -> list[np.ndarray]:
        """Faces as a list of (k,) vertex index arrays."""
        return self.topology.faces()

    @property
    def edges(self) -> np.ndarray:
        """(E, 2) undirected edges (a < b), sorted; aligned with :attr:`edge_weights`."""
        return self.topology.edges

    @cached_property
    def bounding_box(self) -> np.ndarray:
        """(2, 3) min and max corner."""
        return _frozen(np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)]))

    @property
    def diagonal(self) -> float:
        lo, hi = self.bounding_box
        return float(np.linalg.norm(hi - lo))

    def edge_index(self, a: int, b: int) -> int:
        """Index into :attr:`edges` of the undirected edge {a, b}; LatticeMeshError if absent."""
        return _edge_ids(self.topology, np.array([[a, b]], dtype=np.int64))[0]

    # -- derived meshes ----------------------------------------------------------------------
    def with_vertices(self, vertices: np.ndarray) -> LatticeMesh:
        """Same topology and weights, new positions (validated; the weights already are)."""
        vertices = _check_vertices(vertices)
        _check_count(self.topology, vertices)
        # The warm path (a presenter dragging vertices re-validates every frame): compiled.
        from lattice_core import kernels

        topology = self.topology
        bad = kernels.first_degenerate_face(topology.offsets, topology.indices, vertices)
        _raise_if_degenerate(bad, topology)
        mesh = object.__new__(LatticeMesh)
        mesh.topology = self.topology
        mesh.vertices = _frozen(vertices)
        mesh.vertex_weights = self.vertex_weights
        mesh.edge_weights = self.edge_weights
        return mesh

    def with_weights(
        self,
        vertex_weights: np.ndarray | Sequence[float] | None = None,
        edge_weights: EdgeWeights = None,
    ) -> LatticeMesh:
        """Same topology and positions; weights not given are kept."""
        vw = self.vertex_weights if vertex_weights is None else vertex_weights
        ew = self.edge_weights if edge_weights is None else edge_weights
        return LatticeMesh(self.vertices, self.topology, vw, ew)

    def __repr__(self) -> str:
        sizes = np.bincount(self.topology.face_sizes)
        counts = ", ".join(f"{n}-gons: {c}" for n, c in enumerate(sizes) if c)
        return f"LatticeMesh(V={self.n_vertices}, F={self.n_faces}, E={self.n_edges}; {counts})"


def _check_vertices(vertices) -> np.ndarray:
    try:
        array = np.array(vertices, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise LatticeMeshError(f"vertices are not numeric: {exc}") from exc
    if array.ndim != 2 or array.shape[1] != 3:
        raise LatticeMeshError(f"vertices must have shape (V, 3), got {array.shape}")
    bad = np.flatnonzero(~np.isfinite(array).all(axis=1))
    if len(bad):
        raise LatticeMeshError(f"vertex {bad[0]} is not finite: {array[bad[0]].tolist()}")
    return array


def _check_count(topology: Topology, vertices: np.ndarray) -> None:
    if topology.n_vertices != len(vertices):
        raise LatticeMeshError(
            f"topology has {topology.n_vertices} vertices but {len(vertices)} positions given"
        )


def _check_vertex_weights(weights, n_vertices: int) -> np.ndarray:
    if weights is None:
        return np.ones(n_vertices)
    array = np.array(weights, dtype=np.float64)
    if array.shape != (n_vertices,):
        raise LatticeMeshError(f"vertex_weights must have shape ({n_vertices},), got {array.shape}")
    bad = np.flatnonzero(~((array >= 0) & (array <= 1)))
    if len(bad):
        raise LatticeMeshError(f"vertex_weights[{bad[0]}]={array[bad[0]]} is outside [0, 1]")
    return array


def _edge_ids(topology: Topology, pairs: np.ndarray) -> np.ndarray:
    n = topology.n_vertices
    lo, hi = np.minimum(pairs[:, 0], pairs[:, 1]), np.maximum(pairs[:, 0], pairs[:, 1])
    keys = topology.edges[:, 0] * n + topology.edges[:, 1]
    wanted = lo * n + hi
    pos = np.minimum(np.searchsorted(keys, wanted), len(keys) - 1)
    missing = np.flatnonzero(keys[pos] != wanted)
    if len(missing):
        a, b = pairs[missing[0]]
        raise LatticeMeshError(f"edge ({a}, {b}) is not an edge of the mesh")
    return pos


def _check_edge_weights(weights: EdgeWeights, topology: Topology) -> np.ndarray:
    n_edges = topology.n_edges
    if weights is None:
        return np.ones(n_edges)
    if isinstance(weights, Mapping):
        array = np.ones(n_edges)
        if weights:
            try:
                pairs = np.array([[int(a), int(b)] for a, b in weights], dtype=np.int64)
            except (TypeError, ValueError) as exc:
                raise LatticeMeshError("edge_weights keys must be (a, b) vertex pairs") from exc
            values = np.array(list(weights.values()), dtype=np.float64)
            array[_edge_ids(topology, pairs)] = values
            bad = np.flatnonzero(~((values >= 0) & (values <= 1)))
            if len(bad):
                a, b = pairs[bad[0]]
                raise LatticeMeshError(
                    f"edge_weights[({a}, {b})]={values[bad[0]]} is outside [0, 1]"
                )
        return array
    array = np.array(weights, dtype=np.float64)
    if array.shape != (n_edges,):
        raise LatticeMeshError(f"edge_weights must have shape ({n_edges},), got {array.shape}")
    bad = np.flatnonzero(~((array >= 0) & (array <= 1)))
    if len(bad):
        a, b = topology.edges[bad[0]]
        raise LatticeMeshError(
            f"edge_weights[{bad[0]}] (edge ({a}, {b}))={array[bad[0]]} is outside [0, 1]"
        )
    return array


def first_degenerate_face(topology: Topology, vertices: np.ndarray) -> int:
    """The first face whose vector area is at most 1e-12 of its longest edge squared, or -1.

    The sum over a face's corners of (p_i - p_0) x (p_i+1 - p_0) is twice its vector area; it
    vanishes for collinear or coincident corners. Vectorised over all corners; the compiled
    twin :func:`lattice_core.kernels.first_degenerate_face` computes the same in one pass.
    """
    offsets, indices = topology.offsets, topology.indices
    starts = offsets[:-1]
    sizes = np.diff(offsets)
    following = np.arange(1, len(indices) + 1)
    following[offsets[1:] - 1] = starts  # each face's last corner wraps to its first
    origin = vertices[np.repeat(indices[starts], sizes)]
    s = vertices[indices] - origin
    d = vertices[indices[following]] - origin
    area = np.add.reduceat(np.cross(s, d), starts, axis=0)
    longest2 = np.maximum.reduceat(np.einsum("ij,ij->i", d - s, d - s), starts)
    bad = np.flatnonzero(np.sqrt(np.einsum("ij,ij->i", area, area)) <= 1e-12 * longest2)
    return int(bad[0]) if len(bad) else -1


def _raise_if_degenerate(bad: int, topology: Topology) -> None:
    if bad >= 0:
        face = topology.indices[topology.offsets[bad] : topology.offsets[bad + 1]]
        raise LatticeMeshError(f"face {bad} {face.tolist()} is degenerate (zero area)")
