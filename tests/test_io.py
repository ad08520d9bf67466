"""Mesh file reading (polygons kept) and triangle writing."""

from __future__ import annotations

import re
import struct
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import pyvista as pv
import trimesh

from lattice_core import LatticeMesh, LatticeMeshError
from lattice_core.demo import demo_model
from lattice_core.files import load
from lattice_core.io import MESH_EXTENSIONS, MeshFileError, read_mesh, write_triangles

# -- small polygon writers (independent of the code under test) -------------------------------


def obj_text(mesh: LatticeMesh, *, negative: bool = False) -> str:
    lines = ["# test mesh", "mtllib none.mtl", "o thing"]
    lines += [f"v {x!r} {y!r} {z!r}" for x, y, z in mesh.vertices.tolist()]
    lines += ["vt 0 0", "vn 0 0 1", "g part", "usemtl skin", "s 1"]
    n = mesh.n_vertices
    for face in mesh.faces:
        # Negative indices count back from the last vertex defined so far (here: all of them).
        items = [str(int(i) - n) if negative else f"{int(i) + 1}/1/1" for i in face]
        lines.append("f " + " ".join(items) + "  # comment")
    return "\n".join(lines) + "\n"


def off_text(mesh: LatticeMesh) -> str:
    lines = ["OFF", "# comment", f"{mesh.n_vertices} {mesh.n_faces} {mesh.n_edges}"]
    lines += [f"{x!r} {y!r} {z!r}" for x, y, z in mesh.vertices.tolist()]
    lines += [f"{len(f)} " + " ".join(map(str, f.tolist())) + " 255 0 0" for f in mesh.faces]
    return "\n".join(lines) + "\n"


def ply_header(mesh: LatticeMesh, fmt: str) -> str:
    return (
        f"ply\nformat {fmt} 1.0\ncomment test\n"
        f"element vertex {mesh.n_vertices}\n"
        "property double x\nproperty double y\nproperty double z\nproperty uchar red\n"
        f"element face {mesh.n_faces}\nproperty list uchar int vertex_indices\n"
        "property float quality\n"
        "element edge 1\nproperty int vertex1\nproperty int vertex2\n"
        "end_header\n"
    )


def ply_ascii(mesh: LatticeMesh) -> bytes:
    rows = [f"{x!r} {y!r} {z!r} 7" for x, y, z in mesh.vertices.tolist()]
    rows += [f"{len(f)} " + " ".join(map(str, f.tolist())) + " 0.5" for f in mesh.faces]
    rows.append("0 1")
    return (ply_header(mesh, "ascii") + "\n".join(rows) + "\n").encode()


def ply_binary(mesh: LatticeMesh, order: str) -> bytes:
    name = {"<": "binary_little_endian", ">": "binary_big_endian"}[order]
    body = b"".join(struct.pack(order + "dddB", *v, 7) for v in mesh.vertices.tolist())
    for face in mesh.faces:
        body += struct.pack(f"{order}B{len(face)}if", len(face), *face.tolist(), 0.5)
    body += struct.pack(order + "ii", 0, 1)
    return ply_header(mesh, name).encode() + body


def write_vtk(mesh: LatticeMesh, path: Path) -> None:
    cells = np.concatenate([np.r_[len(f), f] for f in mesh.faces])
    data = pv.PolyData(mesh.vertices.copy(), cells)
    if path.suffix == ".vtu":
        data = data.cast_to_unstructured_grid()
    data.save(path)


def canonical_faces(mesh: LatticeMesh) -> list[tuple]:
    """Faces as coordinate tuples starting at their smallest corner: independent of numbering."""
    out = []
    for face in mesh.faces:
        corners = [tuple(np.round(p, 9)) for p in mesh.vertices[face]]
        k = corners.index(min(corners))
        out.append(tuple(corners[k:] + corners[:k]))
    return sorted(out)


MIXED = demo_model()  # 177 quads, 3 pentagons, 1 triangle
TRIS = LatticeMesh(*(lambda t: (t.vertices, t.faces))(trimesh.creation.icosphere(1)))


# -- round trips ------------------------------------------------------------------------------

WRITERS = {
    "obj": (".obj", lambda m: obj_text(m).encode()),
    "obj-negative": (".obj", lambda m: obj_text(m, negative=True).encode()),
    "off": (".off", lambda m: off_text(m).encode()),
    "ply-ascii": (".ply", ply_ascii),
    "ply-binary-le": (".ply", lambda m: ply_binary(m, "<")),
    "ply-binary-be": (".ply", lambda m: ply_binary(m, ">")),
}


