"""METRO-style distance: analytic cases and bad input."""

import numpy as np
import pytest
import trimesh

from lattice_core import LatticeMeshError
from lattice_core.distance import (
    ClosestPointQuery,
    sample_surface,
    surface_distance,
    triangle_areas,
)


def _grid(n: int = 20, z=lambda x, y: 0.0 * x):
    """Unit square in xy split into 2 n^2 triangles, lifted by z(x, y)."""
    t = np.linspace(0.0, 1.0, n + 1)
    x, y = np.meshgrid(t, t, indexing="ij")
    vertices = np.stack([x.ravel(), y.ravel(), z(x, y).ravel()], axis=1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    )
    return vertices, faces


def test_samples_are_uniform_by_area_and_on_the_surface():
    v, f = _grid(4)
    # Stretch half the square so area (not triangle count) must drive the sampling.
    v = v.copy()
    v[:, 0] = np.where(v[:, 0] > 0.5, 0.5 + 3.0 * (v[:, 0] - 0.5), v[:, 0])
    points, tri, bary = sample_surface(v, f, 40_000, seed=3)
    assert np.allclose(points[:, 2], 0.0)
    assert np.allclose(bary.sum(axis=1), 1.0) and (bary >= 0).all()
    assert np.allclose(points, np.einsum("nk,nkd->nd", bary, v[f[tri]]))
    # Right part is 3x wider: 3/4 of the samples land there.
    assert abs(np.mean(points[:, 0] > 0.5) - 0.75) < 0.01
    again = sample_surface(v, f, 40_000, seed=3)[0]
    assert np.array_equal(points, again)
    assert np.isclose(triangle_areas(v, f).sum(), 2.0)


def test_parallel_planes_are_exactly_their_offset_apart():
    a = _grid(10)
    b = _grid(7, lambda x, y: 0.25 + 0.0 * x)
    d = surface_distance(*a, *b, n_samples=5000)
    for value in (d.rms, d.mean, d.hausdorff, d.forward.max, d.backward.rms):
        assert value == pytest.approx(0.25, abs=1e-12)
    assert d.diagonal == pytest.approx(np.sqrt(2.0))
    assert d.rel_rms == pytest.approx(0.25 / np.sqrt(2.0))


def test_tilted_plane_matches_the_analytic_one_sided_distances():
    slope = 0.1
    tilted = _grid(10, lambda x, y: slope * x)
    flat = _grid(10)
    d = surface_distance(*tilted, *flat, n_samples=60_000, seed=1)
    # Tilted -> flat: distance = slope * x; x is uniform on [0, 1] on the tilted surface too.
    assert d.forward.mean == pytest.approx(slope / 2, rel=0.01)
    assert d.forward.rms == pytest.approx(slope / np.sqrt(3), rel=0.01)
    assert d.forward.max == pytest.approx(slope, abs=1e-12)  # the vertex row at x = 1
    # Flat -> tilted: slope x / sqrt(1 + slope^2) except a sliver near x = 1 where the foot point
    # would leave the square; the bound below holds everywhere.
    assert d.backward.mean == pytest.approx(slope / 2 / np.sqrt(1 + slope**2), rel=0.01)
    assert d.backward.max <= slope + 1e-12
    assert d.hausdorff == pytest.approx(slope, abs=1e-12)


def test_sphere_versus_offset_sphere():
    inner = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    outer = trimesh.creation.icosphere(subdivisions=5, radius=1.1)
    d = surface_distance(outer.vertices, outer.faces, inner.vertices, inner.faces, n_samples=8000)
    # Chordal error of a level-5 icosphere is < 4e-4 of the radius.
    assert d.rms == pytest.approx(0.1, abs=1e-3)
    assert d.mean == pytest.approx(0.1, abs=1e-3)
    assert d.hausdorff == pytest.approx(0.1, abs=1e-3)
    assert d.rel_rms == pytest.approx(d.rms / d.diagonal)
    assert d.diagonal == pytest.approx(2 * np.sqrt(3), rel=1e-3)


def test_closest_point_query_returns_feet_and_triangles():
    v, f = _grid(4)
    q = ClosestPointQuery(v, f)
    points = np.array([[0.3, 0.6, 2.0], [-1.0, 0.5, 0.0]])
    closest, tri, dist = q(points)
    assert np.allclose(closest, [[0.3, 0.6, 0.0], [0.0, 0.5, 0.0]])
    assert np.allclose(dist, [2.0, 1.0])
    assert ((tri >= 0) & (tri < len(f))).all()


@pytest.mark.parametrize(
    ("vertices", "faces", "message"),
    [
        (np.zeros((0, 3)), np.zeros((0, 3), dtype=int), "empty"),
        (np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), np.array([[0, 1, 2]]), "vertex 2"),
        (np.eye(3), np.array([[0, 1, 3]]), "face 0"),
        (np.eye(3), np.array([[0.0, 1.0, 2.0]]), "integers"),
        (np.eye(3)[:, :2], np.array([[0, 1, 2]]), "shape"),
        (np.zeros((3, 3)), np.array([[0, 1, 2]]), "zero surface area"),
    ],
)
def test_bad_meshes_are_rejected_by_name(vertices, faces, message):
    good = _grid(2)
    with pytest.raises(LatticeMeshError, match=message):
        surface_distance(vertices, faces, *good, n_samples=10)
