"""Cleaning dense meshes: seams, degenerate and duplicate faces, non-manifold parts, components."""

import numpy as np
import pytest
import trimesh

from lattice_core import LatticeMeshError, build_topology
from lattice_core.clean import clean_mesh


def _sphere():
    s = trimesh.creation.icosphere(subdivisions=2)
    return np.asarray(s.vertices), np.asarray(s.faces)


def _assert_manifold(result):
    topo = build_topology(result.faces, len(result.vertices))  # raises if not a 2-manifold
    assert topo.n_faces == result.report.output_faces
    return topo


def test_clean_input_passes_unchanged():
    v, f = _sphere()
    r = clean_mesh(v, f)
    assert np.array_equal(r.faces, f) and np.array_equal(r.vertices, v)
    assert not r.report.changed
    assert r.report.components == (len(f),) and r.report.boundary_loops == ()
    assert not r.vertices.flags.writeable


def test_seams_merge_into_one_closed_surface():
    v, f = _sphere()
    soup_v = v[f].reshape(-1, 3)  # every face has its own three vertices, like an STL file
    soup_v = soup_v + np.random.default_rng(0).normal(scale=1e-12, size=soup_v.shape)
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    r = clean_mesh(soup_v, soup_f)
    assert r.report.output_vertices == len(v)
    assert r.report.merged_vertices == len(soup_v) - len(v)
    topo = _assert_manifold(r)
    assert topo.euler_characteristic() == 2 and not topo.boundary_loops()
    # With merging switched off the exactly-equal pairs are gone but the jittered ones stay apart.
    apart = clean_mesh(soup_v, soup_f, merge_tolerance=0.0)
    assert apart.report.output_faces == len(f)
    assert apart.report.n_holes > 0


def test_degenerate_and_duplicate_faces_are_dropped():
    v, f = _sphere()
    v2 = np.vstack([v, v[0] * 0.5 + v[1] * 0.5])  # a point on edge (0, 1): collinear face
    extra = np.array([[0, 0, 1], [0, 1, len(v)], f[5], f[7][::-1]])
    r = clean_mesh(v2, np.vstack([f, extra]))
    assert r.report.degenerate_faces == 2
    assert r.report.duplicate_faces == 2
    assert r.report.unused_vertices == 1
    assert r.report.output_faces == len(f)
    _assert_manifold(r)


def test_fin_on_a_closed_surface_is_removed():
    # Like mandible_artisynth_jaw_raw.obj: a stray triangle glued onto two edges of a closed mesh.
    v, f = _sphere()
    a, b, c = f[0]
    tris = {tuple(sorted(t)) for t in f.tolist()}
    far = next(x for x in range(len(v)) if x not in (a, b, c))
    stray = np.array([[b, a, far]])
    assert tuple(sorted(stray[0])) not in tris
    r = clean_mesh(v, np.vstack([f, stray]))
    assert r.report.nonmanifold_edges == 1
    assert r.report.nonmanifold_faces_dropped == 1
    assert r.report.output_faces == len(f) and r.report.boundary_loops == ()
    assert np.array_equal(r.faces, f)


def test_inconsistent_orientation_is_fixed_and_counted():
    v, f = _sphere()
    bad = f.copy()
    bad[[3, 10, 11]] = bad[[3, 10, 11]][:, ::-1]
    r = clean_mesh(v, bad)
    assert r.report.flipped_faces == 3
    _assert_manifold(r)
    vol = trimesh.Trimesh(r.vertices, r.faces, process=False).volume
    assert vol > 0


def test_non_orientable_input_is_an_error():
    # Moebius strip: 5 quads (10 triangles) with the last one glued back twisted.
    n = 5
    top = [(np.cos(2 * np.pi * i / n), np.sin(2 * np.pi * i / n), 0.3) for i in range(n)]
    bot = [(x * 1.3, y * 1.3, -0.3) for x, y, _ in top]
    v = np.array(top + bot)
    faces = []
    for i in range(n):
        j = (i + 1) % n
        a, b, c, d = i, j, n + j, n + i
        if j == 0:
            c, d = j, n + i
            b = n + j
        faces += [[a, b, c], [a, c, d]]
    with pytest.raises(LatticeMeshError, match="not orientable"):
        clean_mesh(v, np.array(faces))


def test_bowtie_vertex_is_split():
    # Two triangles fans meeting at one vertex only.
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [-1, 0, 0], [-1, -1, 0]], dtype=float)
    f = np.array([[0, 1, 2], [0, 3, 4]])
    r = clean_mesh(v, f)
    assert r.report.nonmanifold_vertices == 1
    assert r.report.output_vertices == 6
    assert r.report.components == (1, 1)
    _assert_manifold(r)


def test_components_are_reported_and_largest_kept_on_request():
    v, f = _sphere()
    small = trimesh.creation.icosphere(subdivisions=0)
    v2 = np.vstack([v, small.vertices + 5.0])
    f2 = np.vstack([f, small.faces + len(v)])
    r_all = clean_mesh(v2, f2)
    assert r_all.report.components == (len(f), len(small.faces))
    r_big = clean_mesh(v2, f2, keep="largest")
    assert r_big.report.components == (len(f),)
    assert r_big.report.component_faces_dropped == len(small.faces)
    assert len(r_big.vertices) == len(v)
    with pytest.raises(LatticeMeshError, match="keep"):
        clean_mesh(v, f, keep="biggest")


def test_holes_are_reported_and_kept():
    v, f = _sphere()
    r = clean_mesh(v, f[1:])
    assert r.report.n_holes == 1
    assert r.report.boundary_loops == (3,)
    topo = _assert_manifold(r)
    assert len(topo.boundary_loops()) == 1


@pytest.mark.parametrize(
    ("vertices", "faces", "message"),
    [
        (np.zeros((0, 3)), np.zeros((0, 3), dtype=int), "empty"),
        (np.array([[0, 0, 0], [1, 0, 0], [0, np.inf, 0]]), np.array([[0, 1, 2]]), "vertex 2"),
        (np.eye(3), np.array([[0, 1, 7]]), "face 0"),
        (np.zeros((3, 3)), np.array([[0, 1, 2]]), "no faces left"),
    ],
)
def test_bad_input_is_rejected_by_name(vertices, faces, message):
    with pytest.raises(LatticeMeshError, match=message):
        clean_mesh(vertices, faces)


@pytest.mark.realdata
def test_raw_jaw_becomes_a_closed_manifold(shared_data):
    path = shared_data / "meshes" / "mandible_artisynth_jaw_raw.obj"
    m = trimesh.load(path, process=False, force="mesh")
    r = clean_mesh(m.vertices, m.faces)
    assert r.report.nonmanifold_edges == 2
    assert r.report.nonmanifold_faces_dropped == 1
    assert r.report.boundary_loops == ()
    assert r.report.output_faces == 13594
    _assert_manifold(r)
