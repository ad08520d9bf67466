"""Dense mesh -> Lattice conversion on generated shapes: tolerance reached, topology kept,
report consistent with the .lat bytes, clear errors for bad input, the CLI."""

import json

import numpy as np
import pytest
import trimesh

from lattice_cli import main
from lattice_core import LatticeMesh, LatticeMeshError, codec
from lattice_core.convert import convert, convert_with_report, hausdorff, search
from lattice_core.convert.candidate import encode_fewest_bits
from lattice_core.features import merge_quads, sharp_edges
from tests.test_simplify import genus_two


@pytest.fixture(scope="module")
def sphere():
    s = trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    return np.asarray(s.vertices), np.asarray(s.faces)


@pytest.fixture(scope="module")
def torus():
    t = trimesh.creation.torus(
        major_radius=1.0, minor_radius=0.35, major_sections=64, minor_sections=32
    )
    return np.asarray(t.vertices), np.asarray(t.faces)


@pytest.mark.slow
def test_sphere_reaches_the_tolerance_and_the_report_matches_the_file(sphere):
    result = convert_with_report(*sphere, tolerance=1e-3, n_samples=20_000)
    rep = result.report
    assert rep.reached and rep.rel_rms <= 1e-3
    assert rep.rel_hausdorff < 10 * 1e-3
    assert rep.bytes == len(result.data)
    decoded = codec.decode(result.data)
    assert np.array_equal(decoded.vertices, result.mesh.vertices)
    assert rep.lattice_vertices == result.mesh.n_vertices == decoded.n_vertices
    assert rep.rms == pytest.approx(rep.rel_rms * rep.diagonal)
    assert result.mesh.topology.genus() == 0
    # A looser tolerance needs no more bytes.
    loose = convert_with_report(*sphere, tolerance=4e-3, n_samples=20_000).report
    assert loose.reached and loose.bytes <= rep.bytes


@pytest.mark.slow
def test_the_grid_coarsens_while_the_measured_rms_holds(sphere, monkeypatch):
    coarsened = convert_with_report(*sphere, tolerance=1e-3, n_samples=20_000)
    monkeypatch.setattr(search, "GRID_STEPS", 0)  # the proxy's grid alone
    proxy = convert_with_report(*sphere, tolerance=1e-3, n_samples=20_000)
    assert coarsened.report.reached and coarsened.report.rel_rms <= 1e-3
    assert coarsened.mesh.n_faces == proxy.mesh.n_faces
    assert len(coarsened.data) < len(proxy.data)
    fine = codec.decode_with_info(proxy.data)[1].grid_step
    assert codec.decode_with_info(coarsened.data)[1].grid_step > 1.1 * fine


@pytest.fixture(scope="module")
def sphere_with_a_tip():
    """A sphere with one narrow process (a Gaussian bump): where the maximum error sits."""
    s = trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    v = np.asarray(s.vertices)
    angle = np.arccos(np.clip(v[:, 2] / 10.0, -1, 1))
    v = v * (1 + 0.35 * np.exp(-((angle / 0.25) ** 2)))[:, None]
    return v, np.asarray(s.faces)


@pytest.mark.slow
def test_a_hausdorff_bound_spends_faces_at_the_tip(sphere_with_a_tip):
    rms_only = convert_with_report(*sphere_with_a_tip, tolerance=3e-3, n_samples=10_000).report
    # Without a bound the grid coarsens to the RMS tolerance, which alone meets 0.7x of its
    # own Hausdorff distance again; 0.6x needs more faces.
    bound = 0.6 * rms_only.rel_hausdorff
    bounded = convert_with_report(
        *sphere_with_a_tip, tolerance=3e-3, hausdorff=bound, n_samples=10_000
    ).report
    assert bounded.reached and bounded.hausdorff_bound == bound
    assert bounded.rel_hausdorff <= bound and bounded.rel_rms <= 3e-3
    assert bounded.lattice_faces > rms_only.lattice_faces
    # The growth steps overshoot: after the (largest) count that met the bound, counts
    # halfway back toward the last count that did not.
    steps = [n for n, *_ in bounded.tries]
    top = steps.index(max(steps))
    assert top < len(steps) - 1
    assert all(steps[top - 1] < n < steps[top] for n in steps[top + 1 :])
    with pytest.raises(LatticeMeshError, match="hausdorff must be in"):
        convert(*sphere_with_a_tip, tolerance=3e-3, hausdorff=1.5)


