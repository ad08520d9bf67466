"""METRO-style distances between two triangle meshes.

Cignoni, Rocchini and Scopigno, "Metro: measuring error on simplified surfaces" (1998): sample
each surface uniformly by area, find the exact closest point on the other surface for every
sample, and summarise both one-sided distance sets. Closest points are exact point-to-triangle
feet (``lattice_core.closest``).

The symmetric figures combine the two directions: RMS and mean pool both sample sets (each side
gets the same number of samples, so each direction weighs half); the Hausdorff distance is the
larger one-sided maximum, taken over the area samples *and* the mesh vertices of each side,
because the extreme deviations sit at tips and ridges where a vertex is the farthest point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lattice_core.errors import LatticeMeshError

DEFAULT_SAMPLES = 60_000


@dataclass(frozen=True)
class OneSidedDistance:
    """Distances from samples of one surface to the other (input units)."""

    rms: float
    mean: float
    max: float
    n_samples: int


@dataclass(frozen=True)
class SurfaceDistance:
    """Symmetric distance between a test surface and a reference surface.

    Attributes:
        rms, mean, hausdorff: symmetric figures in input units (see the module docstring).
        forward: test surface samples -> reference surface.
        backward: reference surface samples -> test surface.
        diagonal: bounding-box diagonal of the reference, the unit of the ``rel_*`` figures.
    """

    rms: float
    mean: float
    hausdorff: float
    forward: OneSidedDistance
    backward: OneSidedDistance
    diagonal: float

    @property
    def rel_rms(self) -> float:
        return self.rms / self.diagonal

    @property
    def rel_mean(self) -> float:
        return self.mean / self.diagonal

    @property
    def rel_hausdorff(self) -> float:
        return self.hausdorff / self.diagonal

    def as_dict(self) -> dict[str, float]:
        """Plain numbers (absolute and relative to the diagonal) for reports and JSON."""
        return {
            "rms": self.rms,
            "mean": self.mean,
            "hausdorff": self.hausdorff,
            "rel_rms": self.rel_rms,
            "rel_mean": self.rel_mean,
            "rel_hausdorff": self.rel_hausdorff,
            "diagonal": self.diagonal,
            "forward_rms": self.forward.rms,
            "forward_max": self.forward.max,
            "backward_rms": self.backward.rms,
            "backward_max": self.backward.max,
        }


def check_triangles(vertices: np.ndarray, faces: np.ndarray, name: str = "mesh"):
    """Validate and return (vertices float64 (V,3), faces int64 (F,3)); LatticeMeshError if bad."""
    try:
        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces)
    except (TypeError, ValueError) as exc:
        raise LatticeMeshError(f"{name}: vertices/faces are not numeric arrays: {exc}") from exc
    if v.ndim != 2 or v.shape[1] != 3:
        raise LatticeMeshError(f"{name}: vertices must have shape (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise LatticeMeshError(f"{name}: faces must have shape (F, 3), got {f.shape}")
    if len(v) == 0 or len(f) == 0:
        raise LatticeMeshError(f"{name} is empty ({len(v)} vertices, {len(f)} faces)")
    if not np.issubdtype(f.dtype, np.integer):
        raise LatticeMeshError(f"{name}: faces must hold integers, got dtype {f.dtype}")
    bad = np.flatnonzero(~np.isfinite(v).all(axis=1))
    if len(bad):
        raise LatticeMeshError(f"{name}: vertex {bad[0]} is not finite: {v[bad[0]].tolist()}")
    out = np.flatnonzero(((f < 0) | (f >= len(v))).any(axis=1))
    if len(out):
        raise LatticeMeshError(
            f"{name}: face {out[0]} {f[out[0]].tolist()} refers to a vertex outside 0..{len(v) - 1}"
        )
    return v, f.astype(np.int64)


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) triangle areas."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Draw ``n`` points uniformly by area on a triangle mesh.

    Returns:
        points (n, 3), the triangle index of each point (n,), and barycentric weights (n, 3).

    Raises:
        LatticeMeshError if the mesh has zero total area.
    """
    v, f = check_triangles(vertices, faces)
    areas = triangle_areas(v, f)
    total = areas.sum()
    if not total > 0:
        raise LatticeMeshError("mesh has zero surface area; cannot sample it")
    rng = np.random.default_rng(seed)
    tri = np.searchsorted(np.cumsum(areas) / total, rng.random(n), side="right")
    tri = np.minimum(tri, len(f) - 1)
    # Uniform point in a triangle from two uniforms (Osada et al. 2002).
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    bary = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1)
    points = np.einsum("nk,nkd->nd", bary, v[f[tri]])
    return points, tri, bary


