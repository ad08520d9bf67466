"""The JavaScript port against the Python core, through the frozen v1 golden vectors.

tests/golden/make_golden.py wrote them once from the core: the surface zoo rounded and
tessellated (tests/golden/v1/surfaces), stamped records of every op type with the scene hash
after each (v1/scene) and .lat streams (v1, v1/lat). Here the core must still reproduce them
(a change to what it computes needs a v2 folder, never rewritten v1 vectors), and the port must
too: ``npm test`` under Node (it needs nothing else), the same checks in Chromium, and
``tsc --checkJs``. Positions and normals agree within 1e-6 of the diagonal, indices exactly.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import re
import subprocess
from pathlib import Path

import msgpack
import numpy as np
import pytest

import lattice_core as lc
from lattice_core import codec
from lattice_testkit.web import WEB, node_executable, static_server

FROZEN = Path(__file__).resolve().parent / "golden" / "v1"
SURFACES = FROZEN / "surfaces"
MANIFEST = json.loads((SURFACES / "manifest.json").read_text())
MODELS = {model["name"]: model for model in MANIFEST["models"]}
# Float32 storage adds at most 2**-24 of a coordinate to the core's own round-off.
TOLERANCE = MANIFEST["tolerance"]


def _lat_names() -> list[str]:
    """Every frozen .lat stream, as a path relative to v1 without the suffix."""
    return sorted(str(p.relative_to(FROZEN).with_suffix("")) for p in FROZEN.rglob("*.lat"))


def test_golden_manifest_covers_the_zoo():
    assert MANIFEST["format"] == 1
    assert {"cube", "open_grid", "icosahedron_dart", "mixed_weights", "demo"} <= set(MODELS)
    for model in MODELS.values():
        assert [level["n"] for level in model["levels"]][:2] == [1, 2], model["name"]
        assert all(level["n_triangles"] > 0 for level in model["levels"])


def _digest(array: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(array, dtype="<i4").tobytes()).hexdigest()


@pytest.mark.parametrize("name", sorted(MODELS))
def test_core_still_reproduces_the_frozen_surface(name):
    model = MODELS[name]
    source = model["input"]
    offsets, indices = np.array(source["offsets"]), np.array(source["indices"])
    mesh = lc.LatticeMesh(
        np.array(source["vertices"]).reshape(-1, 3),
        (offsets, indices),
        source["vertex_weights"],
    ).with_weights(edge_weights=source["edge_weights"])
    surface = lc.round_mesh(mesh)
    scale = model["diagonal"]
    assert surface.n_patches == model["n_patches"]
    vertex_points = np.array(model["vertex_points"]).reshape(-1, 3)
    assert np.abs(surface.vertex_points - vertex_points).max() <= TOLERANCE * scale
    s = model["samples"]
    points, normals = surface.evaluate(np.array(s["patch"]), np.array(s["u"]), np.array(s["v"]))
    assert np.abs(points.ravel() - s["points"]).max() <= TOLERANCE * scale
    assert np.abs(normals.ravel() - s["normals"]).max() <= TOLERANCE
    floats = np.frombuffer(gzip.decompress((SURFACES / model["file"]).read_bytes()), "<f4")
    for level in model["levels"]:
        tri = surface.tessellate(level["n"])
        where = f"{name} n={level['n']}"
        assert tri.n_triangles == level["n_triangles"], where
        for array in ("faces", "split_vertices", "split_faces"):
            assert _digest(getattr(tri, array)) == level["sha256"][array], f"{where} {array}"
        for array, relative in (("vertices", True), ("normals", False), ("split_normals", False)):
            offset, count = level["floats"][array]
            want = floats[offset : offset + count].astype(np.float64)
            got = getattr(tri, array).ravel()
            assert got.shape == want.shape, f"{where} {array}"
            assert np.abs(got - want).max() <= TOLERANCE * (scale if relative else 1), where


def test_server_still_reproduces_the_frozen_scene_hashes():
    from session.scene import EMPTY_SCENE, apply, encode_scene, scene_hash

    golden = json.loads((FROZEN / "scene" / "scene.json").read_text())
    scene = EMPTY_SCENE
    types = set()
    for k, step in enumerate(golden["steps"]):
        record = msgpack.unpackb(bytes.fromhex(step["record"]), raw=False)
        types.add(record["type"])
        scene = apply(scene, record)
        assert scene_hash(scene) == step["hash"], f"after record {k} ({record['type']})"
    assert encode_scene(scene).hex() == golden["snapshot"]
    assert len(types) >= 20  # every op type of the v1 protocol


@pytest.mark.parametrize("name", [n for n in _lat_names() if n.startswith("lat/")])
def test_core_still_decodes_the_frozen_streams(name):
    """The streams of v1/lat (those of v1 itself are tests/test_codec.py's)."""
    want = json.loads((FROZEN / f"{name}.json").read_text())["decoded"]
    mesh, info = codec.decode_with_info((FROZEN / f"{name}.lat").read_bytes())
    assert mesh.vertices.tolist() == want["vertices"]
    assert [f.tolist() for f in mesh.faces] == want["faces"]
    assert mesh.vertex_weights.tolist() == want["vertex_weights"]
    assert mesh.edges.tolist() == want["edges"]
    assert mesh.edge_weights.tolist() == want["edge_weights"]
    metadata = {k: str(v) if isinstance(v, int) and abs(v) > 2**53 else v
                for k, v in info.metadata.items()}  # fmt: skip
    assert (info.units, metadata, info.lossless) == (
        want["units"],
        want["metadata"],
        want["lossless"],
    )
    assert info.position_bits == want["position_bits"]


def test_node_port_matches_golden():
    """``npm test``: every parity test runs on the frozen vectors, none skipped."""
    node = node_executable()
    if node is None:
        pytest.skip("node is not installed: the JavaScript port cannot run")
    tests = sorted(str(p.relative_to(WEB)) for p in (WEB / "test").glob("*.test.js"))
    run = subprocess.run(
        [node, "--test", *tests], cwd=WEB, capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    counts = dict(re.findall(r"^# (pass|fail|skipped) (\d+)$", run.stdout, re.M))
    assert counts.get("fail") == "0" and counts.get("skipped") == "0", counts
    for name in MODELS:
        assert re.search(rf"^ +ok \d+ - {re.escape(name)}$", run.stdout, re.M), name


@pytest.mark.slow
@pytest.mark.browser
@pytest.mark.asyncio(loop_scope="session")
async def test_chromium_port_matches_golden(browser):
    names = _lat_names()
    async with static_server({"/golden": FROZEN, "/": WEB}) as base:
        page = await browser.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        try:
            await page.goto(f"{base}/test/golden.html?golden=/golden/&lat={','.join(names)}")
            await page.wait_for_function("window.goldenResult !== undefined", timeout=120_000)
            result = await page.evaluate("window.goldenResult")
        finally:
            await page.close()
    assert errors == []
    assert result["failures"] == []
    assert result["models"] == len(MODELS)
    assert result["lat"] == len(names) >= 15
    assert result["worstPosition"] <= TOLERANCE and result["worstNormal"] <= TOLERANCE


def test_jsdoc_types_check():
    """`tsc --checkJs` over the client's sources and tests (style guideline 14)."""
    tsc = WEB / "node_modules" / ".bin" / "tsc"
    if node_executable() is None or not tsc.exists():
        pytest.skip("node or clients/web/node_modules is missing: run `npm ci` in clients/web")
    run = subprocess.run(
        [str(tsc), "-p", "jsconfig.json"], cwd=WEB, capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