@pytest.fixture(scope="module")
def sphere_with_a_spike():
    """A sphere with a spike on top: an apex, which a smooth surface rounds off.

    The spike's profile is quadratic, so it meets the sphere without a crease and the worst
    points are at the tip. (A straight cone also has a concave rim, and which of the two is
    worst then depends on the QEM lattice.)"""
    s = trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    v = np.asarray(s.vertices)
    angle = np.arccos(np.clip(v[:, 2] / 10.0, -1, 1))
    v = v * (1 + 0.5 * np.maximum(0, 1 - angle / 0.5) ** 2)[:, None]
    return v, np.asarray(s.faces)


@pytest.mark.slow
def test_a_hausdorff_bound_sharpens_the_vertex_at_the_apex(sphere_with_a_spike, monkeypatch):
    monkeypatch.setattr(hausdorff, "HAUSDORFF_STEPS", 0)  # no faces added: weights only
    first = convert_with_report(*sphere_with_a_spike, tolerance=3e-3, n_samples=10_000)
    bound = 0.5 * first.report.rel_hausdorff

    def bounded(**limit):
        return convert_with_report(*sphere_with_a_spike, hausdorff=bound, n_samples=10_000, **limit)

    sharpened = bounded(tolerance=3e-3)
    # A fixed face count keeps its count and is sharpened all the same.
    fixed = bounded(max_faces=sharpened.report.tries[0][0])
    monkeypatch.setattr(hausdorff, "SHARPEN_TRIALS", 0)
    plain = bounded(tolerance=3e-3)
    assert np.all(plain.mesh.vertex_weights == 1)
    weights = sharpened.mesh.vertex_weights
    apex = int(np.argmax(sharpened.mesh.vertices[:, 2]))
    assert weights[apex] < 1 and set(np.unique(weights)) <= {0.25, 0.5, 1.0}
    assert sharpened.report.rel_hausdorff < 0.95 * plain.report.rel_hausdorff
    assert sharpened.report.rel_rms <= 3e-3
    assert sharpened.mesh.n_faces == plain.mesh.n_faces
    # The weights travel in the file.
    assert np.array_equal(codec.decode(sharpened.data).vertex_weights, weights)
    assert [n for n, *_ in fixed.report.tries] == [sharpened.report.tries[0][0]]
    assert fixed.report.sharpened == (fixed.mesh.vertex_weights < 1).sum() > 0


@pytest.mark.slow
def test_torus_at_a_fixed_face_count(torus):
    mesh = convert(*torus, max_faces=120)
    tri_count = sum(len(f) - 2 for f in mesh.faces)
    assert tri_count <= 120
    assert mesh.topology.genus() == 1


@pytest.mark.slow
def test_bumpy_genus_two_reaches_the_tolerance():
    v, f = genus_two()
    result = convert_with_report(v, f, tolerance=2e-3, n_samples=20_000)
    assert result.report.reached and result.report.rel_rms <= 2e-3
    assert result.mesh.topology.genus() == 2
    assert result.report.tries[-1][1] <= 2e-3 or any(r <= 2e-3 for _, r, _ in result.report.tries)


def test_sharp_box_edges_become_creases():
    box = trimesh.creation.box(extents=(2.0, 1.5, 1.0))
    v, f = box.vertices, box.faces
    for _ in range(3):
        v, f = trimesh.remesh.subdivide(v, f)
    sharp = convert_with_report(v, f, max_faces=100, n_samples=10_000)
    smooth = convert_with_report(v, f, max_faces=100, features=False, n_samples=10_000)
    assert sharp.report.creases >= 12 and smooth.report.creases == 0
    assert (sharp.mesh.edge_weights == 0).sum() == sharp.report.creases
    assert sharp.report.rel_hausdorff < 0.3 * smooth.report.rel_hausdorff
    assert sharp.report.rel_rms < 1e-3


def test_quad_merging_pairs_flat_triangles_and_keeps_crease_edges():
    n = 6
    t = np.linspace(0.0, 1.0, n + 1)
    x, y = np.meshgrid(t, t, indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    f = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    )
    faces = merge_quads(v, f)
    assert sum(len(q) == 4 for q in faces) == n * n  # every grid square back to a quad
    mesh = LatticeMesh(v, faces)
    assert mesh.topology.euler_characteristic() == 1
    diagonal = np.array([[a[0, 0], c[0, 0]]])
    kept = merge_quads(v, f, keep_edges=diagonal)
    assert sum(len(q) == 4 for q in kept) == n * n - 1
    LatticeMesh(v, kept).edge_index(int(a[0, 0]), int(c[0, 0]))


