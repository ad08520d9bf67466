"""Least-squares fitting of lattice vertices to wanted surface samples (design note 3.2).

Factorising is separate from solving: :func:`prepare_fit` builds and factorises the normal
equations of ``||A X - D||^2 + lam ||L X||^2`` once for fixed sample parameters, and
:meth:`PreparedFit.solve` then costs one back-substitution per set of targets (x, y, z share it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from lattice_core.mesh import LatticeMesh
from lattice_core.surface import LatticeSurface, round_mesh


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
