"""Dense surfaces from volumes: marching cubes, Taubin smoothing, mesh checks.

Surfaces are ``(vertices, faces)`` pairs: (V, 3) float64 world mm and (F, 3) int64 triangles
wound counter-clockwise seen from outside (outward normals, positive enclosed volume).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

from lattice_core.volume.data import Progress, Volume, VolumeError, report
from lattice_core.volume.segment import Segmentation, isosurface_field, marching_level

#: Taubin's pass-band pair: lambda > 0 smooths, mu < -lambda re-inflates, so the mean shape keeps
#: its size (Taubin 1995, "A signal processing approach to fair surface design").
TAUBIN_LAMBDA, TAUBIN_MU = 0.5, -0.53


def marching_cubes_surface(
    volume: Volume,
    segmentation: Segmentation,
    *,
    step: int = 1,
    progress: Progress | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Closed iso-surface of the segmented structure (Lewiner marching cubes, scikit-image).

    Returns ``(vertices, faces)`` in world mm, outward-wound; closed even when the structure
    touches the volume border (see :func:`isosurface_field`).

    Args:
        volume: the segmented volume.
        segmentation: from :func:`segment`; its ``level`` is the iso value.
        step: marching-cubes step in voxels (1 = full resolution; 2 is ~4x fewer triangles).
        progress: optional ``progress(stage, fraction)``.
    """
    from skimage.measure import marching_cubes

    if int(step) != step or step < 1:
        raise VolumeError(f"step={step} must be a positive integer")
    report(progress, "marching cubes", 0.0)
    field, affine = isosurface_field(volume, segmentation)
    level = marching_level(segmentation.level)
    verts, faces, _, _ = marching_cubes(field, level=level, step_size=int(step))
    del field
    report(progress, "marching cubes", 0.9)
    vertices = verts.astype(np.float64) @ affine[:3, :3].T + affine[:3, 3]
    faces = faces.astype(np.int64)
    vertices, faces = _drop_unused(vertices, faces)
    # skimage winds faces for data increasing inwards in index space; a mirrored affine (or the
    # library's convention) can turn that inside out, so orient by the enclosed volume instead.
    if signed_volume(vertices, faces) < 0:
        faces = faces[:, ::-1].copy()
    report(progress, "marching cubes", 1.0)
    return vertices, faces


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Volume (mm^3) enclosed by a closed triangle mesh; positive when wound outward."""
    a, b, c = (vertices[faces[:, n]] for n in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def taubin_smooth(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    iterations: int = 10,
    lam: float = TAUBIN_LAMBDA,
    mu: float = TAUBIN_MU,
    fixed: np.ndarray | None = None,
) -> np.ndarray:
    """Taubin lambda/mu smoothing with the uniform (umbrella) Laplacian; returns new vertices.

    Args:
        vertices: (V, 3) float64.
        faces: (F, 3) int triangles.
        iterations: lambda/mu pairs, >= 0 (0 returns a copy). 10 removes marching-cubes
            terracing while moving a sphere's radius by well under 1 %.
        lam, mu: step sizes, ``0 < lam < -mu``; the defaults pass frequencies below ~0.1.
        fixed: optional (V,) bool of vertices that must not move (e.g. a border).
    """
    if int(iterations) != iterations or iterations < 0:
        raise VolumeError(f"iterations={iterations} must be a non-negative integer")
    if not (0 < lam < -mu):
        raise VolumeError(f"need 0 < lam < -mu, got lam={lam}, mu={mu}")
    vertices = np.array(vertices, dtype=np.float64)
    n = len(vertices)
    if iterations == 0 or n == 0:
        return vertices
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    adjacency = sp.coo_matrix(
        (
            np.ones(2 * len(edges)),
            (np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]]),
        ),
        shape=(n, n),
    ).tocsr()
    adjacency.data[:] = 1.0  # each neighbour once, however many faces share the edge
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    movable = degree > 0
    if fixed is not None:
        movable &= ~np.asarray(fixed, dtype=bool)
    # Umbrella Laplacian L v = mean(neighbours) - v, zero on rows that must not move.
    laplacian = sp.diags(np.where(movable, 1.0 / np.maximum(degree, 1), 0.0)) @ adjacency
    laplacian = (laplacian - sp.diags(movable.astype(np.float64))).tocsr()
    for _ in range(int(iterations)):
        vertices = vertices + lam * (laplacian @ vertices)
        vertices = vertices + mu * (laplacian @ vertices)
    return vertices


def check_closed(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Facts about a triangle mesh: counts, boundary and non-manifold edges, components, Euler.

    Returns ``{"vertices", "faces", "boundary_edges", "nonmanifold_edges", "components",
    "euler", "closed"}``; ``closed`` means every edge has exactly two faces and the directed
    edges pair up (consistently oriented).
    """
    faces = np.asarray(faces, dtype=np.int64)
    n = len(vertices)
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    # Edges as single int64 keys: 1-D unique is far faster than unique over rows.
    lo, hi = directed.min(axis=1), directed.max(axis=1)
    _, counts = np.unique(lo * n + hi, return_counts=True)
    unique_directed = len(np.unique(directed[:, 0] * n + directed[:, 1]))
    graph = sp.coo_matrix((np.ones(len(directed)), (directed[:, 0], directed[:, 1])), shape=(n, n))
    used = np.zeros(n, dtype=bool)
    used[faces.ravel()] = True
    _, labels = csgraph.connected_components(graph, directed=False)
    components = len(np.unique(labels[used]))
    closed = bool((counts == 2).all() and unique_directed == len(directed))
    return {
        "vertices": int(used.sum()),
        "faces": len(faces),
        "boundary_edges": int((counts == 1).sum()),
        "nonmanifold_edges": int((counts > 2).sum()),
        "components": components,
        "euler": int(used.sum() - len(counts) + len(faces)),
        "closed": closed,
    }


def _drop_unused(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    if used.all():
        return vertices, faces
    remap = np.cumsum(used) - 1
    return vertices[used], remap[faces]
