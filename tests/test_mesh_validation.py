"""LatticeMesh input validation: one table of rejected inputs, one of accepted ones."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lattice_core import LatticeMesh, LatticeMeshError
from lattice_core.demo import demo_model

CUBE_V = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
    dtype=float,
)
CUBE_F = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]


def grid(nx: int = 3, ny: int = 2) -> tuple[np.ndarray, list[list[int]]]:
    """Open planar quad grid of nx * ny faces."""
    xs, ys = np.meshgrid(np.arange(nx + 1.0), np.arange(ny + 1.0), indexing="xy")
    vertices = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    faces = []
    for j in range(ny):
        for i in range(nx):
            a = j * (nx + 1) + i
            faces.append([a, a + 1, a + nx + 2, a + nx + 1])
    return vertices, faces


def pentagonal_pyramid() -> tuple[np.ndarray, list[list[int]]]:
    """Closed: one pentagon base and five triangles."""
    angle = np.arange(5) * 2 * np.pi / 5
    base = np.stack([np.cos(angle), np.sin(angle), np.zeros(5)], axis=1)
    vertices = np.vstack([base, [[0.0, 0.0, 1.0]]])
    faces = [[4, 3, 2, 1, 0]] + [[i, (i + 1) % 5, 5] for i in range(5)]
    return vertices, faces


def tetra(a: int, b: int, c: int, d: int) -> list[list[int]]:
    """Consistently oriented faces of a tetrahedron."""
    return [[a, c, b], [a, b, d], [b, c, d], [c, a, d]]


def mobius(n: int = 6) -> tuple[np.ndarray, list[list[int]]]:
    """A Möbius strip of n quads: rails t_i = i and b_i = n + i, joined with a half twist."""
    u = np.arange(n) * 2 * np.pi / n
    rails = []
    for v in (1.0, -1.0):
        r = 1 + 0.5 * v * np.cos(u / 2)
        rails.append(np.stack([r * np.cos(u), r * np.sin(u), 0.5 * v * np.sin(u / 2)], axis=1))
    vertices = np.vstack(rails)
    faces = [[i, i + 1, n + i + 1, n + i] for i in range(n - 1)]
    faces.append([n - 1, n, 0, 2 * n - 1])  # after a full turn the top rail meets the bottom
    return vertices, faces


def with_vertex(vertices: np.ndarray, index: int, value) -> np.ndarray:
    out = vertices.copy()
    out[index] = value
    return out


def flipped(faces: list[list[int]], index: int) -> list[list[int]]:
    return [f[::-1] if i == index else f for i, f in enumerate(faces)]


GRID_V, GRID_F = grid()
TWO_TETRA_V = np.array(
    [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 2], [0, 1, 2], [0, 0, 2]], dtype=float
)

# (id, args, kwargs, expected message fragment)
BAD = [
    ("nan-vertex", (with_vertex(CUBE_V, 3, np.nan), CUBE_F), {}, "vertex 3 is not finite"),
    ("inf-vertex", (with_vertex(CUBE_V, 5, [0, np.inf, 1]), CUBE_F), {}, "vertex 5 is not finite"),
    ("vertices-2d", (CUBE_V[:, :2], CUBE_F), {}, "vertices must have shape (V, 3), got (8, 2)"),
    ("vertices-flat", (CUBE_V.ravel(), CUBE_F), {}, "vertices must have shape (V, 3)"),
    ("vertices-text", ([["a", "b", "c"]], [[0, 0, 0]]), {}, "vertices are not numeric"),
    ("no-faces", (CUBE_V, []), {}, "mesh has no faces"),
    (
        "index-out-of-range",
        (CUBE_V, [*CUBE_F[:5], [3, 0, 4, 8]]),
        {},
        "face 5 refers to vertex 8, outside 0..7",
    ),
    ("index-negative", (CUBE_V, [[0, 1, -1], *CUBE_F]), {}, "face 0 refers to vertex -1"),
    ("index-fractional", (CUBE_V, [[0, 1.5, 2]]), {}, "face 0 has non-integer indices"),
    ("face-2-vertices", (CUBE_V, [*CUBE_F, [0, 6]]), {}, "face 6 has 2 vertices; faces need >= 3"),
    ("face-repeats-vertex", (GRID_V, [[0, 1, 1, 5], *GRID_F[1:]]), {}, "face 0 repeats vertex 1"),
    (
        "face-collinear",
        (np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]), [[0, 1, 2]]),
        {},
        "face 0 [0, 1, 2] is degenerate (zero area)",
    ),
    (
        "edge-3-faces",
        (np.eye(5, 3) + np.arange(5)[:, None] * 0.1, [[0, 1, 2], [1, 0, 3], [0, 1, 4]]),
        {},
        "edge (0, 1) is non-manifold: it has 3 faces [0, 1, 2]",
    ),
    (
        "vertex-bowtie",
        (
            np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [2, 1, 0], [2, 2, 0.0]]),
            [[0, 1, 2], [2, 3, 4]],
        ),
        {},
        "vertex 2 is non-manifold: its faces form 2 separate fans",
    ),
    (
        "vertex-two-cones",
        (TWO_TETRA_V, tetra(0, 1, 2, 3) + tetra(3, 4, 5, 6)),
        {},
        "vertex 3 is non-manifold",
    ),
    (
        "orientation-inconsistent",
        (CUBE_V, flipped(CUBE_F, 3)),
        {},
        "inconsistent orientation: faces",
    ),
    ("orientation-mobius", mobius(), {}, "inconsistent orientation"),
    ("orientation-mobius-fix", mobius(), {"fix_orientation": True}, "mesh is not orientable"),
    (
        "vertex-unused",
        (np.vstack([CUBE_V, [[5.0, 5.0, 5.0]]]), CUBE_F),
        {},
        "vertex 8 is not used by any face",
    ),
    (
        "vertex-weight-above-1",
        (CUBE_V, CUBE_F, [1, 1, 1.5, 1, 1, 1, 1, 1]),
        {},
        "vertex_weights[2]=1.5 is outside [0, 1]",
    ),
    (
        "vertex-weight-negative",
        (CUBE_V, CUBE_F, [1, 1, 1, 1, 1, 1, 1, -0.1]),
        {},
        "vertex_weights[7]=-0.1 is outside [0, 1]",
    ),
    (
        "vertex-weight-nan",
        (CUBE_V, CUBE_F, [np.nan] + [1] * 7),
        {},
        "vertex_weights[0]=nan is outside [0, 1]",
    ),
    (
        "vertex-weights-shape",
        (CUBE_V, CUBE_F, [1.0] * 7),
        {},
        "vertex_weights must have shape (8,), got (7,)",
    ),
    (
        "edge-weight-array-above-1",
        (CUBE_V, CUBE_F, None, [2.0] + [1.0] * 11),
        {},
        "edge_weights[0] (edge (0, 1))=2.0 is outside [0, 1]",
    ),
    (
        "edge-weights-shape",
        (CUBE_V, CUBE_F, None, [1.0] * 13),
        {},
        "edge_weights must have shape (12,), got (13,)",
    ),
    (
        "edge-weight-key-not-edge",
        (CUBE_V, CUBE_F, None, {(0, 6): 0.5}),
        {},
        "edge (0, 6) is not an edge of the mesh",
    ),
    (
        "edge-weight-key-not-pair",
        (CUBE_V, CUBE_F, None, {"ab": 0.5}),
        {},
        "edge_weights keys must be (a, b) vertex pairs",
    ),
    (
        "edge-weight-value-negative",
        (CUBE_V, CUBE_F, None, {(1, 0): -1.0}),
        {},
        "edge_weights[(1, 0)]=-1.0 is outside [0, 1]",
    ),
]


@pytest.mark.parametrize(
    ("args", "kwargs", "message"),
    [pytest.param(a, k, m, id=name) for name, a, k, m in BAD],
)
def test_bad_input_is_rejected_with_a_clear_message(args, kwargs, message):
    with pytest.raises(LatticeMeshError) as info:
        LatticeMesh(*args, **kwargs)
    assert message in str(info.value)


def test_fix_orientation_restores_the_original_faces():
    mesh = LatticeMesh(CUBE_V, flipped(CUBE_F, 3), fix_orientation=True)
    assert [f.tolist() for f in mesh.faces] == CUBE_F


# (id, vertices, faces, V, E, F, boundary loops, genus, {face size: count})
GOOD = [
    ("open-grid", GRID_V, GRID_F, 12, 17, 6, 1, 0, {4: 6}),
    ("closed-cube", CUBE_V, CUBE_F, 8, 12, 6, 0, 0, {4: 6}),
    ("pentagon-and-triangles", *pentagonal_pyramid(), 6, 10, 6, 0, 0, {3: 5, 5: 1}),
    ("demo-model", demo_model().vertices, demo_model().faces, 184, 363, 181, 0, 0, None),
]


@pytest.mark.parametrize(
    ("vertices", "faces", "n_v", "n_e", "n_f", "loops", "genus", "sizes"),
    [pytest.param(*row[1:], id=row[0]) for row in GOOD],
)
def test_good_input_is_accepted(vertices, faces, n_v, n_e, n_f, loops, genus, sizes):
    mesh = LatticeMesh(vertices, faces)
    topo = mesh.topology
    assert (mesh.n_vertices, mesh.n_edges, mesh.n_faces) == (n_v, n_e, n_f)
    assert len(topo.boundary_loops()) == loops
    assert topo.genus() == genus
    if sizes is not None:
        counts = np.bincount(topo.face_sizes)
        assert {k: int(c) for k, c in enumerate(counts) if c} == sizes
    assert [f.tolist() for f in mesh.faces] == [list(f) for f in faces]
    interior = np.flatnonzero(topo.he_twin >= 0)
    assert np.array_equal(topo.he_twin[topo.he_twin[interior]], interior)
    assert np.array_equal(mesh.vertex_weights, np.ones(n_v))


def test_demo_model_is_closed_outward_and_creased():
    mesh = demo_model()
    v, topo = mesh.vertices, mesh.topology
    # Signed volume (divergence theorem) over a fan of each face from its first corner.
    anchor = v[topo.indices[topo.offsets[topo.he_face]]]
    volume = np.einsum("ij,ij->", anchor, np.cross(v[topo.he_src], v[topo.he_dst])) / 6
    assert volume > 1000.0  # mm^3: outward faces; the jaw is about 5e4 mm^3
    assert np.count_nonzero(mesh.edge_weights == 0) >= 6
    assert np.count_nonzero(mesh.edge_weights == 0.5) == 16
    assert np.allclose(mesh.vertices[:, 0].min(), -mesh.vertices[:, 0].max())


@pytest.mark.parametrize(
    ("vertices", "message"),
    [
        pytest.param(np.where(CUBE_V == 1, np.nan, CUBE_V), "vertex 1 is not finite", id="nan"),
        pytest.param(CUBE_V[:7], "topology has 8 vertices but 7 positions", id="count"),
        pytest.param(CUBE_V[:, :2], "shape (V, 3)", id="shape"),
        pytest.param(CUBE_V * [1, 1, 0], "is degenerate", id="flattened"),
    ],
)
def test_with_vertices_validates_the_new_positions(vertices, message):
    mesh = LatticeMesh(CUBE_V, CUBE_F, vertex_weights=np.full(8, 0.5))
    with pytest.raises(LatticeMeshError, match=message.replace("(", r"\(").replace(")", r"\)")):
        mesh.with_vertices(vertices)
    moved = mesh.with_vertices(CUBE_V + 1)
    assert moved.topology is mesh.topology and moved.vertex_weights is mesh.vertex_weights
    assert not moved.vertices.flags.writeable and moved.bounding_box.tolist()[0] == [1, 1, 1]


def test_the_numpy_and_compiled_degeneracy_checks_agree():
    """A new mesh is checked with numpy, moved positions with the compiled twin: same answer
    over the shape zoo, jittered, and with one face collapsed in each way it can be."""
    from lattice_core import kernels
    from lattice_core.mesh import first_degenerate_face
    from lattice_testkit.shapes import ALL, jittered

    rng = np.random.default_rng(3)
    for name, make in ALL.items():
        mesh = jittered(make())
        topo = mesh.topology
        for trial in range(4):
            v = np.array(mesh.vertices)
            face = int(rng.integers(topo.n_faces))
            corners = topo.indices[topo.offsets[face] : topo.offsets[face + 1]]
            if trial == 1:  # coincident corners: the whole face at one point
                v[corners] = v[corners[0]]
            elif trial == 2:  # collinear corners
                v[corners] = v[corners[0]] + np.outer(np.arange(len(corners)), [1.0, 2.0, 3.0])
            elif trial == 3:  # a tiny but real area stays valid in both
                v[corners] = v[corners[0]] + 1e-3 * (v[corners] - v[corners[0]])
            got = first_degenerate_face(topo, v)
            assert got == kernels.first_degenerate_face(topo.offsets, topo.indices, v), name
            assert (got >= 0) == (trial in (1, 2)), (name, trial, got)


def test_importing_the_core_imports_nothing_heavy():
    import subprocess
    import sys

    code = (
        "import sys, lattice_core; "
        "print(' '.join(m for m in ('numpy', 'scipy', 'numba') if m in sys.modules)); "
        "print(sum(m.startswith('lattice_core') for m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    heavy, modules = out.stdout.splitlines()
    assert heavy == "" and int(modules) == 1, out.stdout


@settings(max_examples=200, deadline=None, derandomize=True)
@given(
    st.integers(1, 300).flatmap(
        lambda n: st.tuples(
            st.just(n),
            st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)), max_size=400),
        )
    )
)
def test_component_labels_partition_as_scipy_does(graph):
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    from lattice_core.topology import component_labels

    n, edges = graph
    a = np.array([e[0] for e in edges], dtype=np.int64)
    b = np.array([e[1] for e in edges], dtype=np.int64)
    labels = component_labels(n, a, b)
    count, reference = connected_components(
        sp.coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)), directed=False
    )
    # The same partition, each part labelled by its smallest node.
    assert len(set(zip(labels.tolist(), reference.tolist(), strict=True))) == count
    assert len(np.unique(labels)) == count
    for label in np.unique(labels):
        assert label == np.flatnonzero(labels == label).min()
