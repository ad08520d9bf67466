"""The demo scenes (scenes/): their assets, each scene built on a server, ``lattice demo`` and
``lattice serve --demo`` from the command line, and the assets rebuilt from ../shared/data."""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import scenes
from lattice_core.codec import decode
from lattice_core.volume import read_volume
from scenes.build_assets import ASSETS, BUILDERS, LICENSES
from scenes.stage import build_scene
from session.optypes.volumes import volumes
from tests.server_support import serve

REPO = Path(__file__).resolve().parents[1]


# -- the assets ---------------------------------------------------------------------------------


def test_every_asset_is_small_listed_and_licensed():
    manifest = json.loads((ASSETS / "MANIFEST.json").read_text())
    notice = (ASSETS / "NOTICE.md").read_text()
    assert sorted(manifest) == sorted(BUILDERS)
    for name, entry in manifest.items():
        data = (ASSETS / name).read_bytes()
        assert hashlib.sha256(data).hexdigest() == entry["sha256"], name
        assert len(data) == entry["bytes"]
        assert (ASSETS / "licenses" / entry["license"]).is_file(), name
        assert f"`{name}`" in notice, f"NOTICE.md does not name {name}"
        if name.endswith(".lat"):
            assert len(data) < 20_000, f"{name} is {len(data)} bytes: not a coarse lattice"
            decode(data)  # decodes
    # The compressed CT is most of it; the models, tracks and lesson together stay small.
    sizes = {p.name: p.stat().st_size for p in ASSETS.iterdir() if p.is_file()}
    assert sizes.pop("headsq.nrrd") < 350_000
    assert sum(sizes.values()) < 150_000, sizes
    assert sorted(p.name for p in (ASSETS / "licenses").iterdir()) == sorted(LICENSES)


def test_the_volume_asset_keeps_the_scans_samples_with_the_crown_up():
    volume = read_volume(ASSETS / "headsq.nrrd")
    assert volume.shape == (64, 64, 93) and volume.data.dtype == np.int16
    np.testing.assert_allclose(volume.spacing, [3.2, 3.2, 1.5])
    assert volume.affine[2, 2] < 0  # k runs from the crown down: +z is up
    assert np.allclose(volume.index_to_world(np.array([[31.5, 31.5, 46.0]])), 0)  # centred
    assert volume.metadata["space"] == "left-posterior-superior"
    assert int(volume.data.max()) == 3926


def test_the_track_asset_is_the_track_add_op_of_lattice_track_import():
    from session.ops import validate

    op = json.loads((ASSETS / "jaw_hingeopenchew.json").read_text())
    manifest = json.loads((ASSETS / "MANIFEST.json").read_text())["jaw_hingeopenchew.json"]
    track = validate(op, stamped=False)
    assert track["node"] == "mandible" and track["track"] == "hinge_open_chew"
    assert len(track["times"]) == manifest["keyframes"] == 81
    assert track["times"][0] == 0.0 and abs(track["times"][-1] - 0.8) < 1e-9
    assert 0 < manifest["max_orthonormal_correction"] < 0.011


# -- the scenes on a server ---------------------------------------------------------------------


def test_every_listed_scene_that_exists_has_a_title_and_a_builder():
    assert {"ct", "jaw"} <= set(scenes.available())
    for name in scenes.available():
        module = scenes.load(name)
        assert module.TITLE and module.ABOUT and asyncio.iscoroutinefunction(module.build)
    if "lesson" not in scenes.available():
        with pytest.raises(scenes.SceneMissing, match=r"scenes/lesson\.py is missing"):
            scenes.load("lesson")
    with pytest.raises(KeyError, match="'brain' is not one of"):
        scenes.load("brain")