def test_sharp_edges_of_a_box_lie_on_its_twelve_edges():
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    v, f = trimesh.remesh.subdivide(box.vertices, box.faces)
    sharp = sharp_edges(v, f, angle_deg=50.0)
    assert sharp.n_edges == 12 * 2  # each box edge split once
    on_two_faces = (np.isclose(np.abs(sharp.points), 1.0).sum(axis=1)) >= 2
    assert on_two_faces.all()


@pytest.mark.slow
def test_soup_and_non_manifold_input_are_repaired_and_reported(sphere):
    v, f = sphere
    soup_v = v[f].reshape(-1, 3)
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    # A stray face on edge (0, 1) of the first triangle, reaching to a far vertex.
    fin = np.vstack([soup_f, [[1, 0, 3 * 500 + 2]]])
    rep = convert_with_report(soup_v, fin, max_faces=100, n_samples=5000).report
    assert rep.clean.merged_vertices == len(soup_v) - len(v)
    assert rep.clean.nonmanifold_edges == 1 and rep.clean.nonmanifold_faces_dropped == 1
    assert rep.clean.boundary_loops == ()


@pytest.mark.parametrize(
    ("vertices", "faces", "kwargs", "message"),
    [
        (np.zeros((0, 3)), np.zeros((0, 3), dtype=int), {}, "empty"),
        (np.array([[0, 0, 0], [1, 0, 0], [0, 1, np.nan]]), np.array([[0, 1, 2]]), {}, "vertex 2"),
        (np.eye(3), np.array([[0, 1, 5]]), {}, "face 0"),
        (np.eye(3), np.array([[0, 1, 2]]), {}, "only 1 usable faces"),
        (np.eye(3), np.array([[0, 1, 2]]), {"tolerance": 2.0}, "tolerance"),
        (np.eye(3), np.array([[0, 1, 2]]), {"max_faces": 3}, "max_faces"),
    ],
)
def test_bad_input_gives_clear_errors(vertices, faces, kwargs, message):
    with pytest.raises(LatticeMeshError, match=message):
        convert(vertices, faces, **kwargs)


def test_non_orientable_input_is_an_error():
    n = 8
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    # Moebius strip: the strip's edge pair turns half a revolution around the circle.
    inner = np.stack(
        [
            np.cos(t) * (1 - 0.3 * np.cos(t / 2)),
            np.sin(t) * (1 - 0.3 * np.cos(t / 2)),
            -0.3 * np.sin(t / 2),
        ],
        1,
    )
    outer = np.stack(
        [
            np.cos(t) * (1 + 0.3 * np.cos(t / 2)),
            np.sin(t) * (1 + 0.3 * np.cos(t / 2)),
            0.3 * np.sin(t / 2),
        ],
        1,
    )
    v = np.vstack([inner, outer])
    faces = []
    for i in range(n):
        j = (i + 1) % n
        a, b, c, d = i, j, n + j, n + i
        if j == 0:  # the twist: inner meets outer
            b, c = n + j, j
        faces += [[a, b, c], [a, c, d]]
    with pytest.raises(LatticeMeshError, match="not orientable"):
        convert(v, np.array(faces), max_faces=24)


def _sliver_lattice(corners: np.ndarray) -> LatticeMesh:
    """A unit-size face that fixes the quantisation grid, and a sliver at ``corners``."""
    big = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 1.0]])
    return LatticeMesh(np.vstack([big, corners]), [[0, 1, 2], [3, 4, 5]])


def test_the_encoded_bytes_decode_to_the_mesh_returned_with_them():
    # On the 24-bit grid the sliver's third corner snaps onto the line through the other two
    # (the decoder rejects the face), on the 23-bit grid it does not, and on coarser grids the
    # whole sliver collapses: only 23 bits decode. With a budget no grid meets, the finest
    # decodable grid is returned, its own bytes with it.
    step = 1 / (2**24 - 1)
    sliver = _sliver_lattice(
        np.array([[0, 0, 0.5], [2, 2, 0.5], [0.93, 1.07, 0.5]]) * [step, step, 1]
    )
    data, bits, decoded = encode_fewest_bits(sliver, 0.0, {})
    assert bits == 23
    assert np.array_equal(codec.decode(data).vertices, decoded.vertices)
    assert codec.decode_with_info(data)[1].position_bits == 23
    # A sliver far below every grid step snaps flat on all of them: a clear error.
    speck = _sliver_lattice(
        np.array([[0.5, 0.5, 0.5], [0.5 + 1e-10, 0.5, 0.5], [0.5, 0.5 + 1e-10, 0.5]])
    )
    with pytest.raises(LatticeMeshError, match=r"no quantisation grid of 8\.\.24 bits"):
        encode_fewest_bits(speck, 1.0, {})