@pytest.mark.parametrize("mesh", [MIXED, TRIS], ids=["mixed-polygons", "triangles"])
@pytest.mark.parametrize("kind", list(WRITERS))
def test_polygon_round_trip_keeps_faces_exactly(tmp_path, kind, mesh):
    suffix, write = WRITERS[kind]
    path = tmp_path / f"mesh{suffix}"
    path.write_bytes(write(mesh))
    back = read_mesh(path)
    assert np.array_equal(back.vertices, mesh.vertices)
    assert [f.tolist() for f in back.faces] == [f.tolist() for f in mesh.faces]


@pytest.mark.parametrize("suffix", [".vtk", ".vtp", ".vtu"])
def test_vtk_round_trip_keeps_polygons(tmp_path, suffix):
    path = tmp_path / f"mesh{suffix}"
    write_vtk(MIXED, path)
    back = read_mesh(path)
    assert back.n_vertices == MIXED.n_vertices
    assert np.array_equal(back.topology.face_sizes, MIXED.topology.face_sizes)
    assert canonical_faces(back) == canonical_faces(MIXED)


def test_stl_reads_as_merged_triangles(tmp_path):
    path = tmp_path / "ico.stl"
    trimesh.creation.icosphere(1).export(path)
    back = read_mesh(path)
    assert (back.n_vertices, back.n_faces) == (42, 80)
    assert back.topology.genus() == 0


def test_read_mesh_can_fix_orientation(tmp_path):
    faces = [f.tolist() for f in MIXED.faces]
    faces[10] = faces[10][::-1]
    text = "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in MIXED.vertices.tolist())
    text += "".join("f " + " ".join(str(i + 1) for i in f) + "\n" for f in faces)
    path = tmp_path / "flip.obj"
    path.write_text(text)
    with pytest.raises(MeshFileError, match="inconsistent orientation"):
        read_mesh(path)
    assert [f.tolist() for f in read_mesh(path, fix_orientation=True).faces] == [
        f.tolist() for f in MIXED.faces
    ]


@pytest.mark.realdata
def test_spot_control_mesh_keeps_its_polygons(shared_data):
    mesh = read_mesh(shared_data / "meshes" / "spot_control_mesh.obj")
    assert (mesh.n_vertices, mesh.n_faces) == (188, 180)
    sizes = np.bincount(mesh.topology.face_sizes)
    assert (sizes[3], sizes[4], sizes[5]) == (4, 160, 16)
    assert mesh.topology.genus() == 0 and not mesh.topology.vertex_boundary.any()


def test_load_dispatches_lat_to_the_codec(tmp_path):
    from lattice_core import codec

    mesh = MIXED.with_weights(vertex_weights=np.linspace(0, 1, MIXED.n_vertices))
    path = tmp_path / "jaw.lat"
    codec.save(mesh, path)
    back = load(path)
    assert [f.tolist() for f in back.faces] == [f.tolist() for f in mesh.faces]
    assert back.n_vertices == mesh.n_vertices
    assert load(tmp_path / "jaw.lat").n_faces == mesh.n_faces


def test_load_reads_plain_mesh_files(tmp_path):
    path = tmp_path / "m.off"
    path.write_text(off_text(MIXED))
    assert load(path).n_faces == MIXED.n_faces


# -- bad files --------------------------------------------------------------------------------

GOOD_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
GOOD_OFF = "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
PLY_ASCII = ply_ascii(MIXED)
PLY_BINARY = ply_binary(MIXED, "<")

