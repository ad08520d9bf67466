"""The JavaScript port against the Python core: golden vectors checked under Node and in Chromium.

The vectors are written during the run from the current core (it is the reference), for every
model of :func:`tests.web_support.golden_models` at n = 1..6: positions and normals within 1e-6
of the bounding-box diagonal, indices equal (welded and split); and the scene port's canonical
hash after every op of a sequence of server records (session/scene.py is the reference); and
the .lat decoder on the frozen tests/golden/v1 vectors plus fresh encodings of this run.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from lattice_testkit.web import WEB, node_executable, static_server
from tests.web_support import (
    GOLDEN_LEVELS,
    write_lat_golden,
    write_scene_golden,
    write_surface_golden,
)

FROZEN_LAT = Path(__file__).resolve().parent / "golden" / "v1"


@pytest.fixture(scope="module")
def golden_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("web_golden")
    write_surface_golden(out)
    write_scene_golden(out)
    write_lat_golden(out / "lat")
    return out


def test_golden_manifest_covers_the_zoo(golden_dir):
    manifest = json.loads((golden_dir / "manifest.json").read_text())
    names = {m["name"] for m in manifest["models"]}
    assert {"cube", "open_grid", "icosahedron_dart", "mixed_weights", "demo"} <= names
    for model in manifest["models"]:
        assert [level["n"] for level in model["levels"]] == list(GOLDEN_LEVELS)
        assert all(level["n_triangles"] > 0 for level in model["levels"])


@pytest.mark.slow
def test_node_port_matches_golden(golden_dir):
    node = node_executable()
    if node is None:
        pytest.skip("node is not installed: the JavaScript port cannot run")
    tests = sorted(str(p.relative_to(WEB)) for p in (WEB / "test").glob("*.test.js"))
    run = subprocess.run(
        [node, "--test", *tests],
        cwd=WEB,
        env={**os.environ, "LATTICE_WEB_GOLDEN": str(golden_dir)},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    counts = dict(re.findall(r"^# (pass|fail|skipped) (\d+)$", run.stdout, re.M))
    assert counts.get("fail") == "0" and counts.get("skipped") == "0", counts
    manifest = json.loads((golden_dir / "manifest.json").read_text())
    for model in manifest["models"]:
        assert re.search(rf"^ +ok \d+ - {re.escape(model['name'])}$", run.stdout, re.M), model[
            "name"
        ]


@pytest.mark.slow
@pytest.mark.browser
@pytest.mark.asyncio(loop_scope="session")
async def test_chromium_port_matches_golden(browser, golden_dir):
    frozen = golden_dir / "frozen"
    frozen.mkdir(exist_ok=True)
    names = sorted(p.stem for p in FROZEN_LAT.glob("*.lat"))
    for name in names:
        for suffix in (".lat", ".json"):
            shutil.copy(FROZEN_LAT / f"{name}{suffix}", frozen / f"{name}{suffix}")
    (frozen / "index.json").write_text(json.dumps(names))
    async with static_server({"/golden": golden_dir, "/": WEB}) as base:
        page = await browser.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        try:
            await page.goto(f"{base}/test/golden.html?golden=/golden/")
            await page.wait_for_function("window.goldenResult !== undefined", timeout=120_000)
            result = await page.evaluate("window.goldenResult")
        finally:
            await page.close()
    manifest = json.loads((golden_dir / "manifest.json").read_text())
    assert errors == []
    assert result["failures"] == []
    assert result["models"] == len(manifest["models"])
    assert result["lat"] == len(names) + len(
        json.loads((golden_dir / "lat" / "index.json").read_text())
    )
    assert result["worstPosition"] <= 1e-6 and result["worstNormal"] <= 1e-6


def test_jsdoc_types_check():
    """`tsc --checkJs` over the client's sources and tests (style guideline 14)."""
    tsc = WEB / "node_modules" / ".bin" / "tsc"
    if node_executable() is None or not tsc.exists():
        pytest.skip("node or clients/web/node_modules is missing: run `npm ci` in clients/web")
    run = subprocess.run(
        [str(tsc), "-p", "jsconfig.json"], cwd=WEB, capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