@pytest.fixture(scope="module")
def small_sphere():
    """320 faces: few enough that the search may use all of them, and soon hits its cap."""
    s = trimesh.creation.icosphere(subdivisions=2, radius=10.0)
    return np.asarray(s.vertices), np.asarray(s.faces)


def test_a_budget_out_of_reach_says_so_and_why(small_sphere):
    result = convert_with_report(*small_sphere, tolerance=1e-6, n_samples=10_000)
    rep = result.report
    assert not rep.reached and rep.rel_rms > 1e-6
    assert rep.reason.startswith("RMS ") and "cap of 320 lattice triangles" in rep.reason
    assert "(all of the input's 320 faces)" in rep.reason
    assert max(n for n, *_ in rep.tries) == 320  # it went all the way to the cap
    capped = convert_with_report(*small_sphere, tolerance=1e-6, max_faces=60, n_samples=10_000)
    assert "cap of 60 lattice triangles (max_faces)" in capped.report.reason
    # A Hausdorff bound out of reach grows the count to the cap too, and says so.
    bounded = convert_with_report(
        *small_sphere, tolerance=5e-3, hausdorff=1e-6, max_faces=100, n_samples=10_000
    ).report
    assert not bounded.reached and bounded.rel_rms <= 5e-3
    assert bounded.reason.startswith("Hausdorff distance ") and "(max_faces)" in bounded.reason
    assert max(n for n, *_ in bounded.tries) == 100
    reached = convert_with_report(*small_sphere, tolerance=5e-3, n_samples=10_000).report
    assert reached.reached and reached.reason == ""


def test_cli_writes_nothing_when_a_bound_is_not_reached(tmp_path, small_sphere, capsys):
    src = tmp_path / "sphere.stl"
    trimesh.Trimesh(*small_sphere, process=False).export(src)
    out = tmp_path / "sphere.lat"
    out.write_bytes(b"an older file")
    args = ["convert", str(src), "-o", str(out), "--tolerance", "1e-6"]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "not reached: RMS <= 1e-06 (of the diagonal) asked" in err
    assert "cap of 320 lattice triangles" in err and "Nothing written" in err
    assert out.read_bytes() == b"an older file"
    assert main([*args, "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["output"] is None and not report["reached"] and report["reason"]
    assert main([*args, "--best-effort"]) == 0
    assert "Written all the same" in capsys.readouterr().err
    assert codec.decode_with_info(out.read_bytes())[1].units == "mm"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sphere.lat", "sphere.stl"]


def test_units_go_into_the_file_and_the_report(tmp_path, small_sphere, capsys):
    src = tmp_path / "sphere.obj"
    trimesh.Trimesh(small_sphere[0] / 1000, small_sphere[1], process=False).export(src)
    out = tmp_path / "sphere.lat"
    assert main(["convert", str(src), "-o", str(out), "--faces", "80", "--units", "m"]) == 0
    captured = capsys.readouterr()
    assert codec.decode_with_info(out.read_bytes())[1].units == "m"
    assert "units: m\n" in captured.err
    assert " m), Hausdorff " in captured.out and "diagonal 0.03" in captured.out
    assert main(["convert", str(src), "-o", str(out), "--faces", "80"]) == 0
    assert "units: mm (the default; --units says otherwise)" in capsys.readouterr().err
    with pytest.raises(LatticeMeshError, match="units='furlong' unknown"):
        convert_with_report(*small_sphere, max_faces=80, units="furlong")


@pytest.mark.slow
def test_cli_convert_writes_the_file_and_reports_json(tmp_path, torus, capsys):
    src = tmp_path / "torus.stl"
    trimesh.Trimesh(*torus, process=False).export(src)
    out = tmp_path / "torus.lat"
    assert main(["convert", str(src), "-o", str(out), "--faces", "80", "--json"]) == 0
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    assert report["bytes"] == out.stat().st_size
    assert report["lattice_faces"] <= 80
    assert "[convert]" in captured.err
    assert codec.decode(out.read_bytes()).n_vertices == report["lattice_vertices"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["torus.lat", "torus.stl"]  # no temp
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nf 1 2 3\n")
    assert main(["convert", str(bad), "-o", str(out), "--faces", "80"]) == 2
    assert "bad.obj" in capsys.readouterr().err
