"""Least-squares fitting of lattice vertices: to wanted surface samples (design note 3.2) and to
a dense triangle mesh (design note 3.3).

Factorising is separate from solving: :func:`prepare_fit` builds and factorises the normal
equations of ``||A X - D||^2 + lam ||L X||^2`` once for fixed sample parameters, and
:meth:`PreparedFit.solve` then costs one back-substitution per set of targets (x, y, z share it).

:func:`fit_to_dense` is the iterated closest-point fit of the converter: the correspondences move
every iteration, so each one builds and solves a new point-to-plane system.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from lattice_core.distance import ClosestPointQuery, check_triangles, sample_surface
from lattice_core.mesh import LatticeMesh
from lattice_core.surface import LatticeSurface, round_mesh
from lattice_core.topology import LatticeMeshError

ProgressFn = Callable[[str, float], None]

#: Tessellation number of the surface samples the dense fit pairs with the data.
FIT_TESSELLATION = 3
#: Area samples of the dense mesh the fit pulls the surface toward.
DENSE_FIT_SAMPLES = 20_000
# Correspondences are re-weighted by 1 + EMPHASIS (d / rms)^2 every iteration: a mild push
# toward the worst points (ridges and process tips), which cut the Hausdorff distance by 20-35 %
# at equal RMS on the mandible, vertebra and calcaneus (F = 400).
EMPHASIS = 0.25


def umbrella_laplacian(mesh: LatticeMesh) -> sp.csr_matrix:
    """(V, V) uniform Laplacian L = I - D^-1 A over lattice edges (the fairness operator)."""
    e = mesh.edges
    n = mesh.n_vertices
    A = sp.csr_matrix(
        (np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), (n, n)
    )
    degree = np.asarray(A.sum(axis=1)).ravel()
    return (sp.identity(n) - sp.diags(1.0 / degree) @ A).tocsr()


@dataclass(frozen=True, eq=False)
class PreparedFit:
    """A factorised fit; :meth:`solve` maps targets (S, 3) to lattice positions (V, 3)."""

    mesh: LatticeMesh
    rows: sp.csr_matrix
    regulariser: sp.csr_matrix
    lam: float
    _factor: object

    def solve(self, targets: np.ndarray, *, prior: np.ndarray | None = None) -> LatticeMesh:
        """Fit to targets (S, 3); the regulariser pulls L X toward L @ prior (default current)."""
        targets = np.asarray(targets, dtype=np.float64)
        if targets.shape != (self.rows.shape[0], 3):
            raise ValueError(
                f"targets must have shape ({self.rows.shape[0]}, 3), got {targets.shape}"
            )
        if not np.isfinite(targets).all():
            raise ValueError("targets contain NaN or inf")
        prior = self.mesh.vertices if prior is None else prior
        L = self.regulariser
        rhs = self.rows.T @ targets + self.lam * (L.T @ (L @ prior))
        return self.mesh.with_vertices(self._factor.solve(rhs))

    def residual(self, mesh: LatticeMesh, targets: np.ndarray) -> float:
        """RMS distance between the fitted samples and the targets."""
        return float(np.sqrt(np.mean(np.sum((self.rows @ mesh.vertices - targets) ** 2, axis=1))))


def prepare_fit(
    surface: LatticeSurface,
    patch: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    *,
    lam: float = 1e-4,
    regulariser: sp.spmatrix | None = None,
) -> PreparedFit:
    """Factorise the fit of ``surface``'s lattice to samples at fixed (patch, u, v).

    Args:
        surface: the rounded lattice (topology and weights are kept, positions are the prior).
        patch, u, v: (S,) sample parameters; each gives a sparse row of the Gregory basis.
        lam: regulariser weight relative to ||A^T A|| (trace-normalised); 0 disables it.
        regulariser: fairness operator (V, V); default the umbrella Laplacian.

    Raises ValueError if the system is singular (too few samples for the vertices and lam = 0),
    naming the rank deficit.
    """
    rows = surface.sample_matrix(patch, u, v)
    L = umbrella_laplacian(surface.mesh) if regulariser is None else sp.csr_matrix(regulariser)
    AtA = (rows.T @ rows).tocsc()
    scale = AtA.diagonal().mean()
    weight = lam * scale
    system = (AtA + weight * (L.T @ L)).tocsc()
    try:
        factor = spla.splu(system)
    except RuntimeError as exc:
        raise ValueError(
            f"fit is singular: {rows.shape[0]} samples for {surface.mesh.n_vertices} vertices "
            f"with lam={lam}; add samples or regularisation"
        ) from exc
    return PreparedFit(surface.mesh, rows, L, weight, factor)


def fit_samples(
    mesh: LatticeMesh, patch, u, v, targets: np.ndarray, *, lam: float = 1e-4
) -> LatticeMesh:
    """One-shot least-squares fit: lattice whose surface at (patch, u, v) best matches targets."""
    return prepare_fit(round_mesh(mesh), patch, u, v, lam=lam).solve(targets)


# -- fitting to a dense mesh --------------------------------------------------------------------


@dataclass(frozen=True)
class DenseTarget:
    """The dense mesh prepared for fitting: locator, face normals, and fixed area samples."""

    vertices: np.ndarray
    faces: np.ndarray
    face_normals: np.ndarray
    query: ClosestPointQuery
    samples: np.ndarray
    sample_normals: np.ndarray
    diagonal: float

    @classmethod
    def build(cls, vertices, faces, *, n_samples: int = DENSE_FIT_SAMPLES, seed: int = 0):
        v, f = check_triangles(vertices, faces, "dense mesh")
        tri = v[f]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        fn /= np.maximum(np.linalg.norm(fn, axis=1), 1e-300)[:, None]
        pts, tri_id, _ = sample_surface(v, f, n_samples, seed)
        return cls(
            vertices=v,
            faces=f,
            face_normals=fn,
            query=ClosestPointQuery(v, f),
            samples=pts,
            sample_normals=fn[tri_id],
            diagonal=float(np.linalg.norm(v.max(axis=0) - v.min(axis=0))),
        )


def fit_to_dense(
    mesh: LatticeMesh,
    dense: DenseTarget,
    *,
    iterations: int = 8,
    n: int = FIT_TESSELLATION,
    point_weight: float = 0.01,
    lam: float = 1e-5,
    progress: ProgressFn | None = None,
) -> tuple[LatticeMesh, float]:
    """Fit the lattice vertices so that the rounded surface hugs the dense mesh.

    Each iteration tessellates at ``n`` (T_n, fixed rows), pairs tessellation vertices with
    their closest dense points and dense samples with their closest tessellation points (rows
    interpolated barycentrically), and solves point-to-plane least squares plus
    ``point_weight`` x point-to-point, each direction normalised by its sample count, plus
    ``lam`` x ||L X||^2 (umbrella Laplacian, relative to the data term, halving per iteration).

    Returns:
        The fitted mesh and the RMS of the last correspondences (relative to the diagonal), an
        estimate of the symmetric distance.
    """
    surface = round_mesh(mesh)
    T = surface.tessellation_matrix(n).tocsr()
    tess_faces = surface.plan(n).faces
    L = umbrella_laplacian(mesh)
    LtL = (L.T @ L).tocsr()
    X = np.array(mesh.vertices)
    fitted = mesh
    estimate = math.inf
    for it in range(iterations):
        S = T @ X
        # Surface -> dense.
        target_a, tri_a, dist_a = dense.query(S)
        normal_a = dense.face_normals[tri_a]
        # Dense -> surface: closest tessellation point, its row interpolated barycentrically.
        tq = ClosestPointQuery(S, tess_faces)
        foot, tri_b, dist_b = tq(dense.samples)
        corners = tess_faces[tri_b]
        bary = _barycentric(foot, S[corners])
        B = sp.csr_matrix(
            (bary.ravel(), (np.repeat(np.arange(len(foot)), 3), corners.ravel())),
            shape=(len(foot), len(S)),
        )
        rows = sp.vstack([T, B @ T]).tocsr()
        targets = np.vstack([target_a, dense.samples])
        normals = np.vstack([normal_a, dense.sample_normals])
        dist = np.r_[dist_a, dist_b]
        rms = np.sqrt(np.mean(dist**2))
        emphasis = 1.0 + EMPHASIS * (dist / max(rms, 1e-300)) ** 2
        weights = np.r_[np.full(len(S), 0.5 / len(S)), np.full(len(foot), 0.5 / len(foot))]
        weights = weights * emphasis
        estimate = float(
            np.sqrt(0.5 * np.mean(dist_a**2) + 0.5 * np.mean(dist_b**2)) / dense.diagonal
        )
        X = _solve_point_to_plane(
            rows, targets, normals, weights, LtL, point_weight, lam * 0.5**it, X
        )
        if progress:
            progress("fit", (it + 1) / iterations)
        try:
            fitted = mesh.with_vertices(X)
        except LatticeMeshError:
            # A control face came out exactly flat (symmetric planar regions with creases):
            # the surface would be fine, but a LatticeMesh cannot hold it; keep the last one.
            break
    return fitted, estimate


def _barycentric(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(n, 3) barycentric coordinates of points p (n, 3) in triangles tri (n, 3, 3), clamped."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    safe = np.where(np.abs(den) > 0, den, 1.0)
    v = np.where(np.abs(den) > 0, (d11 * d20 - d01 * d21) / safe, 1 / 3)
    w = np.where(np.abs(den) > 0, (d00 * d21 - d01 * d20) / safe, 1 / 3)
    out = np.clip(np.stack([1 - v - w, v, w], axis=1), 0.0, 1.0)
    return out / out.sum(axis=1, keepdims=True)


def _solve_point_to_plane(rows, targets, normals, weights, LtL, mu, lam, X0):
    """argmin sum w ((a X - d).n)^2 + mu sum w |a X - d|^2 + lam' ||L X||^2 (3V unknowns)."""
    V = rows.shape[1]
    blocks = [[None] * 3 for _ in range(3)]
    AtWA = (rows.T @ sp.diags(weights) @ rows).tocsr()
    scale = AtWA.diagonal().mean()
    reg = lam * scale * LtL + mu * AtWA
    nd = np.einsum("ij,ij->i", normals, targets)
    rhs = []
    for i in range(3):
        for j in range(i, 3):
            block = (rows.T @ sp.diags(weights * normals[:, i] * normals[:, j]) @ rows).tocsr()
            if i == j:
                block = block + reg
            blocks[i][j] = block
            if i != j:
                blocks[j][i] = block.T
        rhs.append(
            rows.T @ (weights * normals[:, i] * nd) + mu * (rows.T @ (weights * targets[:, i]))
        )
    system = sp.bmat(blocks, format="csc")
    b = np.concatenate(rhs)
    try:
        x = spla.splu(system).solve(b)
    except RuntimeError as exc:
        raise LatticeMeshError(f"fit system is singular ({V} lattice vertices): {exc}") from exc
    X = np.stack([x[:V], x[V : 2 * V], x[2 * V :]], axis=1)
    return X if np.isfinite(X).all() else X0
