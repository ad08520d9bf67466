"""Inverse rounding (docs/rounding.md §4.1): lattice vertices from wanted surface points P0."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from lattice_core.mesh import LatticeMesh
from lattice_core.surface import round_mesh


@dataclass(frozen=True)
class InverseRounding:
    """Result of :func:`inverse_round`.

    Attributes:
        mesh: the lattice mesh whose vertex points P0 reproduce the targets.
        residual: max |R X - P*| over vertices, in model units.
        method: "lu" (exact solve) or "least-squares" (regularised fallback).
    """

    mesh: LatticeMesh
    residual: float
    method: str


def diagonal_dominance_margin(R: sp.spmatrix) -> float:
    """min over rows of |R_vv| - sum_{u != v} |R_vu| (> 0: strictly diagonally dominant)."""
    R = sp.csr_matrix(R)
    diag = np.abs(R.diagonal())
    off = np.asarray(abs(R).sum(axis=1)).ravel() - diag
    return float(np.min(diag - off))


def inverse_round(mesh: LatticeMesh, targets: np.ndarray) -> InverseRounding:
    """Find lattice positions X with R X = targets, keeping the mesh's topology and weights.

    Args:
        mesh: supplies topology and rounding weights (its positions are not used).
        targets: (V, 3) wanted surface points of the lattice vertices (model units).

    Returns an :class:`InverseRounding` with the new mesh and the residual. R is solved by sparse
    LU; if the LU fails or leaves a residual above 1e-9 of the targets' extent (possible when many
    faces have 5 or more sides), a Tikhonov-regularised least-squares solve is used instead.
    """
    targets = np.asarray(targets, dtype=np.float64)
    if targets.shape != mesh.vertices.shape:
        raise ValueError(f"targets must have shape {mesh.vertices.shape}, got {targets.shape}")
    if not np.isfinite(targets).all():
        bad = np.flatnonzero(~np.isfinite(targets).all(axis=1))[0]
        raise ValueError(f"targets[{bad}]={targets[bad].tolist()} is not finite")
    R = round_mesh(mesh).vertex_point_matrix.tocsc()
    extent = max(float(np.ptp(targets, axis=0).max()), 1e-300)
    method = "lu"
    try:
        X = spla.splu(R).solve(targets)
        residual = float(np.abs(R @ X - targets).max())
        ok = np.isfinite(residual) and residual <= 1e-9 * extent
    except RuntimeError:
        ok = False
    if not ok:
        method = "least-squares"
        lam = 1e-8
        A = (R.T @ R + lam * sp.identity(R.shape[0])).tocsc()
        X = spla.splu(A).solve(R.T @ targets + lam * targets)
        residual = float(np.abs(R @ X - targets).max())
    return InverseRounding(mesh.with_vertices(X), residual, method)