class ClosestPointQuery:
    """Exact closest points on a fixed triangle mesh (its search trees built once, many queries).

    Args:
        vertices, faces: the target triangle mesh.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self.vertices, self.faces = check_triangles(vertices, faces, "target mesh")
        from lattice_core.closest import TriangleClosestPoints  # compiled; numba loads on use

        self._closest = TriangleClosestPoints(self.vertices, self.faces)

    def __call__(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closest surface point of each query point.

        Returns:
            closest points (n, 3), their triangle indices (n,), distances (n,).
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(points) == 0:
            return np.zeros((0, 3)), np.zeros(0, dtype=np.int64), np.zeros(0)
        if not np.isfinite(points).all():
            raise LatticeMeshError("query points must be finite")
        return self._closest(points)


def _one_sided(samples: np.ndarray, extra: np.ndarray, target: ClosestPointQuery):
    d = target(samples)[2]
    d_extra = target(extra)[2]
    return d, OneSidedDistance(
        rms=float(np.sqrt(np.mean(d * d))),
        mean=float(d.mean()),
        max=float(max(d.max(), d_extra.max(initial=0.0))),
        n_samples=len(d),
    )


def surface_distance(
    test_vertices: np.ndarray,
    test_faces: np.ndarray,
    ref_vertices: np.ndarray,
    ref_faces: np.ndarray,
    *,
    n_samples: int = DEFAULT_SAMPLES,
    seed: int = 0,
    reference_query: ClosestPointQuery | None = None,
    include_vertices: bool = True,
) -> SurfaceDistance:
    """Symmetric METRO-style distance of a test triangle mesh from a reference triangle mesh.

    Args:
        test_vertices, test_faces: the surface under test, e.g. a tessellated Lattice surface.
        ref_vertices, ref_faces: the reference (dense input) mesh; its bounding-box diagonal is
            the unit of the relative figures.
        n_samples: area-weighted samples drawn on each side.
        seed: seed of the sampler (the two sides use seed and seed + 1).
        reference_query: a prebuilt :class:`ClosestPointQuery` on the reference, to reuse its
            locator over many calls (must be built from the same reference arrays).
        include_vertices: also measure every vertex of both meshes for the Hausdorff figure
            (not for RMS/mean). Switch off for quick estimates on very large tessellations.

    Raises:
        LatticeMeshError if either mesh is empty, has non-finite positions, bad indices or zero
        area, or if ``n_samples`` < 1.
    """
    if n_samples < 1:
        raise LatticeMeshError(f"n_samples must be >= 1, got {n_samples}")
    tv, tf = check_triangles(test_vertices, test_faces, "test mesh")
    rv, rf = check_triangles(ref_vertices, ref_faces, "reference mesh")
    ref_q = reference_query if reference_query is not None else ClosestPointQuery(rv, rf)
    test_q = ClosestPointQuery(tv, tf)
    test_samples = sample_surface(tv, tf, n_samples, seed)[0]
    ref_samples = sample_surface(rv, rf, n_samples, seed + 1)[0]
    no_points = np.zeros((0, 3))
    d_fwd, forward = _one_sided(test_samples, tv if include_vertices else no_points, ref_q)
    d_bwd, backward = _one_sided(ref_samples, rv if include_vertices else no_points, test_q)
    pooled = np.concatenate([d_fwd, d_bwd])
    diagonal = float(np.linalg.norm(rv.max(axis=0) - rv.min(axis=0)))
    if not diagonal > 0:
        raise LatticeMeshError("reference mesh has a zero bounding-box diagonal")
    return SurfaceDistance(
        rms=float(np.sqrt(np.mean(pooled * pooled))),
        mean=float(pooled.mean()),
        hausdorff=max(forward.max, backward.max),
        forward=forward,
        backward=backward,
        diagonal=diagonal,
    )
