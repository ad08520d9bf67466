"""The ``lattice`` command line: info, tessellate, demo, and error reporting."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from lattice_cli import build_parser, commands, main
from lattice_core import LatticeMesh
from lattice_core.demo import demo_model
from lattice_core.io import read_mesh


def write_obj(mesh: LatticeMesh, path: Path) -> Path:
    text = "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in mesh.vertices.tolist())
    text += "".join("f " + " ".join(str(i + 1) for i in f.tolist()) + "\n" for f in mesh.faces)
    path.write_text(text)
    return path


def two_open_grids() -> LatticeMesh:
    """Two separate 2x1 quad strips: 2 components, 2 boundary loops, genus undefined."""
    strip = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0], [1, 1, 0], [2, 1, 0]], float)
    faces = [[0, 1, 4, 3], [1, 2, 5, 4]]
    return LatticeMesh(
        np.vstack([strip, strip + np.array([0.0, 0.0, 5.0])]),
        faces + [[i + 6 for i in f] for f in faces],
    )


@pytest.fixture(scope="module")
def jaw_obj(tmp_path_factory) -> Path:
    return write_obj(demo_model(), tmp_path_factory.mktemp("cli") / "jaw.obj")


def test_info_json_describes_the_mesh(jaw_obj, capsys):
    assert main(["info", str(jaw_obj), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    mesh = demo_model()
    assert info["vertices"] == 184 and info["faces"] == 181 and info["edges"] == 363
    assert info["face_sizes"] == {"3": 1, "4": 177, "5": 3}
    assert info["euler_characteristic"] == 2
    assert (info["components"], info["genus"], info["boundary_loops"]) == (1, 0, 0)
    # Closed mesh: irregular means valence != 4 (the caps make some).
    valence = mesh.topology.valence
    assert info["extraordinary_vertices"] == int(np.count_nonzero(valence != 4)) > 0
    assert info["extraordinary_faces"] == 4
    assert info["creased_edges"] == 0  # an OBJ file carries no weights
    assert np.allclose(info["bounding_box"], mesh.bounding_box)


def test_info_counts_components_and_boundaries(tmp_path, capsys):
    path = write_obj(two_open_grids(), tmp_path / "grids.obj")
    assert main(["info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert (info["components"], info["genus"], info["boundary_loops"]) == (2, None, 2)
    assert info["euler_characteristic"] == 2
    # Boundary corners (valence 2) are irregular, the boundary mid vertices (valence 3) are not.
    assert info["extraordinary_vertices"] == 8
    assert info["valences"] == {"2": 8, "3": 4}


def test_info_text_output(jaw_obj, capsys):
    assert main(["info", str(jaw_obj)]) == 0
    out = capsys.readouterr().out
    assert "184 / 181 / 363" in out and "genus" in out and "5-gons 3" in out


def test_tessellate_writes_a_closed_triangle_mesh(jaw_obj, tmp_path, capsys):
    out = tmp_path / "jaw.ply"
    assert main(["tessellate", str(jaw_obj), "-n", "2", "-o", str(out)]) == 0
    assert str(out) in capsys.readouterr().out
    tri = read_mesh(out)
    sizes = demo_model().topology.face_sizes
    # No boundary and no creases in an OBJ: exactly 2 n^2 triangles per face corner.
    assert tri.n_faces == 2 * 2 * 2 * int(sizes.sum())
    merged = trimesh.load(out, process=True)
    assert merged.is_watertight
    # The rounded surface stays close to its lattice (within 1% of the diagonal of its box).
    lattice = demo_model()
    lo, hi = lattice.bounding_box
    slack = 0.01 * lattice.diagonal
    assert np.all(tri.vertices >= lo - slack) and np.all(tri.vertices <= hi + slack)


@pytest.mark.slow
def test_demo_writes_ply_and_png(tmp_path, capsys):
    assert main(["demo", "--offline", "--out-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    ply, png = tmp_path / "jaw.ply", tmp_path / "jaw.png"
    assert str(ply) in out and str(png) in out
    assert read_mesh(ply).n_faces > 10_000
    image = np.asarray(Image.open(png).convert("RGB"))
    assert image.shape == (768, 1024, 3)
    # A shaded surface filling much of the frame, not a blank or flat image.
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 200
    ink = (image < 240).any(axis=2)
    assert ink.mean() > 0.05
    rows, cols = np.flatnonzero(ink.any(axis=1)), np.flatnonzero(ink.any(axis=0))
    assert cols[-1] - cols[0] > 0.5 * image.shape[1] and rows[-1] - rows[0] > 0.5 * image.shape[0]


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        pytest.param(
            ["info", "missing.obj"], "missing.obj: No such file or directory", id="missing"
        ),
        pytest.param(["info", "BAD.obj"], "BAD.obj:2: vertex needs 3 coordinates", id="garbled"),
        pytest.param(["info", "m.xyz"], "unknown mesh file extension '.xyz'", id="extension"),
        pytest.param(
            ["tessellate", "BAD.obj", "-o", "out.vrml"], "cannot write '.vrml'", id="out-ext"
        ),
    ],
)
def test_errors_are_one_line_and_exit_2(tmp_path, monkeypatch, capsys, argv, fragment):
    monkeypatch.chdir(tmp_path)
    Path("BAD.obj").write_text("v 0 0 0\nv 1 0\n")
    Path("m.xyz").write_text("")
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("lattice: error: ") and fragment in err
    assert "Traceback" not in err and err.count("\n") == 1
    assert not Path("out.vrml").exists()


@pytest.mark.parametrize("n", ["0", "x"])
def test_tessellate_rejects_bad_level(jaw_obj, capsys, n):
    with pytest.raises(SystemExit) as info:
        main(["tessellate", str(jaw_obj), "-n", n, "-o", "x.ply"])
    assert info.value.code == 2
    assert "argument -n" in capsys.readouterr().err


#: Every command and its one-line help, as ``lattice --help`` listed them when the table lived
#: in lattice_core/cli.py: a command that is not registered, or whose help drifts, fails here.
HELP = {
    "info": "print statistics of a mesh file",
    "tessellate": "round a mesh and write its triangles",
    "demo": "serve the demo scenes, one session each",
    "reconstruct": "CT/MR volume -> Lattice mesh",
    "slices": "volume slice -> PNG with its placement",
    "volume": "attach a CT/MR volume to a session",
    "convert": "convert a dense triangle mesh to a .lat file",
    "export": "write X3D/VRML or a tessellated surface",
    "serve": "run the session server (--demo: with the demo scenes)",
    "token": "print a join link for a session",
    "view": "show a live session in a pyvista window",
    "record": "export a session to a .lrec recording",
    "replay": "describe a .lrec recording or serve it live",
    "obfuscate": "replace a recording's texts, keep its structure",
    "bots": "run scripted bot clients against a server (load test)",
}


def _lattice(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "lattice_cli", *args], capture_output=True, text=True, timeout=120
    )


def test_help_lists_every_command_with_its_help():
    result = _lattice("--help")
    assert result.returncode == 0, result.stderr
    listed = {}
    lines = result.stdout.splitlines()
    for i, line in enumerate(lines):
        words = line.split(maxsplit=1)
        if line.startswith("    ") and not line.startswith("     ") and words[0] in HELP:
            # argparse puts the help of a long name on the next line
            listed[words[0]] = words[1] if len(words) > 1 else lines[i + 1].strip()
    assert listed == HELP
    assert set(commands()) == set(HELP)


@pytest.mark.parametrize("name", sorted(HELP))
def test_each_command_has_working_help(name, capsys):
    with pytest.raises(SystemExit) as info:
        main([name, "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: lattice {name} ")
    # reconstruct and slices set a longer description of their own
    assert HELP[name] in " ".join(out.split()) or name in ("reconstruct", "slices")


@pytest.mark.parametrize(
    ("name", "foreign"),
    [
        ("info", ("session", "clients", "replay", "lattice_core.demo", "lattice_core.convert")),
        ("serve", ("clients", "replay")),
        ("record", ("clients",)),
    ],
)
def test_a_command_imports_only_its_own_package(name, foreign):
    """Commands are resolved lazily: building ``lattice info``'s parser imports no other
    package's module (nor lattice_core's converter or demo)."""
    code = (
        f"import sys; from lattice_cli import build_parser; build_parser({name!r}); "
        "print(' '.join(sys.modules))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert [m for m in result.stdout.split() if m.split(".")[0] in foreign or m in foreign] == []


def test_an_unknown_command_lists_the_commands(capsys):
    with pytest.raises(SystemExit) as info:
        build_parser("frobnicate").parse_args(["frobnicate"])
    assert info.value.code == 2
    assert "invalid choice: 'frobnicate'" in capsys.readouterr().err


def test_module_entry_point_reports_errors_without_traceback(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "lattice_cli", "info", str(tmp_path / "nope.off")],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2
    assert result.stderr.startswith("lattice: error: ") and "Traceback" not in result.stderr
