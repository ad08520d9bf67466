"""read_dense: one reader for dense meshes, from files and from bytes alike, refusing hostile
input by name."""

import struct
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import trimesh

from lattice_core import LatticeMeshError
from lattice_core.convert import convert_with_report
from lattice_core.dense import DENSE_FORMATS, MAX_COORDINATE, read_dense


@pytest.fixture(scope="module")
def torus():
    t = trimesh.creation.torus(
        major_radius=1.0, minor_radius=0.35, major_sections=24, minor_sections=12
    )
    return trimesh.Trimesh(t.vertices, t.faces, process=False)


@pytest.mark.parametrize("fmt", ["stl", "obj", "ply", "off", "vtk", "vtp"])
def test_a_file_and_its_bytes_read_the_same(tmp_path, torus, fmt):
    path = tmp_path / f"t.{fmt}"
    if fmt in ("vtk", "vtp"):
        import pyvista as pv

        pv.PolyData.from_regular_faces(torus.vertices, torus.faces).save(path)
    else:
        torus.export(path)
    from_path = read_dense(path)
    from_bytes = read_dense(path.read_bytes(), fmt.upper())
    assert len(from_path.faces) == len(torus.faces)
    assert np.array_equal(from_path.vertices, from_bytes.vertices)
    assert np.array_equal(from_path.faces, from_bytes.faces)
    assert from_path.vertices.dtype == np.float64 and from_path.faces.dtype == np.int64


OBJ_TRIANGLE = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"


@pytest.mark.parametrize(
    ("data", "fmt", "message"),
    [
        (OBJ_TRIANGLE.replace("v 1 0 0", "v 1e308 0 0").encode(), "obj", r"vertex 1 .*beyond"),
        (OBJ_TRIANGLE.replace("v 1 0 0", "v -2e9 0 0").encode(), "obj", r"vertex 1 .*beyond"),
        (OBJ_TRIANGLE.replace("v 0 1 0", "v 0 nan 0").encode(), "obj", "vertex 2 is not finite"),
        (OBJ_TRIANGLE.replace("v 0 1 0", "v 0 inf 0").encode(), "obj", "vertex 2 is not finite"),
        (OBJ_TRIANGLE.replace("f 1 2 3", "f 1 2 9").encode(), "obj", "cannot read"),
        (b"v 0 0 0\n", "obj", "no triangles"),
        (b"", "stl", "no triangles"),
        (b"x" * 80 + struct.pack("<I", 10**8) + bytes(100), "stl", "no triangles"),
        (b"\x00\x01garbage", "ply", "cannot read"),
        (OBJ_TRIANGLE.encode(), "xyz", "unknown mesh format 'xyz'"),
        (OBJ_TRIANGLE.encode(), None, "upload.bin: format of 32 bytes not given"),
    ],
    ids=[
        "1e308",
        "-2e9",
        "nan",
        "inf",
        "index-out-of-range",
        "no-faces",
        "empty",
        "stl-count-lies",
        "garbage-ply",
        "unknown-format",
        "bytes-without-format",
    ],
)
def test_bad_input_is_refused_naming_the_input(data, fmt, message):
    with pytest.raises(LatticeMeshError, match=message) as caught:
        read_dense(data, fmt, name="upload.bin")
    assert str(caught.value).startswith("upload.bin: ")


def test_a_file_is_named_in_the_error_and_a_missing_one_is_an_oserror(tmp_path):
    path = tmp_path / "huge.obj"
    path.write_text(OBJ_TRIANGLE.replace("v 1 0 0", "v 1e308 0 0"))
    with pytest.raises(LatticeMeshError, match=r"huge\.obj: vertex 1"):
        read_dense(path)
    with pytest.raises(OSError):
        read_dense(tmp_path / "missing.stl")
    assert {"stl", "obj", "ply"} <= set(DENSE_FORMATS)


def test_the_converter_refuses_huge_coordinates_from_arrays_too():
    # A caller with its own arrays (the server's upload path) gets the same refusal, not
    # scipy's overflow deep inside the cleaning.
    v = np.array([[0, 0, 0], [1e308, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    f = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]])
    with pytest.raises(LatticeMeshError, match=r"input mesh: vertex 1 .*beyond \+-1e\+09"):
        convert_with_report(v, f, max_faces=24)
    assert MAX_COORDINATE == 1e9


HOSTILE = {
    # A header claiming two billion vertices (24 GB of float32) over a 100-byte body.
    "ply": b"ply\nformat binary_little_endian 1.0\nelement vertex 2000000000\n"
    b"property float x\nproperty float y\nproperty float z\nelement face 1\n"
    b"property list uchar int vertex_indices\nend_header\n" + bytes(100),
    # A binary STL claiming 100 million triangles (5 GB) over two records.
    "stl": b"x" * 80 + struct.pack("<I", 10**8) + bytes(100),
}


@pytest.mark.parametrize("fmt", sorted(HOSTILE))
def test_claimed_sizes_do_not_allocate(tmp_path, fmt):
    path = tmp_path / f"hostile.{fmt}"
    path.write_bytes(HOSTILE[fmt])
    script = textwrap.dedent(
        """
        import resource, sys
        from lattice_core.dense import read_dense
        from lattice_core.topology import LatticeMeshError
        read_dense(b"v 0 0 0\\nv 1 0 0\\nv 0 1 0\\nf 1 2 3\\n", "obj")  # imports warmed up
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        try:
            read_dense(sys.argv[1])
        except LatticeMeshError as exc:
            print("refused:", exc)
        after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        print("grew_kb", after - before)
        """
    )
    run = subprocess.run(
        [sys.executable, "-c", script, str(path)], capture_output=True, text=True, timeout=120
    )
    assert run.returncode == 0, run.stderr
    assert "refused: " + str(path) in run.stdout
    grew_kb = int(run.stdout.split("grew_kb")[1])
    assert grew_kb < 50_000, run.stdout
