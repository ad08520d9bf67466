"""The Lattice surface: a rounded Lattice mesh you can tessellate, evaluate and project onto."""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import numpy.typing as npt
import scipy.sparse as sp
from scipy.spatial import cKDTree

from lattice_core import gregory
from lattice_core.mesh import LatticeMesh
from lattice_core.rounding import RoundingStencil, build_stencil
from lattice_core.tessellate import TessellationPlan, build_plan

_STENCIL_CACHE_SIZE = 64
_stencils: OrderedDict[tuple[str, str], _CachedStencil] = OrderedDict()
_stencils_lock = threading.Lock()


@dataclass(eq=False)
class _CachedStencil:
    stencil: RoundingStencil
    plans: dict[int, TessellationPlan] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def plan(self, n: int) -> TessellationPlan:
        with self.lock:
            plan = self.plans.get(n)
            if plan is None:
                plan = self.plans[n] = build_plan(self.stencil, n)
            return plan


def _weights_digest(mesh: LatticeMesh) -> str:
    h = hashlib.sha256(mesh.vertex_weights.tobytes())
    h.update(mesh.edge_weights.tobytes())
    return h.hexdigest()


def _cached_stencil(mesh: LatticeMesh) -> _CachedStencil:
    key = (mesh.topology.digest, _weights_digest(mesh))
    with _stencils_lock:
        entry = _stencils.get(key)
        if entry is not None:
            _stencils.move_to_end(key)
            return entry
    entry = _CachedStencil(build_stencil(mesh))
    with _stencils_lock:
        _stencils[key] = entry
        while len(_stencils) > _STENCIL_CACHE_SIZE:
            _stencils.popitem(last=False)
    return entry


def round_mesh(mesh: LatticeMesh) -> LatticeSurface:
    """Round a Lattice mesh into its smooth Lattice surface.

    The rounding stencil is built once per (topology, weights) and cached (LRU of 64), so rounding
    a mesh whose vertices moved (same topology and weights) costs one sparse product.
    """
    return LatticeSurface(mesh, _cached_stencil(mesh))


@dataclass(frozen=True, eq=False)
class TriangleMesh:
    """A tessellated Lattice surface.

    Attributes:
        vertices: (N, 3) float64, welded: a closed lattice gives a closed 2-manifold.
        faces: (T, 3) int64, outward (counter-clockwise) triangles.
        normals: (N, 3) unit normals (averaged over the sheets at a crease).
        split_vertices: (Ns,) welded vertex of each render vertex; creases have one render
            vertex per sheet so that renderers show the normal jump.
        split_faces: (T, 3) triangles over render vertices.
        split_normals: (Ns, 3) normals of the render vertices.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    split_vertices: np.ndarray
    split_faces: np.ndarray
    split_normals: np.ndarray

    @property
    def n_triangles(self) -> int:
        return len(self.faces)

    def render_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(positions, normals, faces) with crease vertices split per sheet."""
        return self.vertices[self.split_vertices], self.split_normals, self.split_faces


@dataclass(frozen=True)
class Projection:
    """Closest surface points: sub-patch, parameters, position, normal and distance per query."""

    patch: np.ndarray
    u: np.ndarray
    v: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    distance: np.ndarray


