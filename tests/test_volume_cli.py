"""``lattice reconstruct`` and ``lattice slices``: outputs, progress, errors, privacy."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lattice_cli import main
from lattice_core.io import read_mesh
from lattice_core.volume import head_phantom
from lattice_core.volume.phantom import SKIN_LEVEL
from tests.test_volume_readers import PHI, assert_no_phi, write_series


@pytest.fixture(scope="module")
def phantom_npy(tmp_path_factory):
    volume, geometry = head_phantom((40, 48, 48), field_of_view=(200.0, 240.0, 240.0))
    path = tmp_path_factory.mktemp("cli") / "head.npy"
    np.save(path, np.asarray(volume.data))
    return path, volume, geometry


def spacing_arg(volume) -> str:
    return ",".join(str(s) for s in volume.spacing)


def test_reconstruct_dense_surface_with_json_and_progress(phantom_npy, tmp_path, capsys):
    path, volume, _ = phantom_npy
    dense = tmp_path / "skin.ply"
    code = main(["reconstruct", str(path), "--spacing", spacing_arg(volume), "--modality",
                 "CT", "--preset", "skin", "--fill-cavities", "--dense", str(dense),
                 "--json"])  # fmt: skip
    out = capsys.readouterr()
    assert code == 0, out.err
    record = json.loads(out.out)
    assert record["volume"]["shape"] == [40, 48, 48] and record["volume"]["modality"] == "CT"
    assert record["surface"]["method"] == "marching_cubes"
    assert record["surface"]["level"] == -400.0
    assert record["surface"]["mesh"]["closed"]
    mesh = read_mesh(dense)
    assert mesh.n_faces == record["surface"]["mesh"]["faces"]
    # --json keeps stderr quiet; without it the steps report progress there.
    assert out.err == ""
    main(["reconstruct", str(path), "--spacing", spacing_arg(volume), "--threshold",
          str(SKIN_LEVEL), "--dense", str(dense)])  # fmt: skip
    out = capsys.readouterr()
    assert "reconstruct: marching cubes 100%" in out.err
    assert "closed=True" in out.out


@pytest.mark.slow
def test_reconstruct_writes_a_lattice_file(phantom_npy, tmp_path, capsys):
    from lattice_core.codec import decode_with_info

    path, volume, geometry = phantom_npy
    lat = tmp_path / "skin.lat"
    code = main(["reconstruct", str(path), "--spacing", spacing_arg(volume), "--threshold",
                 str(SKIN_LEVEL), "--fill-cavities", "-o", str(lat), "--faces", "200",
                 "--json"])  # fmt: skip
    out = capsys.readouterr()
    assert code == 0, out.err
    record = json.loads(out.out)
    assert record["bytes"] == lat.stat().st_size
    mesh, info = decode_with_info(lat.read_bytes())
    assert info.metadata["source_format"] == "npy" and info.metadata["iso_level"] == SKIN_LEVEL
    assert record["conversion"]["lattice_faces"] == mesh.n_faces
    # .npy carries no origin: its world is the phantom's shifted by the phantom's origin. The
    # control mesh sits around the skin ellipsoid (its rounded surface is checked elsewhere).
    assert np.abs(geometry.distance("skin", mesh.vertices + volume.origin)).max() < 20.0


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--threshold", "0", "--dense", "x.ply", "--seed", "900,0,0"], "outside the volume"),
        (["--preset", "bone", "--dense", "x.ply"], "modality is unknown"),
        (["--threshold", "0"], "give -o OUT.lat, --dense DENSE.ply, or both"),
    ],
    ids=["seed", "modality", "no-output"],
)
def test_reconstruct_errors_exit_2(phantom_npy, tmp_path, capsys, extra, message, monkeypatch):
    path, volume, _ = phantom_npy
    monkeypatch.chdir(tmp_path)
    code = main(["reconstruct", str(path), "--spacing", spacing_arg(volume), *extra])
    assert code == 2
    assert message in capsys.readouterr().err


def test_reconstruct_needs_one_source_of_the_surface(phantom_npy, capsys):
    path, _, _ = phantom_npy
    with pytest.raises(SystemExit) as exit_info:
        main(["reconstruct", str(path), "--threshold", "1", "--preset", "bone", "--dense", "x.ply"])
    assert exit_info.value.code == 2
    assert "not allowed with argument" in capsys.readouterr().err


def test_slices_cli_writes_png_and_placement(phantom_npy, tmp_path, capsys):
    path, volume, _ = phantom_npy
    png = tmp_path / "axial.png"
    code = main(["slices", str(path), "--spacing", spacing_arg(volume), "--axis", "z",
                 "--index", "20", "-o", str(png), "--window", "40,400"])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    record = json.loads(png.with_suffix(".json").read_text())
    assert record["index"] == 20 and record["window"] == {"center": 40.0, "width": 400.0}
    # .npy volumes start at the world origin: slice 20 lies at 20 spacings.
    np.testing.assert_allclose(record["pixel_to_world"][2][3], 20 * volume.spacing[2])
    code = main(["slices", str(path), "--spacing", spacing_arg(volume), "--index", "99",
                 "-o", str(png)])  # fmt: skip
    assert code == 2 and "index=99 is outside 0..47" in capsys.readouterr().err


def test_no_patient_data_reaches_cli_output(tmp_path, capsys):
    rng = np.random.default_rng(3)
    hu = np.full((24, 24, 8), -1000.0, np.float32)
    hu[6:18, 6:18, 2:6] = 40.0 + rng.normal(0, 5, (12, 12, 4)).round()
    write_series(tmp_path / "ct", hu, order=[4, 2, 7, 0, 5, 1, 6, 3])
    code = main(["reconstruct", str(tmp_path / "ct"), "--preset", "skin",
                 "--dense", str(tmp_path / "s.ply")])  # fmt: skip
    first = capsys.readouterr()
    code2 = main(["reconstruct", str(tmp_path / "ct"), "--preset", "skin", "--json",
                  "--dense", str(tmp_path / "s.ply")])  # fmt: skip
    second = capsys.readouterr()
    code3 = main(["slices", str(tmp_path / "ct"), "--index", "3", "-o", str(tmp_path / "s.png"),
                  "--json"])  # fmt: skip
    third = capsys.readouterr()
    assert (code, code2, code3) == (0, 0, 0), first.err + second.err + third.err
    assert_no_phi(first.out, first.err, second.out, second.err, third.out, third.err,
                  (tmp_path / "s.json").read_text())  # fmt: skip
    assert PHI["PatientID"] not in (tmp_path / "s.ply").read_bytes().decode("latin-1")
