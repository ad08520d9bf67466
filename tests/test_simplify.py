"""QEM with rounded positions: design-note test 12, manifoldness, replay, pre-reduction."""

import numpy as np
import pytest
import trimesh
from skimage.measure import marching_cubes

from lattice_core import LatticeMesh, LatticeMeshError, build_topology, round_mesh
from lattice_core.clean import clean_mesh
from lattice_core.distance import ClosestPointQuery
from lattice_core.simplify import simplify, triangle_vertex_point_matrix


def genus_two(n: int = 56, bumps: float = 0.01):
    """A bumpy genus-2 surface: two blended tori with a sine ripple (marching cubes, cleaned)."""
    g = np.linspace(-1.6, 1.6, n)
    x, y, z = np.meshgrid(g, 0.7 * g, 0.45 * g, indexing="ij")

    def torus(cx):
        return (np.sqrt((x - cx) ** 2 + y**2) - 0.55) ** 2 + z**2 - 0.22**2

    field = np.minimum(torus(-0.55), torus(0.55))
    field += bumps * np.sin(9 * x) * np.sin(9 * y) * np.sin(9 * z)
    v, f, _, _ = marching_cubes(
        field, 0.0, spacing=(g[1] - g[0], 0.7 * (g[1] - g[0]), 0.45 * (g[1] - g[0]))
    )
    cleaned = clean_mesh(v, f[:, ::-1])
    return np.asarray(cleaned.vertices), np.asarray(cleaned.faces)


def sphere(level: int = 3):
    s = trimesh.creation.icosphere(subdivisions=level)
    return np.asarray(s.vertices), np.asarray(s.faces)


def _energy(q, x):
    return x @ q[:3, :3] @ x + 2 * q[:3, 3] @ x + q[3, 3]


def test_vertex_point_matrix_matches_the_rounding_core():
    for v, f in (sphere(1), _open_grid()):
        mine = triangle_vertex_point_matrix(f, len(v))
        core = round_mesh(LatticeMesh(v, f)).vertex_point_matrix
        assert abs(mine - core).max() < 1e-14


def _open_grid(n: int = 5):
    t = np.linspace(0, 1, n)
    x, y = np.meshgrid(t, t, indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), 0.1 * np.sin(3 * x.ravel())], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    f = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    )
    return v, f


@pytest.mark.parametrize("shape", ["sphere", "open"])
def test_design_note_12_rounded_point_is_the_quadric_optimum(shape):
    v, f = sphere(2) if shape == "sphere" else _open_grid(9)
    h = simplify(v, f, 40, intermediate_faces=len(f))
    assert len(h.kept) >= 40
    for i in range(len(h.kept)):
        a, b = h.kept[i], h.removed[i]
        before = h.replay(i)
        after = h.replay(i + 1)
        # P0 of the merged vertex, computed from the control mesh after the collapse, is P*.
        r = triangle_vertex_point_matrix(after.faces, len(after.points))
        k = int(np.flatnonzero(after.source == a)[0])
        p0 = r[k] @ after.controls
        assert np.abs(p0 - h.points[i]).max() <= 1e-12 * max(1.0, np.abs(h.points[i]).max())
        assert np.allclose(h.r[i] * after.controls[k] + h.s[i], h.points[i], atol=1e-12)
        # The cost is the quadric's minimum: no worse at either endpoint or the midpoint.
        q = h.quadrics[i]
        assert h.costs[i] == pytest.approx(_energy(q, h.points[i]), abs=1e-15)
        ka = int(np.flatnonzero(before.source == a)[0])
        kb = int(np.flatnonzero(before.source == b)[0])
        xa, xb = before.controls[ka], before.controls[kb]
        for x in (xa, xb, 0.5 * (xa + xb)):
            assert h.costs[i] <= _energy(q, h.r[i] * x + h.s[i]) + 1e-15


def test_core_surface_puts_lattice_vertices_on_the_tracked_points():
    v, f = sphere(2)
    h = simplify(v, f, 60, intermediate_faces=len(f))
    m = h.mesh_at(60)
    # Only the vertices whose neighbourhood did not change since their last collapse keep
    # P0 = P*; the last collapsed vertex always qualifies.
    lattice = LatticeMesh(m.controls, m.faces)
    p0 = round_mesh(lattice).vertex_points
    k = int(np.flatnonzero(m.source == h.kept[h.steps_for(60) - 1])[0])
    assert np.allclose(p0[k], m.points[k], atol=1e-12)


def test_genus_two_stays_a_manifold_of_genus_two_down_to_tiny_meshes():
    v, f = genus_two()
    h = simplify(v, f, 24)
    assert h.min_faces <= 40
    for n in (h.min_faces, 60, 100, 200, 400, 1000):
        m = h.mesh_at(n)
        topo = build_topology(m.faces, len(m.points))
        assert topo.genus() == 2 and not topo.boundary_loops()
        assert np.all(np.bincount(m.faces.ravel()) >= 3)
    assert h.mesh_at(200).faces.shape[0] == 200


def test_points_stay_near_the_data_and_the_mesh_is_not_folded():
    v, f = sphere(4)
    h = simplify(v, f, 200)
    m = h.mesh_at(200)
    query = ClosestPointQuery(v, f)
    assert query(m.points)[2].max() < 0.03  # chord sagitta of a 200-face sphere ~ 0.02
    tri = m.points[m.faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    outward = np.einsum("ij,ij->i", normals, tri.mean(axis=1))
    assert (outward > 0).all()


def test_boundaries_are_kept_in_place():
    v, f = _open_grid(21)
    h = simplify(v, f, 60, intermediate_faces=len(f))
    m = h.mesh_at(60)
    topo = build_topology(m.faces, len(m.points))
    loops = topo.boundary_loops()
    assert len(loops) == 1
    b = m.points[loops[0]]
    on_square = np.isclose(b[:, 0], 0) | np.isclose(b[:, 0], 1)
    on_square |= np.isclose(b[:, 1], 0) | np.isclose(b[:, 1], 1)
    assert on_square.mean() > 0.9


def test_replay_matches_direct_prefixes_and_rejects_bad_steps():
    v, f = sphere(3)
    h = simplify(v, f, 100, intermediate_faces=len(f))
    assert h.replay(0).faces.shape == f.shape
    assert len(h.replay(len(h.kept)).faces) == h.min_faces
    assert len(h.mesh_at(301).faces) in (301, 302)
    with pytest.raises(LatticeMeshError, match="steps"):
        h.replay(len(h.kept) + 1)


def test_pre_reduction_path_and_bad_input():
    v, f = sphere(5)  # 20,480 faces -> fast-simplification to 2,000 first
    h = simplify(v, f, 150)
    assert h.max_faces <= 3000 and h.min_faces == 150
    build_topology(h.mesh_at(150).faces, len(h.mesh_at(150).points))
    with pytest.raises(LatticeMeshError, match="target_faces"):
        simplify(v, f, 3)
    fin = np.vstack([f, [[f[0, 1], f[0, 0], f[100, 2]]]])
    with pytest.raises(LatticeMeshError, match="non-manifold"):
        simplify(v, fin, 100)