# (id, file name, content, expected fragment after "<path>")
BAD_FILES = [
    ("obj-short-vertex", "a.obj", "v 0 0 0\nv 1 0\n", ":2: vertex needs 3 coordinates, got 2"),
    (
        "obj-text-coordinate",
        "a.obj",
        GOOD_OBJ.replace("v 1 0 0", "v 1 x 0"),
        ":2: vertex has a non-numeric",
    ),
    ("obj-nan-coordinate", "a.obj", "v 0 nan 0\n" + GOOD_OBJ[8:], ":1: vertex has a non-finite"),
    ("obj-text-index", "a.obj", GOOD_OBJ + "f 1 2 x\n", ":5: face index 'x' is not an integer"),
    ("obj-zero-index", "a.obj", GOOD_OBJ + "f 0 1 2\n", ":5: face index 0 is invalid"),
    (
        "obj-index-range",
        "a.obj",
        GOOD_OBJ + "f 1 2 9\n",
        ":5: face refers to vertex 8, outside 0..2",
    ),
    ("obj-negative-range", "a.obj", "v 0 0 0\nf -1 -2 -3\n", ":2: face refers to vertex -1"),
    ("obj-face-2", "a.obj", GOOD_OBJ + "f 1 2\n", ":5: face has 2 vertices"),
    ("obj-unknown", "a.obj", GOOD_OBJ + "curv 0 1 1 2\n", ":5: unknown or unsupported OBJ"),
    ("obj-binary-garbage", "a.obj", "\x00\x01\x02garbage\n", ":1: unknown or unsupported OBJ"),
    ("obj-no-faces", "a.obj", GOOD_OBJ[:24], ": no faces ('f' lines)"),
    ("obj-empty", "a.obj", "", ": no vertices ('v' lines)"),
    (
        "obj-non-manifold",
        "a.obj",
        GOOD_OBJ + "v 0 0 1\nv 0 0 -1\nf 1 2 4\nf 1 2 5\n",
        ": edge (0, 1) is non-manifold",
    ),
    ("off-bad-header", "a.off", "PLY\n", ":1: expected an OFF header"),
    ("off-4d", "a.off", "4OFF\n1 1 0\n", ":1: 4OFF (not 3-D) is not supported"),
    ("off-binary", "a.off", "OFF BINARY\n", ":1: binary OFF is not supported"),
    ("off-bad-counts", "a.off", "OFF\n3 x 0\n", ":2: counts ['3', 'x', '0'] are not integers"),
    ("off-truncated-vertices", "a.off", GOOD_OFF[:20], ":4: file ends after 2 of 3 vertices"),
    ("off-truncated-faces", "a.off", GOOD_OFF[:-9], ": file ends after 0 of 1 faces"),
    (
        "off-short-face",
        "a.off",
        GOOD_OFF.replace("3 0 1 2", "4 0 1 2"),
        ":6: face declares 4 vertices but lists 3",
    ),
    (
        "off-index-range",
        "a.off",
        GOOD_OFF.replace("3 0 1 2", "3 0 1 3"),
        ":6: face refers to vertex 3, outside 0..2",
    ),
    ("ply-not-ply", "a.ply", b"plx\n", ":1: not a PLY file"),
    ("ply-no-end-header", "a.ply", PLY_ASCII[:200], ": PLY header has no 'end_header' line"),
    ("ply-bad-format", "a.ply", PLY_ASCII.replace(b"ascii", b"utf16"), ":2: unknown PLY format"),
    (
        "ply-bad-type",
        "a.ply",
        PLY_ASCII.replace(b"uchar red", b"int128 red"),
        ":8: unknown PLY property type 'int128'",
    ),
    (
        "ply-no-face-list",
        "a.ply",
        PLY_ASCII.replace(b"vertex_indices", b"corners"),
        ": face element has no 'vertex_indices' list",
    ),
    (
        "ply-ascii-truncated",
        "a.ply",
        PLY_ASCII[: PLY_ASCII.rindex(b"\n", 0, 5000) + 1],
        "'vertex' rows",
    ),
    ("ply-ascii-short-row", "a.ply", PLY_ASCII.replace(b"0.5\n", b"\n", 1), "'face' row has"),
    (
        "ply-binary-truncated-vertices",
        "a.ply",
        PLY_BINARY[:400],
        ": file ends inside element 'vertex'",
    ),
    (
        "ply-binary-truncated-faces",
        "a.ply",
        PLY_BINARY[:-200],
        ": file ends inside element 'face' row",
    ),
    (
        "ply-binary-index-range",
        "a.ply",
        ply_binary(MIXED, "<").replace(
            struct.pack("<B4i", 4, *MIXED.faces[0].tolist()), struct.pack("<B4i", 4, 0, 1, 9999, 3)
        ),
        ": face 0 refers to vertex 9999",
    ),
    (
        "vtk-truncated",
        "a.vtk",
        "# vtk DataFile Version 3.0\nx\nASCII\nDATASET POLYDATA\nPOINTS 5 float\n0 0 0 1 1\n",
        ": VTK could not read it",
    ),
    ("vtp-garbage", "a.vtp", "garbage", ": VTK could not read it"),
    ("unknown-extension", "a.xyz", "1 2 3", ": unknown mesh file extension '.xyz'"),
]


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [pytest.param(n, c, m, id=i) for i, n, c, m in BAD_FILES],
)
def test_bad_file_gives_a_clear_error(tmp_path, name, content, message):
    path = tmp_path / name
    if isinstance(content, str):
        path.write_text(content)
    else:
        path.write_bytes(content)
    with pytest.raises(MeshFileError) as info:
        read_mesh(path)
    text = str(info.value)
    assert text.startswith(str(path)), text
    assert message in text, text
    assert isinstance(info.value, LatticeMeshError)