class LatticeSurface:
    """Smooth surface of a Lattice mesh: one bicubic Gregory sub-patch per M1 vertex.

    Sub-patch ``p`` belongs to lattice face ``patch_lattice_face[p]``; (u, v) in [0, 1]^2.
    """

    def __init__(self, mesh: LatticeMesh, cached: _CachedStencil) -> None:
        self.mesh = mesh
        self._cached = cached
        self.stencil = cached.stencil

    @property
    def n_patches(self) -> int:
        return self.stencil.n_patches

    @property
    def patch_lattice_face(self) -> np.ndarray:
        return self.stencil.patch_lattice_face

    def _control_by_patch(self, dtype: np.dtype) -> np.ndarray:
        """(3, P, 20): control points, one contiguous (patch, slot) block per coordinate.

        Summed in double precision whatever ``dtype`` (then rounded once).
        """
        cache = self.__dict__.setdefault("_controls_by_dtype", {})
        control = cache.get(dtype)
        if control is None:
            from lattice_core import kernels

            W, C = self.stencil.m1_point, self.stencil.control_over_m1
            control = cache[dtype] = np.empty((3, self.n_patches, 20), dtype=dtype)
            kernels.control_points(
                W.indptr,
                W.indices,
                W.data,
                C.indptr,
                C.indices,
                C.data,
                self.stencil.control_source,
                np.ascontiguousarray(self.mesh.vertices),
                control,
            )
        return control

    @cached_property
    def control_points(self) -> np.ndarray:
        """(P, 20, 3) Gregory control points of every sub-patch."""
        return self._control_by_patch(_FLOAT64).transpose(1, 2, 0)

    @cached_property
    def vertex_points(self) -> np.ndarray:
        """(V, 3) P0: where each lattice vertex lands on the surface."""
        return self.stencil.vertex_point @ self.mesh.vertices

    @property
    def vertex_point_matrix(self) -> sp.csr_matrix:
        """R (V, V): vertex_points = R @ mesh.vertices."""
        return self.stencil.vertex_point

    def with_vertices(self, vertices: np.ndarray) -> LatticeSurface:
        """The surface of the same topology and weights with new lattice positions (warm)."""
        return LatticeSurface(self.mesh.with_vertices(vertices), self._cached)

    def plan(self, n: int) -> TessellationPlan:
        return self._cached.plan(n)

    # -- tessellation ---------------------------------------------------------------------------
    def tessellate(self, n: int, *, dtype: npt.DTypeLike = np.float64) -> TriangleMesh:
        """Watertight triangle mesh at tessellation number n >= 1 (2 n^2 triangles per patch).

        ``dtype=np.float32`` computes and returns single precision (1.4-2x faster, ~1e-7
        relative error): enough for rendering, for coordinates within about 1e-9..1e9 (it holds
        |du x dv|^2, lengths to the fourth power); float64 (default) is the reference.

        Positions and du, dv come from dense products of the plan's Gregory bases with the
        control points: the inner samples patch-major, straight into the output, and the rim
        (sides and corners, shared between patches) gathered from a sample-major product.
        Normals are du x dv, the exact M1-face normal at sub-patch corners where du x dv is
        weak, and the offset rule where it vanishes.
        """
        from lattice_core import kernels

        plan = self.plan(n)
        real = np.dtype(dtype)
        rim_basis, inner_basis = plan.bases_as(real)
        control = self._control_by_patch(real)
        P = self.n_patches
        floor = _FRAME_FLOOR * self.mesh.diagonal
        # Below this |du x dv|^2 against the frame's size^4, the normal is round-off: a
        # degenerate frame (single precision leaves directions up to ~1e-4 of it).
        threshold = 1e-16 if real == np.float64 else 1e-7
        usable_limit, weak_limit = np.empty(P, dtype=real), np.empty(P, dtype=real)
        one = real.type(1)
        kernels.frame_limits(control, _CORNER_SLOTS, threshold, floor, usable_limit, weak_limit)
        points = np.empty((len(plan.weld), 3), dtype=real)
        normals = np.empty_like(points)
        usable = np.empty(len(plan.weld), dtype=bool)
        n_rim = plan.n_rim

        # Rim: (3 samples, 20) x (20, P) per coordinate, sample-major; each rim vertex reads
        # its home's column.
        rim = np.matmul(rim_basis, control.transpose(0, 2, 1))
        weak = np.empty(n_rim, dtype=bool)
        kernels.rim_frames(
            rim.reshape(9, -1),
            plan.rim_flat,
            plan.rim_order,
            plan.home_patch,
            usable_limit,
            weak_limit,
            points[:n_rim],
            normals[:n_rim],
            usable[:n_rim],
            weak,
            one,
        )
        # Inner block: patch-major products land in output order, with no gather, in chunks
        # whose products stay in cache.
        K = inner_basis.shape[1] // 3
        chunk = max(1, min(P, _INNER_CHUNK_SAMPLES // max(K, 1)))
        grid = np.empty((3 * chunk, 3 * K), dtype=real)
        inner_points = points[n_rim:].reshape(P, -1, 3)
        inner_normals = normals[n_rim:].reshape(P, -1, 3)
        inner_usable = usable[n_rim:].reshape(P, -1)
        for p0 in range(0, P, chunk):
            b = min(chunk, P - p0)
            patches = control[:, p0 : p0 + b]
            g = np.matmul(patches.reshape(3 * b, 20), inner_basis, out=grid[: 3 * b])
            kernels.inner_frames(
                g,
                usable_limit[p0 : p0 + b],
                inner_points[p0 : p0 + b],
                inner_normals[p0 : p0 + b],
                inner_usable[p0 : p0 + b],
                one,
            )

        # At a sub-patch corner du x dv is parallel to the exact M1-face normal (docs/rounding.md
        # §3.4); where the frame is weak or degenerate there, take the exact normal instead.
        corner_weak = weak[plan.corner_rows]
        if corner_weak.any():
            rows, faces = plan.corner_rows[corner_weak], plan.corner_faces[corner_weak]
            t1 = self.stencil.fourier_cos[faces] @ self.mesh.vertices
            t2 = self.stencil.fourier_sin[faces] @ self.mesh.vertices
            exact = np.cross(t1, t2)
            good = _nondegenerate(exact, t1, t2, floor)
            normals[rows[good]] = _unit(exact[good]).astype(real)
            usable[rows[good]] = True
        bad = np.flatnonzero(~usable)
        if len(bad):
            u, v = gregory.grid(plan.n)
            s = plan.home_sample[bad]
            normals[bad] = _unit(self._offset_normals(plan.home_patch[bad], u[s], v[s])).astype(
                real
            )
        if plan.rim_weld_matrix is None:
            vertices, welded = points, normals
        else:
            # Only rim vertices merge; the inner block is copied across as it is.
            rim_w = plan.n_rim_welded
            vertices = np.empty((plan.n_welded, 3), dtype=real)
            vertices[plan.weld[: plan.n_rim]] = points[: plan.n_rim]
            vertices[rim_w:] = points[plan.n_rim :]
            welded = np.empty_like(vertices)
            welded[:rim_w] = _unit(
                plan.rim_weld_matrix @ normals[: plan.n_rim],
                fallback=lambda: _area_normals(vertices, plan.faces)[:rim_w],
            )
            welded[rim_w:] = normals[plan.n_rim :]
        return TriangleMesh(
            vertices=vertices,
            faces=plan.faces,
            normals=welded,
            split_vertices=plan.weld,
            split_faces=plan.split_faces,
            split_normals=normals,
        )

    def tessellation_matrix(self, n: int) -> sp.csr_matrix:
        """T_n (N, V): tessellate(n).vertices = T_n @ mesh.vertices."""
        plan = self.plan(n)
        rows = self.sample_matrix(plan.home_patch, *[g[plan.home_sample] for g in gregory.grid(n)])
        welded = sp.csr_matrix(
            (np.ones(len(plan.weld)), (plan.weld, np.arange(len(plan.weld)))),
            shape=(plan.n_welded, len(plan.weld)),
        )
        counts = np.bincount(plan.weld, minlength=plan.n_welded).astype(np.float64)
        return (sp.diags(1.0 / counts) @ welded @ rows).tocsr()

    # -- evaluation -----------------------------------------------------------------------------
    def sample_matrix(self, patch, u, v) -> sp.csr_matrix:
        """(S, V) sparse rows a(patch, u, v): surface points = rows @ mesh.vertices (fitting)."""
        patch, u, v = self._check_params(patch, u, v)
        W, _, _ = gregory.basis(u, v)
        S = len(patch)
        cols = (20 * patch[:, None] + np.arange(20)[None, :]).ravel()
        B = sp.csr_matrix(
            (W.ravel(), (np.repeat(np.arange(S), 20), cols)), shape=(S, 20 * self.n_patches)
        )
        return (B @ self.stencil.control).tocsr()

    def derivatives(self, patch, u, v) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points and first derivatives (S, 3) each at sub-patch parameters."""
        patch, u, v = self._check_params(patch, u, v)
        W, Wu, Wv = gregory.basis(u, v)
        C = self.control_points[patch]
        return (
            np.einsum("sk,skd->sd", W, C),
            np.einsum("sk,skd->sd", Wu, C),
            np.einsum("sk,skd->sd", Wv, C),
        )

    def evaluate(self, patch, u, v) -> tuple[np.ndarray, np.ndarray]:
        """Points (S, 3) and unit normals (S, 3) at sub-patch parameters (batched).

        Args:
            patch: (S,) sub-patch indices in [0, n_patches).
            u, v: (S,) parameters in [0, 1].
        Raises ValueError naming the first bad index or parameter.
        """
        points, du, dv = self.derivatives(patch, u, v)
        normals = np.cross(du, dv)
        bad = ~_nondegenerate(normals, du, dv, _FRAME_FLOOR * self.mesh.diagonal)
        if bad.any():
            p, uu, vv = self._check_params(patch, u, v)
            normals[bad] = self._offset_normals(p[bad], uu[bad], vv[bad])
        return points, _unit(normals)

    def _offset_normals(self, patch, u, v, step: float = 1e-3) -> np.ndarray:
        """Normals a small step toward the patch centre, where du x dv vanishes
        (docs/rounding.md §3.6)."""
        du_, dv_ = 0.5 - u, 0.5 - v
        length = np.hypot(du_, dv_)
        length = np.where(length > 0, length, 1.0)
        uu = np.clip(u + step * du_ / length, 0, 1)
        vv = np.clip(v + step * dv_ / length, 0, 1)
        _, du, dv = self.derivatives(patch, uu, vv)
        return np.cross(du, dv)

    def _check_params(self, patch, u, v):
        patch = np.asarray(patch).ravel()
        u = np.asarray(u, dtype=np.float64).ravel()
        v = np.asarray(v, dtype=np.float64).ravel()
        if not (len(patch) == len(u) == len(v)):
            raise ValueError(f"patch, u, v lengths differ: {len(patch)}, {len(u)}, {len(v)}")
        if patch.size and not np.issubdtype(patch.dtype, np.integer):
            raise ValueError(f"patch indices must be integers, got dtype {patch.dtype}")
        patch = patch.astype(np.int64)
        bad = np.flatnonzero((patch < 0) | (patch >= self.n_patches))
        if len(bad):
            raise ValueError(f"patch[{bad[0]}]={patch[bad[0]]} outside 0..{self.n_patches - 1}")
        for name, t in (("u", u), ("v", v)):
            bad = np.flatnonzero(~((t >= 0) & (t <= 1)))
            if len(bad):
                raise ValueError(f"{name}[{bad[0]}]={t[bad[0]]} outside [0, 1]")
        return patch, u, v

    # -- projection -----------------------------------------------------------------------------
    @cached_property
    def _projection_seeds(self):
        # Cell centres of a 6 x 6 grid: interior to their patch, so the nearest seeds are distinct
        # positions from several patches even where many sub-patches meet at one point.
        t = (np.arange(6) + 0.5) / 6
        vv, uu = np.meshgrid(t, t, indexing="ij")
        P = self.n_patches
        patch = np.repeat(np.arange(P), uu.size)
        u, v = np.tile(uu.ravel(), P), np.tile(vv.ravel(), P)
        return cKDTree(self.derivatives(patch, u, v)[0]), patch, u, v

    def project(
        self, points: np.ndarray, *, candidates: int = 8, iterations: int = 30
    ) -> Projection:
        """Closest surface points to (S, 3) query points.

        Seeds from a KD-tree over points inside every sub-patch, then projected Gauss-Newton on
        (u, v) within the seed's sub-patch (clamped to [0, 1]^2), keeping the best of the
        ``candidates`` nearest seeds, so points near sub-patch borders find the right patch.
        Accuracy: converges to round-off for points on the surface; off the surface the
        iteration is linear with a rate set by distance times curvature.
        """
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must have shape (S, 3), got {points.shape}")
        if not np.isfinite(points).all():
            raise ValueError("points contain NaN or inf")
        tree, seed_patch, seed_u, seed_v = self._projection_seeds
        k = min(candidates, len(seed_patch))
        _, nearest = tree.query(points, k=k)
        nearest = nearest.reshape(len(points), k)
        S = len(points)
        best_d = np.full(S, np.inf)
        best = (np.zeros(S, dtype=np.int64), np.zeros(S), np.zeros(S))
        for c in range(k):
            idx = nearest[:, c]
            patch = seed_patch[idx]
            u, v = self._gauss_newton(points, patch, seed_u[idx], seed_v[idx], iterations)
            d = np.linalg.norm(self.derivatives(patch, u, v)[0] - points, axis=1)
            better = d < best_d
            best_d[better] = d[better]
            for arr, new in zip(best, (patch, u, v), strict=True):
                arr[better] = new[better]
        patch, u, v = best
        pts, normals = self.evaluate(patch, u, v)
        return Projection(patch, u, v, pts, normals, np.linalg.norm(pts - points, axis=1))

    def _gauss_newton(self, targets, patch, u, v, iterations):
        """Projected Gauss-Newton on |S(u, v) - target|^2; iterates only unconverged points."""
        u, v = u.copy(), v.copy()
        active = np.arange(len(u))
        for _ in range(iterations):
            if not len(active):
                break
            p, du, dv = self.derivatives(patch[active], u[active], v[active])
            r = targets[active] - p
            a = np.einsum("sd,sd->s", du, du)
            b = np.einsum("sd,sd->s", du, dv)
            c = np.einsum("sd,sd->s", dv, dv)
            gu = np.einsum("sd,sd->s", du, r)
            gv = np.einsum("sd,sd->s", dv, r)
            det = a * c - b * b
            scale = np.maximum(a + c, 1e-300)
            ok = det > 1e-14 * scale * scale
            safe = np.where(ok, det, 1.0)
            step_u = np.where(ok, (c * gu - b * gv) / safe, gu / scale)
            step_v = np.where(ok, (a * gv - b * gu) / safe, gv / scale)
            new_u = np.clip(u[active] + step_u, 0.0, 1.0)
            new_v = np.clip(v[active] + step_v, 0.0, 1.0)
            moved = np.abs(new_u - u[active]) + np.abs(new_v - v[active])
            u[active], v[active] = new_u, new_v
            active = active[moved > 1e-13]
        return u, v


#: Frames whose derivatives sum to less than this fraction of the lattice diagonal are
#: degenerate whatever their direction: where both derivatives vanish exactly (a weight-0
#: corner collapses a V-face to a point) round-off would otherwise pick the normal.
_FRAME_FLOOR = 1e-9
_FLOAT64 = np.dtype(np.float64)


_INNER_CHUNK_SAMPLES = 16384
# Slots of the corners b00, b30, b33, b03 (gregory.slot order).
_CORNER_SLOTS = np.array(
    [gregory.slot(0, 0), gregory.slot(3, 0), gregory.slot(3, 3), gregory.slot(0, 3)]
)


def _nondegenerate(normals: np.ndarray, a: np.ndarray, b: np.ndarray, floor: float) -> np.ndarray:
    """normals = a x b is usable: not small against (|a| + |b|)^2, and |a| + |b| > floor.

    Relative to the sum, not the product, so that a vanishing cross-boundary derivative (the
    ghost-ring boundary, collapsed V-faces) counts as degenerate even when round-off leaves it
    a direction.
    """
    scale = np.sqrt(np.einsum("sd,sd->s", a, a)) + np.sqrt(np.einsum("sd,sd->s", b, b))
    length2 = np.einsum("sd,sd->s", normals, normals)
    return (length2 > 1e-16 * scale**4) & (length2 > 0) & (scale > floor)


def _unit(vectors: np.ndarray, fallback=None) -> np.ndarray:
    """Normalise rows; rows of zero length take ``fallback()``'s rows (computed only if needed)."""
    length = np.sqrt(np.einsum("sd,sd->s", vectors, vectors))[:, None]
    if fallback is not None:
        weak = length[:, 0] <= 1e-300
        if weak.any():
            vectors = vectors.copy()
            vectors[weak] = fallback()[weak]
            length = np.linalg.norm(vectors, axis=1, keepdims=True)
    return vectors / np.where(length > 0, length, 1.0)


def _area_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals of a triangle mesh (the last-resort normal)."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    fn = np.cross(b - a, c - a)
    out = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(out, faces[:, k], fn)
    return out