@pytest.mark.asyncio
async def test_the_scenes_are_built_once_with_their_anatomy(tmp_path):
    running = await serve(tmp_path)
    try:
        ct = await build_scene(running.server, "ct")
        jaw = await build_scene(running.server, "jaw")
        scene = (await running.server.room(ct)).committed_scene
        assert set(scene.nodes) == {"skin", "bone"}
        assert scene.nodes["skin"].opacity < 1 and not scene.nodes["bone"].visible
        assert scene.nodes["skin"].color != scene.nodes["bone"].color
        volume = volumes(scene)["ct"]
        assert volume.shape == (64, 64, 93) and dict(volume.presets).keys() == {
            "bone", "brain", "soft_tissue"
        }  # fmt: skip
        assert volume.slices["axial"].shown and volume.slices["sagittal"].shown
        scene = (await running.server.room(jaw)).committed_scene
        assert set(scene.nodes) == {"maxilla", "upper_teeth", "mandible"}
        assert scene.nodes["upper_teeth"].color != scene.nodes["maxilla"].color  # teeth whiter
        assert scene.tracks["hinge_open_chew"].node == "mandible" and scene.playback.loop
        # A later start finds them built and adds nothing.
        heads = [(await running.server.room(s)).committed for s in (ct, jaw)]
        assert [await build_scene(running.server, n) for n in ("ct", "jaw")] == [ct, jaw]
        assert [(await running.server.room(s)).committed for s in (ct, jaw)] == heads
    finally:
        await running.stop()


def _lattice(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "lattice_cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
        check=False,
    )


def test_an_unknown_scene_is_named_and_refused():
    result = _lattice("demo", "--scene", "skull", "--port", "0")
    assert result.returncode == 2
    assert "invalid choice: 'skull'" in result.stderr
    result = _lattice("serve", "--scene", "ct", "--port", "0")
    assert result.returncode == 2 and "--scene needs --demo" in result.stderr


@pytest.mark.asyncio
async def test_lattice_demo_serves_the_scenes_and_prints_their_links(tmp_path):
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "lattice_cli",
        "demo",
        "--scene",
        "all",
        "--port",
        "0",
        "--data",
        str(tmp_path / "data"),
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        cwd=REPO,
    )
    lines: list[str] = []
    try:
        async with asyncio.timeout(120):
            viewers = len(scenes.available())  # each scene's links end with its viewers link
            while sum(line.startswith("  viewers:") for line in lines) < viewers:
                lines.append((await proc.stdout.readline()).decode().rstrip("\n"))
                assert lines[-1] or proc.returncode is None, lines
    finally:
        proc.terminate()
        await proc.wait()
    text = "\n".join(lines)
    for name in scenes.available():
        assert f"{name}: {scenes.load(name).TITLE}" in text, text
    # A host, a presenter and one reusable viewers link per scene.
    assert text.count("/join#token=") == 3 * len(scenes.available())


# -- rebuilding the assets from ../shared/data ----------------------------------------------------


@pytest.mark.realdata
def test_the_volume_and_track_assets_rebuild_to_the_same_bytes(shared_data):
    result = subprocess.run(
        [sys.executable, "-m", "scenes.build_assets", "--check", "--shared", str(shared_data),
         "--only", "headsq.nrrd", "--only", "jaw_hingeopenchew.json",
         "--only", "jaw_landmarks.json"],
        capture_output=True, text=True, timeout=300, cwd=REPO, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.count("same bytes") == 3


@pytest.mark.realdata
@pytest.mark.slow
def test_a_converted_model_rebuilds_to_the_same_bytes(shared_data):
    """One conversion (the mandible, about a minute and a half on two cores) stands for the
    others: the converter is deterministic for a given input and seed. The CT models take
    longer (minutes each); `make assets-check` rebuilds everything."""
    result = subprocess.run(
        [sys.executable, "-m", "scenes.build_assets", "--check", "--shared", str(shared_data),
         "--only", "mandible.lat"],
        capture_output=True, text=True, timeout=1200, cwd=REPO, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    assert "same bytes" in result.stdout