@pytest.mark.parametrize("suffix", MESH_EXTENSIONS)
def test_missing_file_is_an_os_error(tmp_path, suffix):
    with pytest.raises(FileNotFoundError):
        read_mesh(tmp_path / f"missing{suffix}")


def test_every_truncation_of_a_binary_ply_is_rejected(tmp_path):
    tetra = LatticeMesh(np.eye(4, 3), [[0, 2, 1], [0, 1, 3], [1, 2, 3], [2, 0, 3]])
    data = ply_binary(tetra, "<")
    body = data.index(b"end_header\n") + len(b"end_header\n")
    path = tmp_path / "cut.ply"
    for cut in range(len(data)):
        path.write_bytes(data[:cut])
        with pytest.raises(MeshFileError) as info:
            read_mesh(path)
        if cut >= body:
            assert "file ends inside" in str(info.value)
    path.write_bytes(data)
    assert read_mesh(path).n_faces == 4


# -- writing triangles ------------------------------------------------------------------------


def sphere_triangles() -> SimpleNamespace:
    ico = trimesh.creation.icosphere(2)
    return SimpleNamespace(vertices=ico.vertices, faces=ico.faces, normals=ico.vertex_normals)


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".off", ".stl"])
def test_write_triangles_reads_back(tmp_path, suffix):
    tri = sphere_triangles()
    path = write_triangles(tri, tmp_path / f"sphere{suffix}")
    back = read_mesh(path)
    assert back.n_faces == len(tri.faces)
    assert np.allclose(np.sort(back.vertices, axis=0), np.sort(tri.vertices, axis=0), atol=1e-6)
    if suffix != ".stl":  # STL stores corners per facet; the reader merges them
        assert np.array_equal(np.stack(back.faces), tri.faces)
    other = trimesh.load(path, process=False)  # an independent reader agrees
    assert len(other.faces) == len(tri.faces)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def test_ply_normals_are_written(tmp_path):
    tri = sphere_triangles()
    path = write_triangles(tri, tmp_path / "s.ply")
    data = pv.read(path)
    assert np.allclose(data.point_data["Normals"], tri.normals, atol=1e-6)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        pytest.param({"faces": np.array([[0, 1, 999]])}, "face indices outside", id="index"),
        pytest.param({"faces": np.zeros((2, 4), int)}, "faces must be an (T, 3)", id="quads"),
        pytest.param({"vertices": np.full((3, 3), np.nan)}, "NaN or inf", id="nan"),
        pytest.param({"normals": np.zeros((2, 3))}, "normals must have shape", id="normals"),
    ],
)
def test_write_triangles_rejects_bad_arrays_and_writes_nothing(tmp_path, change, message):
    tri = SimpleNamespace(**{**vars(sphere_triangles()), **change})
    with pytest.raises(MeshFileError, match=re.escape(message)):
        write_triangles(tri, tmp_path / "x.ply")
    assert list(tmp_path.iterdir()) == []


def test_write_triangles_rejects_unknown_extension(tmp_path):
    with pytest.raises(MeshFileError, match=re.escape("cannot write '.vtk'")):
        write_triangles(sphere_triangles(), tmp_path / "x.vtk")


def test_binary_ply_skips_other_elements_including_empty_lists(tmp_path):
    data = ply_binary(MIXED, ">")
    extra = b"element material 0\nproperty list uchar int ids\nend_header\n"
    path = tmp_path / "extra.ply"
    path.write_bytes(data.replace(b"end_header\n", extra, 1))
    assert [f.tolist() for f in read_mesh(path).faces] == [f.tolist() for f in MIXED.faces]
