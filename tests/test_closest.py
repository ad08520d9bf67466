"""Exact closest points on triangle meshes against brute force over every triangle."""

import numpy as np
import pytest
import trimesh

from lattice_core import LatticeMeshError
from lattice_core.distance import ClosestPointQuery


def _segment_distance(p, s, e):
    t = np.clip(
        np.einsum("ij,ij->i", p - s, e) / np.maximum(np.einsum("ij,ij->i", e, e), 1e-300), 0, 1
    )
    return np.linalg.norm(s + t[:, None] * e - p, axis=1)


def _brute_force(points, vertices, faces):
    """Distance of every point to every triangle by a different construction: the plane foot
    when its barycentrics (by least squares) lie in [0, 1], else the three edges."""
    best = np.full(len(points), np.inf)
    for a, b, c in vertices[faces]:
        edges = np.stack([b - a, c - a], axis=1)  # (3, 2)
        coef, *_ = np.linalg.lstsq(edges, (points - a).T, rcond=None)
        u, w = coef
        foot = a + np.outer(u, b - a) + np.outer(w, c - a)
        area = np.linalg.norm(np.cross(b - a, c - a))
        inside = (u >= 0) & (w >= 0) & (u + w <= 1) & (area > 1e-9)
        d = np.where(inside, np.linalg.norm(foot - points, axis=1), np.inf)
        for s, e in ((a, b - a), (a, c - a), (b, c - b)):
            d = np.minimum(
                d,
                _segment_distance(
                    points, np.broadcast_to(s, points.shape), np.broadcast_to(e, points.shape)
                ),
            )
        best = np.minimum(best, d)
    return best


def _random_mesh(rng, n_faces=300):
    """Triangles of very different sizes, some slivers and exact degenerates, overlapping."""
    centres = rng.uniform(-1, 1, size=(n_faces, 1, 3))
    scale = np.exp(rng.uniform(np.log(0.01), np.log(1.0), size=(n_faces, 1, 1)))
    corners = centres + scale * rng.normal(size=(n_faces, 3, 3))
    corners[:10, 2] = corners[:10, 0] + 0.5 * (corners[:10, 1] - corners[:10, 0])  # collinear
    corners[10:15, 1] = corners[10:15, 0]  # two corners equal
    corners[15:20, 2] = corners[15:20, 1] + 1e-9 * rng.normal(size=(5, 3))  # slivers
    return corners.reshape(-1, 3), np.arange(3 * n_faces).reshape(-1, 3)


@pytest.mark.slow
def test_random_triangle_soup_matches_brute_force():
    rng = np.random.default_rng(7)
    vertices, faces = _random_mesh(rng)
    near = vertices[rng.integers(len(vertices), size=2000)] + 0.01 * rng.normal(size=(2000, 3))
    far = rng.uniform(-6, 6, size=(2000, 3))
    points = np.concatenate([near, far, vertices[:50]])
    feet, tri, dist = ClosestPointQuery(vertices, faces)(points)
    expected = _brute_force(points, vertices, faces)
    assert np.allclose(dist, expected, rtol=1e-9, atol=1e-12)
    # Each foot lies on the triangle it names, at the distance reported.
    assert np.allclose(np.linalg.norm(feet - points, axis=1), dist, atol=1e-12)
    for i in range(0, len(points), 97):
        assert _brute_force(feet[i : i + 1], vertices, faces[tri[i]][None])[0] < 1e-9
    assert np.all(dist[-50:] < 1e-12)  # the mesh's own vertices are on it


@pytest.mark.slow
def test_sphere_points_inside_outside_and_at_the_centre():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    rng = np.random.default_rng(3)
    directions = rng.normal(size=(3000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    radii = rng.uniform(0.0, 3.0, size=(3000, 1))
    points = np.concatenate([directions * radii, [[0.0, 0.0, 0.0]]])
    _, _, dist = ClosestPointQuery(sphere.vertices, sphere.faces)(points)
    expected = _brute_force(points, np.asarray(sphere.vertices), np.asarray(sphere.faces))
    assert np.allclose(dist, expected, rtol=1e-9, atol=1e-12)
    # Chordal error of a level-4 icosphere is below 2e-3 of the radius.
    assert np.allclose(dist, np.abs(np.linalg.norm(points, axis=1) - 1.0), atol=2e-3)


def test_a_single_triangle_and_the_regions_around_it():
    vertices = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    faces = np.array([[0, 1, 2]])
    points = np.array(
        [
            [0.2, 0.2, 1.0],  # above the inside
            [-1.0, -1.0, 0.0],  # beyond corner a
            [2.0, -0.5, 0.0],  # beyond corner b
            [0.5, -1.0, 3.0],  # beyond edge ab
            [1.0, 1.0, 0.0],  # beyond edge bc
        ]
    )
    feet, tri, dist = ClosestPointQuery(vertices, faces)(points)
    assert np.allclose(feet, [[0.2, 0.2, 0], [0, 0, 0], [1, 0, 0], [0.5, 0, 0], [0.5, 0.5, 0]])
    assert np.allclose(dist, [1.0, np.sqrt(2), np.sqrt(1.25), np.sqrt(10), np.sqrt(0.5)])
    assert (tri == 0).all()


def test_no_points_and_bad_points():
    q = ClosestPointQuery(np.eye(3), np.array([[0, 1, 2]]))
    feet, tri, dist = q(np.zeros((0, 3)))
    assert feet.shape == (0, 3) and tri.shape == (0,) and dist.shape == (0,)
    with pytest.raises(LatticeMeshError, match="finite"):
        q(np.array([[0.0, np.nan, 0.0]]))
