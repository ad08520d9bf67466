"""QEM edge-collapse simplification whose quadrics are evaluated at rounded surface points.

Garland and Heckbert, "Surface simplification using quadric error metrics" (SIGGRAPH 1997),
with the Lattice twist of docs/rounding.md §5 (after Takeuchi et al.'s Loop-limit variant):
the point that must sit on the data is the *surface point* P0 of the merged vertex, not its
control vertex. For a triangle star at full weight P0 = r x + s with r = 2/3 and
s = (1/(3k)) * (sum of the k neighbours' control positions); on a boundary r = 3/4 and
s = (x_prev + x_next)/8. The cost E(x) = Q(P0(x)) is minimised by the classic optimum
P* = -A^-1 b and the control position x = (P* - s)/r; each collapse records both.

Pipeline (:func:`simplify`):

1. Pre-reduce a large input with fast-simplification to an intermediate size (a few times the
   target) and check it is a manifold (re-cleaning it if fast-simplification broke that).
2. Per intermediate vertex, sum the area-weighted plane quadrics of the *dense* faces nearest
   to it, plus boundary-preserving quadrics (planes through boundary edges, normal to the face).
3. Heap-ordered collapses with the usual guards: link condition (keeps the mesh a manifold),
   no normal flips, no new slivers, valence >= 3, boundary edges only along the boundary, no
   pinching of two boundaries, at least four faces.
4. The collapse order is recorded (:class:`QemHistory`), so the mesh at any face count between
   the intermediate and the target is a replay of a prefix (the conversion's tolerance search
   uses this instead of re-simplifying).
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from lattice_core.distance import check_triangles
from lattice_core.topology import LatticeMeshError, _frozen, build_topology

ProgressFn = Callable[[str, float], None]

BOUNDARY_WEIGHT = 100.0
MIN_NORMAL_DOT = 0.05  # cosine between a face's normal before and after a collapse
MIN_QUALITY = 0.05  # 4 sqrt(3) area / sum of squared edge lengths; 1 for equilateral


@dataclass(frozen=True)
class SimplifiedMesh:
    """A triangle lattice from QEM.

    Attributes:
        points: (V, 3) surface points P* (where each lattice vertex's rounded point should be).
        controls: (V, 3) control positions tracked during the collapses (x = (P* - s)/r); the
            conversion re-solves them globally from ``points``.
        faces: (F, 3) oriented triangles.
        source: (V,) index of each vertex in the intermediate mesh of the history.
    """

    points: np.ndarray
    controls: np.ndarray
    faces: np.ndarray
    source: np.ndarray


@dataclass(frozen=True)
class QemHistory:
    """An intermediate triangle mesh and the ordered collapses applied to it.

    Collapse i merges vertex ``removed[i]`` into ``kept[i]`` and moves the kept vertex's surface
    point to ``points[i]`` and its control position to ``controls[i]``
    (= (points[i] - s[i]) / r[i]); ``costs[i]`` is its quadric error, ``quadrics[i]`` the
    merged (4, 4) quadric it minimised (in units of the diagonal) and ``faces_after[i]`` the
    face count after it.
    """

    vertices: np.ndarray
    faces: np.ndarray
    initial_controls: np.ndarray
    kept: np.ndarray
    removed: np.ndarray
    points: np.ndarray
    controls: np.ndarray
    r: np.ndarray
    s: np.ndarray
    costs: np.ndarray
    quadrics: np.ndarray
    faces_after: np.ndarray

    @property
    def min_faces(self) -> int:
        return int(self.faces_after[-1]) if len(self.faces_after) else len(self.faces)

    @property
    def max_faces(self) -> int:
        return len(self.faces)

    def steps_for(self, n_faces: int) -> int:
        """Number of collapses whose result has the fewest faces >= ``n_faces``."""
        return int(np.searchsorted(-self.faces_after, -n_faces, side="right"))

    def mesh_at(self, n_faces: int) -> SimplifiedMesh:
        """The mesh after the collapses that bring it closest to (not below) ``n_faces`` faces."""
        return self.replay(self.steps_for(n_faces))

    def replay(self, steps: int) -> SimplifiedMesh:
        """The mesh after the first ``steps`` collapses (vectorised; no re-simplification)."""
        if not 0 <= steps <= len(self.kept):
            raise LatticeMeshError(f"steps must be in 0..{len(self.kept)}, got {steps}")
        n = len(self.vertices)
        parent = np.arange(n)
        parent[self.removed[:steps]] = self.kept[:steps]
        root = parent[parent]
        while not np.array_equal(root, parent):
            parent, root = root, root[root]
        points = np.array(self.vertices, dtype=np.float64)
        controls = np.array(self.initial_controls, dtype=np.float64)
        # Last assignment per kept vertex wins: take each vertex's final collapse in the prefix.
        kept = self.kept[:steps][::-1]
        _, last = np.unique(kept, return_index=True)
        last = steps - 1 - last
        points[self.kept[last]] = self.points[last]
        controls[self.kept[last]] = self.controls[last]
        faces = root[self.faces]
        alive = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2])
        alive &= faces[:, 0] != faces[:, 2]
        faces = faces[alive]
        used = np.unique(faces)
        remap = np.full(n, -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        return SimplifiedMesh(
            points=_frozen(points[used]),
            controls=_frozen(controls[used]),
            faces=_frozen(remap[faces]),
            source=_frozen(used),
        )


def plane_quadrics(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 4, 4) area-weighted plane quadrics per vertex (a third of each face's area each)."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    cross = np.cross(b - a, c - a)
    area2 = np.linalg.norm(cross, axis=1)
    good = area2 > 0
    n = np.zeros_like(cross)
    n[good] = cross[good] / area2[good, None]
    p = np.concatenate([n, -np.einsum("ij,ij->i", n, a)[:, None]], axis=1)
    k = (area2 / 6.0)[:, None, None] * p[:, :, None] * p[:, None, :]
    q = np.zeros((len(vertices), 4, 4))
    for i in range(3):
        np.add.at(q, faces[:, i], k)
    return q


def boundary_quadrics(vertices: np.ndarray, faces: np.ndarray, weight: float) -> np.ndarray:
    """(V, 4, 4) quadrics of planes through boundary edges, normal to their face."""
    src = faces.ravel()
    dst = faces[:, [1, 2, 0]].ravel()
    key = src * len(vertices) + dst
    rev = dst * len(vertices) + src
    boundary = ~np.isin(key, rev)
    q = np.zeros((len(vertices), 4, 4))
    if not boundary.any():
        return q
    face = np.repeat(np.arange(len(faces)), 3)[boundary]
    s, d = src[boundary], dst[boundary]
    tri = vertices[faces[face]]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    e = vertices[d] - vertices[s]
    m = np.cross(e, fn)
    norm = np.linalg.norm(m, axis=1)
    ok = norm > 0
    m = m[ok] / norm[ok, None]
    s, d, e = s[ok], d[ok], e[ok]
    p = np.concatenate([m, -np.einsum("ij,ij->i", m, vertices[s])[:, None]], axis=1)
    k = (weight * np.einsum("ij,ij->i", e, e))[:, None, None] * p[:, :, None] * p[:, None, :]
    np.add.at(q, s, k)
    np.add.at(q, d, k)
    return q


def triangle_vertex_point_matrix(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """R with P0 = R @ X for an all-triangle lattice at full weights (docs/rounding.md §3.7).

    Interior vertex: 2/3 x_v + (1/(3k)) sum of its k neighbours. Boundary vertex:
    3/4 x_v + 1/8 (x_prev + x_next) along the boundary.
    """
    src = faces.ravel()
    dst = faces[:, [1, 2, 0]].ravel()
    key = src * n_vertices + dst
    rev = dst * n_vertices + src
    is_bnd_he = ~np.isin(key, rev)
    bnd_vertex = np.zeros(n_vertices, dtype=bool)
    bnd_vertex[src[is_bnd_he]] = True
    # Interior: each neighbour appears in exactly two of the k corner points (1/6 each).
    valence = np.bincount(src, minlength=n_vertices).astype(np.float64)
    inner = ~bnd_vertex[src]
    rows = [np.arange(n_vertices)]
    cols = [np.arange(n_vertices)]
    vals = [np.where(bnd_vertex, 0.75, 2.0 / 3.0)]
    rows.append(src[inner])
    cols.append(dst[inner])
    vals.append(1.0 / (3.0 * valence[src[inner]]))
    b_src, b_dst = src[is_bnd_he], dst[is_bnd_he]
    rows += [b_src, b_dst]
    cols += [b_dst, b_src]
    vals += [np.full(len(b_src), 0.125), np.full(len(b_src), 0.125)]
    return sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(n_vertices, n_vertices),
    )


def simplify(
    vertices: np.ndarray,
    faces: np.ndarray,
    target_faces: int,
    *,
    intermediate_faces: int | None = None,
    quadric_mesh: tuple[np.ndarray, np.ndarray] | None = None,
    importance: np.ndarray | None = None,
    progress: ProgressFn | None = None,
) -> QemHistory:
    """Simplify a clean oriented manifold triangle mesh down to about ``target_faces`` faces.

    Args:
        vertices, faces: the mesh (run :func:`lattice_core.clean.clean_mesh` first).
        target_faces: wanted face count (>= 4). Fewer collapses happen if the guards block them;
            read :attr:`QemHistory.min_faces`.
        intermediate_faces: size of the fast-simplification pre-reduction (default 6 x target,
            at least 2,000); the own collapses start from there. The history can replay any
            face count between ``target_faces`` and this.
        quadric_mesh: (vertices, faces) whose plane quadrics drive the costs (default: the
            input itself); pass the dense mesh when the input is already reduced.
        importance: (V_q,) non-negative factor per quadric-mesh vertex scaling its quadric, to
            keep more vertices where a previous fit left large errors (the conversion's
            error-driven second pass).
        progress: ``progress(stage, fraction)`` callback.

    Returns:
        The :class:`QemHistory`; ``history.mesh_at(n)`` gives the mesh with n faces.

    Raises:
        LatticeMeshError for bad arrays, a non-manifold input or ``target_faces`` < 4.
    """
    v, f = check_triangles(vertices, faces, "input mesh")
    if target_faces < 4:
        raise LatticeMeshError(f"target_faces must be >= 4, got {target_faces}")
    build_topology(f, len(v))  # raises unless an oriented manifold
    if intermediate_faces is None:
        intermediate_faces = max(6 * target_faces, 2000)
    iv, if_ = _pre_reduce(v, f, intermediate_faces)
    qv, qf = (v, f) if quadric_mesh is None else check_triangles(*quadric_mesh, "quadric mesh")
    dense_q = plane_quadrics(qv, qf)
    if importance is not None:
        importance = np.asarray(importance, dtype=np.float64)
        if importance.shape != (len(qv),) or not (importance >= 0).all():
            raise LatticeMeshError(
                f"importance must be ({len(qv)},) non-negative factors, "
                f"got shape {importance.shape}"
            )
        dense_q = dense_q * importance[:, None, None]
    if len(qv) == len(iv) and np.array_equal(qv, iv):
        q = dense_q
    else:
        nearest = cKDTree(iv).query(qv)[1]
        q = np.zeros((len(iv), 4, 4))
        np.add.at(q, nearest, dense_q)
    diag = float(np.linalg.norm(iv.max(axis=0) - iv.min(axis=0)))
    q += boundary_quadrics(iv, if_, BOUNDARY_WEIGHT)
    # Quadrics scale as length^4 (area x distance^2); normalise so that thresholds are unitless.
    q /= diag**4
    r_mat = triangle_vertex_point_matrix(if_, len(iv))
    controls0 = spla.splu(r_mat.tocsc()).solve(iv)
    return _Collapser(iv, if_, q, controls0, progress).run(target_faces)


def _pre_reduce(v: np.ndarray, f: np.ndarray, intermediate_faces: int):
    """fast-simplification down to about ``intermediate_faces``, keeping the input's topology.

    Its result is accepted only if it is an oriented manifold with no more boundary edges than
    the input (it can tear holes into closed surfaces or flip faces); the target grows on each
    failure, and after four failures the input goes to the own collapse loop unreduced.
    """
    if len(f) <= intermediate_faces:
        return v, f
    import fast_simplification

    input_boundary = int(build_topology(f, len(v)).edge_boundary.sum())
    count = intermediate_faces
    for _ in range(4):
        rv, rf = fast_simplification.simplify(
            np.array(v, dtype=np.float64), np.array(f, dtype=np.int64), target_count=count
        )
        rf = np.asarray(rf, dtype=np.int64)
        try:
            reduced = build_topology(rf, len(rv))
        except LatticeMeshError:
            reduced = None
        if reduced is not None and int(reduced.edge_boundary.sum()) <= input_boundary:
            return np.asarray(rv, dtype=np.float64), rf
        count = min(len(f), int(count * 1.5))
    return v, f


def _quality(tri: np.ndarray) -> np.ndarray:
    """(k,) 4 sqrt(3) area / sum of squared edge lengths for (k, 3, 3) triangles."""
    e0 = tri[:, 1] - tri[:, 0]
    e1 = tri[:, 2] - tri[:, 1]
    e2 = tri[:, 0] - tri[:, 2]
    area2 = np.linalg.norm(np.cross(e0, -e2), axis=1)
    denom = (e0 * e0).sum(1) + (e1 * e1).sum(1) + (e2 * e2).sum(1)
    return 2.0 * math.sqrt(3.0) * area2 / np.maximum(denom, 1e-300)


class _Collapser:
    """Mutable state of the heap-ordered collapse loop (local, O(valence) work per collapse)."""

    def __init__(self, vertices, faces, quadrics, controls, progress):
        self.v0 = vertices
        self.f0 = faces
        self.P = np.array(vertices, dtype=np.float64)
        self.X = np.array(controls, dtype=np.float64)
        self.X0 = _frozen(np.array(controls, dtype=np.float64))
        self.Q = quadrics
        self.F = np.array(faces, dtype=np.int64)
        self.face_alive = np.ones(len(faces), dtype=bool)
        self.n_faces = len(faces)
        self.vf: list[set[int]] = [set() for _ in range(len(vertices))]
        for i, tri in enumerate(faces.tolist()):
            for x in tri:
                self.vf[x].add(i)
        self.stamp = np.zeros(len(vertices), dtype=np.int64)
        self.alive = np.ones(len(vertices), dtype=bool)
        self.progress = progress
        self.history: list[tuple] = []

    # -- geometry helpers ------------------------------------------------------------------
    def _best_points(self, u: np.ndarray, w: np.ndarray):
        """Optimal merged surface points and their costs for edges (u[i], w[i])."""
        q = self.Q[u] + self.Q[w]
        a, b, c = q[:, :3, :3], q[:, :3, 3], q[:, 3, 3]
        pu, pw = self.P[u], self.P[w]
        mid = 0.5 * (pu + pw)
        length = np.linalg.norm(pw - pu, axis=1)
        scale = np.trace(a, axis1=1, axis2=2) / 3.0
        det = np.linalg.det(a)
        ok = np.abs(det) > 1e-9 * np.maximum(scale, 1e-300) ** 3
        x = mid.copy()
        if ok.any():
            x[ok] = np.linalg.solve(a[ok], -b[ok][:, :, None])[:, :, 0]
            # A nearly singular A can throw the optimum far away: keep it near the edge.
            far = np.linalg.norm(x - mid, axis=1) > length
            ok &= ~far
        candidates = np.stack([x, pu, pw, mid], axis=1)  # (m, 4, 3)
        cost = (
            np.einsum("mki,mij,mkj->mk", candidates, a, candidates)
            + 2.0 * np.einsum("mki,mi->mk", candidates, b)
            + c[:, None]
        )
        cost[~ok, 0] = np.inf
        best = np.argmin(cost, axis=1)
        pick = np.arange(len(u))
        return candidates[pick, best], np.maximum(cost[pick, best], 0.0)

    def _neighbours(self, v: int) -> set[int]:
        out: set[int] = set()
        F = self.F
        for f in self.vf[v]:
            out.update(F[f].tolist())
        out.discard(v)
        return out

    def _is_boundary_vertex(self, v: int) -> bool:
        # A vertex is on the boundary when its fan is open: some neighbour shares one face only.
        count: dict[int, int] = {}
        F = self.F
        for f in self.vf[v]:
            for x in F[f].tolist():
                if x != v:
                    count[x] = count.get(x, 0) + 1
        return any(c == 1 for c in count.values())

    def _push_edges(self, heap, v: int) -> None:
        nbrs = np.fromiter(self._neighbours(v), dtype=np.int64)
        if len(nbrs) == 0:
            return
        us = np.full(len(nbrs), v)
        pts, cost = self._best_points(us, nbrs)
        sv = int(self.stamp[v])
        for w, c, p in zip(nbrs.tolist(), cost.tolist(), pts, strict=True):
            self.counter += 1
            heapq.heappush(heap, (c, self.counter, v, w, sv, int(self.stamp[w]), p))

    # -- the collapse ----------------------------------------------------------------------
    def _try_collapse(self, a: int, b: int, p: np.ndarray, cost: float) -> bool:
        F = self.F
        shared = self.vf[a] & self.vf[b]
        if not shared or len(shared) > 2:
            return False
        if self.n_faces - len(shared) < 4:
            return False
        na, nb = self._neighbours(a), self._neighbours(b)
        opposite = set()
        for f in shared:
            opposite.update(F[f].tolist())
        opposite -= {a, b}
        # Link condition: the only common neighbours are the edge's opposite vertices.
        if (na & nb) != opposite:
            return False
        a_bnd, b_bnd = self._is_boundary_vertex(a), self._is_boundary_vertex(b)
        edge_bnd = len(shared) == 1
        if a_bnd and b_bnd and not edge_bnd:
            return False  # would pinch two boundary stretches together
        # Valence: merged vertex and opposite vertices keep >= 3 neighbours.
        if len(na | nb) - 2 < 3:
            return False
        for c in opposite:
            if len(self._neighbours(c)) - 1 < 3:
                return False
        # Faces that survive and move: no flips, no slivers.
        moving = [f for f in (self.vf[a] | self.vf[b]) if f not in shared]
        if moving:
            idx = F[moving]
            old = self.P[idx]
            new = old.copy()
            new[(idx == a) | (idx == b)] = p
            n_old = np.cross(old[:, 1] - old[:, 0], old[:, 2] - old[:, 0])
            n_new = np.cross(new[:, 1] - new[:, 0], new[:, 2] - new[:, 0])
            len_old = np.linalg.norm(n_old, axis=1)
            len_new = np.linalg.norm(n_new, axis=1)
            if np.any(len_new <= 1e-14 * max(len_old.max(), 1e-300)):
                return False
            cos = (n_old * n_new).sum(1) / (len_old * len_new)
            if np.any(cos < MIN_NORMAL_DOT):
                return False
            q_new = _quality(new).min()
            if q_new < MIN_QUALITY and q_new < _quality(old).min():
                return False
        # Apply: b merges into a.
        for f in shared:
            for x in F[f].tolist():
                self.vf[x].discard(f)
            self.face_alive[f] = False
        for f in list(self.vf[b]):
            row = F[f]
            row[row == b] = a
            self.vf[a].add(f)
        self.vf[b] = set()
        self.alive[b] = False
        self.n_faces -= len(shared)
        self.Q[a] = self.Q[a] + self.Q[b]
        self.P[a] = p
        r, s = self._rounding_terms(a, a_bnd or b_bnd)
        self.X[a] = (p - s) / r
        self.stamp[a] += 1
        self.stamp[b] += 1
        self.history.append(
            (a, b, p.copy(), self.X[a].copy(), r, s, self.n_faces, cost, self.Q[a].copy())
        )
        return True

    def _rounding_terms(self, v: int, boundary: bool):
        """(r, s) with P0(v) = r x_v + s from the current neighbours' control positions."""
        nbrs = self._neighbours(v)
        if boundary:
            count: dict[int, int] = {}
            for f in self.vf[v]:
                for x in self.F[f].tolist():
                    if x != v:
                        count[x] = count.get(x, 0) + 1
            ends = [x for x, c in count.items() if c == 1]
            if len(ends) == 2:
                return 0.75, 0.125 * (self.X[ends[0]] + self.X[ends[1]])
        k = len(nbrs)
        return 2.0 / 3.0, self.X[list(nbrs)].sum(axis=0) / (3.0 * k)

    def run(self, target_faces: int) -> QemHistory:
        edges = np.unique(np.sort(self.F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
        pts, cost = self._best_points(edges[:, 0], edges[:, 1])
        heap = [
            (c, i, int(u), int(w), 0, 0, p)
            for i, ((u, w), c, p) in enumerate(zip(edges.tolist(), cost.tolist(), pts, strict=True))
        ]
        self.counter = len(heap)
        heapq.heapify(heap)
        start = self.n_faces
        total = max(start - target_faces, 1)
        report_every = max(total // 50, 1)
        while heap and self.n_faces > target_faces:
            c, _, a, b, sa, sb, p = heapq.heappop(heap)
            if not (self.alive[a] and self.alive[b]):
                continue
            if self.stamp[a] != sa or self.stamp[b] != sb:
                continue
            before = self.n_faces
            if self._try_collapse(a, b, p, c):
                self._push_edges(heap, a)
                if (
                    self.progress
                    and (start - self.n_faces) // report_every != (start - before) // report_every
                ):
                    self.progress("simplify", (start - self.n_faces) / total)
        return self._history()

    def _history(self) -> QemHistory:
        h = self.history
        k = len(h)
        return QemHistory(
            vertices=_frozen(self.v0),
            faces=_frozen(self.f0),
            initial_controls=self.X0,
            kept=_frozen(np.array([x[0] for x in h], dtype=np.int64)),
            removed=_frozen(np.array([x[1] for x in h], dtype=np.int64)),
            points=_frozen(np.array([x[2] for x in h], dtype=np.float64).reshape(k, 3)),
            controls=_frozen(np.array([x[3] for x in h], dtype=np.float64).reshape(k, 3)),
            r=_frozen(np.array([x[4] for x in h], dtype=np.float64)),
            s=_frozen(np.array([x[5] for x in h], dtype=np.float64).reshape(k, 3)),
            faces_after=_frozen(np.array([x[6] for x in h], dtype=np.int64)),
            costs=_frozen(np.array([x[7] for x in h], dtype=np.float64)),
            quadrics=_frozen(np.array([x[8] for x in h], dtype=np.float64).reshape(k, 4, 4)),
        )
