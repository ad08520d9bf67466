"""Shared pieces of the web-client tests: golden vectors, node, the chromium fixture (the browser
settings and the static server are in lattice_testkit.web, which bench/web.py uses too).

The Python core is the reference: :func:`write_surface_golden` rounds and tessellates a zoo of
models and writes, per model and tessellation number, the arrays the JavaScript port must
reproduce (``clients/web/test/golden-check.js`` reads them, under Node and in Chromium).

Layout of a golden folder::

    manifest.json   {"format": 1, "models": [{"name", "diagonal", "n_patches", "input",
                     "vertex_points", "samples", "levels": [{"n", "n_triangles",
                     "ill_conditioned_normals", "arrays": {name: {"file", "dtype",
                     "shape"}}}]}]}
    NAME_nN_ARRAY.bin   little-endian raw arrays (dtype "f8" or "i4")

``input`` holds the mesh exactly (floats survive JSON), ``samples`` some (patch, u, v) with the
expected evaluate() points and normals.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import pytest_asyncio

import lattice_core as lc
from lattice_core.demo import demo_model
from lattice_testkit import shapes
from lattice_testkit.web import CHROMIUM, CHROMIUM_ARGS

GOLDEN_LEVELS = range(1, 7)
GOLDEN_FORMAT = 1


# -- the model zoo ---------------------------------------------------------------------------
def _dart_icosahedron() -> lc.LatticeMesh:
    """Icosahedron with a crease chain 11 - 0 - 5 that ends inside the surface at both ends."""
    ico = shapes.icosahedron()
    return ico.with_weights(edge_weights={(11, 0): 0.0, (0, 5): 0.0})


def _mixed_weights() -> lc.LatticeMesh:
    """Jittered cube with partial vertex and edge weights, a crease and a sharp corner."""
    cube = shapes.jittered(shapes.cube(), amount=0.05, seed=11)
    return cube.with_weights(
        vertex_weights=[1.0, 0.5, 0.0, 1.0, 0.25, 1.0, 0.75, 1.0],
        edge_weights={(0, 1): 0.5, (1, 3): 0.0, (4, 5): 0.25, (5, 7): 0.0, (3, 7): 0.0},
    )


def _creased_prism() -> lc.LatticeMesh:
    """Pentagonal prism, bottom rim sharp, top rim half-sharp."""
    prism = shapes.prism(5)
    bottom = {(i, (i + 1) % 5): 0.0 for i in range(5)}
    top = {(5 + i, 5 + (i + 1) % 5): 0.5 for i in range(5)}
    return prism.with_weights(edge_weights={**bottom, **top})


def _weighted_grid() -> lc.LatticeMesh:
    grid = shapes.open_grid(7, 6)
    return grid.with_weights(vertex_weights=np.linspace(0.3, 1.0, grid.n_vertices))


def golden_models() -> dict[str, Callable[[], lc.LatticeMesh]]:
    """Named models of the web golden vectors (spot only when ../shared/data is present)."""
    models: dict[str, Callable[[], lc.LatticeMesh]] = {
        "cube": shapes.cube,
        "pentagonal_prism": lambda: shapes.prism(5),
        "creased_prism": _creased_prism,
        "open_grid": _weighted_grid,
        "open_box": shapes.open_box,
        "icosahedron_dart": _dart_icosahedron,
        "mixed_weights": _mixed_weights,
        "demo": demo_model,
    }
    from tests.conftest import SHARED_DATA  # lazily: conftest imports this module

    spot = SHARED_DATA / "meshes" / "spot_control_mesh.obj"
    if spot.exists():
        models["spot_control_mesh"] = lambda: lc.load(spot)
    return models


def mesh_input(mesh: lc.LatticeMesh) -> dict:
    """The mesh as JSON-ready lists (edge weights aligned with the sorted edges)."""
    top = mesh.topology
    return {
        "vertices": mesh.vertices.ravel().tolist(),
        "offsets": top.offsets.tolist(),
        "indices": top.indices.tolist(),
        "vertex_weights": mesh.vertex_weights.tolist(),
        "edge_weights": mesh.edge_weights.tolist(),
    }


def _write_array(out: Path, name: str, array: np.ndarray, dtype: str) -> dict:
    data = np.ascontiguousarray(array, dtype="<" + dtype)
    (out / name).write_bytes(data.tobytes())
    return {"file": name, "dtype": dtype, "shape": list(data.shape)}


def write_surface_golden(
    out: Path, models: dict[str, Callable[[], lc.LatticeMesh]] | None = None
) -> dict:
    """Write the golden vectors of every model at n = 1..6 into ``out``; returns the manifest."""
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(20261214)
    entries = []
    for name, make in (models or golden_models()).items():
        mesh = make()
        surface = lc.round_mesh(mesh)
        count = 64
        patch = rng.integers(0, surface.n_patches, count)
        u = rng.uniform(0, 1, count)
        v = rng.uniform(0, 1, count)
        u[:8], v[:8] = [0, 1, 0, 1, 0.5, 0, 1, 0.25], [0, 0, 1, 1, 0, 0.5, 0.5, 1]
        points, normals = surface.evaluate(patch, u, v)
        levels = []
        for n in GOLDEN_LEVELS:
            tri = surface.tessellate(n)
            prefix = f"{name}_n{n}_"
            arrays = {
                "vertices": _write_array(out, prefix + "vertices.bin", tri.vertices, "f8"),
                "normals": _write_array(out, prefix + "normals.bin", tri.normals, "f8"),
                "faces": _write_array(out, prefix + "faces.bin", tri.faces, "i4"),
                "split_vertices": _write_array(
                    out, prefix + "split_vertices.bin", tri.split_vertices, "i4"
                ),
                "split_faces": _write_array(out, prefix + "split_faces.bin", tri.split_faces, "i4"),
                "split_normals": _write_array(
                    out, prefix + "split_normals.bin", tri.split_normals, "f8"
                ),
            }
            levels.append({"n": n, "n_triangles": tri.n_triangles, "arrays": arrays})
        entries.append(
            {
                "name": name,
                "diagonal": mesh.diagonal,
                "n_patches": surface.n_patches,
                "input": mesh_input(mesh),
                "vertex_points": surface.vertex_points.ravel().tolist(),
                "samples": {
                    "patch": patch.tolist(),
                    "u": u.tolist(),
                    "v": v.tolist(),
                    "points": points.ravel().tolist(),
                    "normals": normals.ravel().tolist(),
                },
                "levels": levels,
            }
        )
    manifest = {"format": GOLDEN_FORMAT, "models": entries}
    (out / "manifest.json").write_text(json.dumps(manifest))
    return manifest


# -- browser and static serving --------------------------------------------------------------
@pytest_asyncio.fixture(scope="session", loop_scope="session")
async def browser():
    """One headless Debian Chromium for every browser test of the run (see environment.md)."""
    if not Path(CHROMIUM).exists():
        pytest.skip(f"chromium not found at {CHROMIUM} (set CHROMIUM_PATH)")
    from playwright.async_api import async_playwright

    async with async_playwright() as playwright:
        instance = await playwright.chromium.launch(
            executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS
        )
        try:
            yield instance
        finally:
            await instance.close()


# -- scene golden ------------------------------------------------------------------------------
def _scene_ops() -> list[dict]:
    """Bare ops touching every op type, map/str sizes past msgpack's fix forms, and odd text."""
    model = "ab" * 32
    info = {"n_vertices": 8, "n_edges": 12, "n_patches": 24}
    ops: list[dict] = [
        {"type": "participant.join", "participant": "p-host", "name": "Dr. Host", "role": "host"},
        {"type": "participant.join", "participant": "p-view", "name": "Viewer ü", "role": "viewer"},
        {"type": "node.add", "node": "skull", "model": model, "name": "Skull", "model_info": info},
        {
            "type": "node.add",
            "node": "jaw",
            "model": model,
            "name": "J" * 40,
            "parent": "skull",
            "opacity": 0.5,
            "color": [1, 0, 0.25],
            "model_info": info,
        },
        {
            "type": "node.transform",
            "node": "jaw",
            "transform": [2, 0, 0, 1.5, 0, 2, 0, -3, 0, 0, 2, 0.25, 0, 0, 0, 1],
        },
        {"type": "node.opacity", "node": "skull", "opacity": 1},
        {"type": "node.visibility", "node": "jaw", "visible": False},
        {"type": "node.color", "node": "skull", "color": [0.1, 0.2, 0.3]},
        {
            "type": "lattice.move",
            "node": "skull",
            "indices": [3, 1],
            "positions": [[1, 2, 3], [-0.5, 0.25, 1e-9]],
        },
        {
            "type": "lattice.weights",
            "node": "skull",
            "target": "vertex",
            "indices": [0, 7],
            "weights": [0, 0.5],
        },
        {
            "type": "lattice.weights",
            "node": "jaw",
            "target": "edge",
            "indices": [11],
            "weights": [0.25],
        },
        {
            "type": "track.add",
            "track": "open",
            "node": "jaw",
            "times": [0, 1.5, 3],
            "poses": [
                [0, 0, 0, 1, 0, 0, 0],
                [0, -1, 0, 0.7071067811865476, 0.7071067811865476, 0, 0],
                [1, 1, 1, 0, 0, 1, 0],
            ],
        },
        {"type": "playback.play", "loop": True},
        {"type": "playback.rate", "rate": 2},
        {"type": "playback.seek", "position": 0.75},
        {"type": "playback.pause"},
        {
            "type": "annotation.add",
            "annotation": "a0",
            "anchor": ["skull", 5, 0.25, 1],
            "text": "<img src=x onerror=alert(1)>",
        },
        {"type": "annotation.edit", "annotation": "a0", "text": "x" * 300},
        {"type": "annotation.edit", "annotation": "a0", "anchor": ["jaw", 23, 0, 0.5]},
        {
            "type": "incision.add",
            "incision": "cut",
            "node": "skull",
            "points": [[0, 0.1, 0.2], [1, 0.5, 0.5], [2, 1, 0]],
            "closed": True,
        },
        {
            "type": "incision.add",
            "incision": "cut2",
            "node": "jaw",
            "points": [[4, 0, 0], [5, 1, 1]],
        },
        {"type": "incision.remove", "incision": "cut2"},
        {"type": "chat.post", "text": "hello 🦴 — ça va?"},
        {"type": "role.grant", "participant": "p-view", "role": "editor"},
        {"type": "role.revoke", "participant": "p-view"},
    ]
    ops += [
        {
            "type": "annotation.add",
            "annotation": f"n{k:02d}",
            "anchor": ["skull", k, 0.5, 0.5],
            "text": f"note {k}",
        }
        for k in range(18)
    ]
    ops += [
        {"type": "annotation.remove", "annotation": "n03"},
        {"type": "participant.kick", "participant": "p-view"},
        {"type": "participant.join", "participant": "p-two", "name": "Two", "role": "presenter"},
        {"type": "participant.leave", "participant": "p-two"},
        {"type": "participant.join", "participant": "p-two", "name": "Two again", "role": "viewer"},
        {"type": "track.remove", "track": "open"},
        {"type": "node.remove", "node": "jaw"},
    ]
    return ops  # fmt: skip


def write_scene_golden(out: Path) -> list[dict]:
    """Stamped records (msgpack hex) of :func:`_scene_ops` with the scene hash after each one,
    plus the final canonical scene bytes; written to ``out/scene.json``."""
    import msgpack

    from session import ops as ops_mod
    from session.scene import EMPTY_SCENE, apply_validated, encode_scene, scene_hash

    scene = EMPTY_SCENE
    steps = []
    ts = 1000.0
    for seq, bare in enumerate(_scene_ops(), start=1):
        ts += 0.125
        info = bare.pop("model_info", None)
        op = ops_mod.validate(bare, stamped=False)
        record = dict(op)
        if info is not None:
            record["model_info"] = info
        if op["type"].startswith("playback."):
            record["at"] = ts + (0.15 if op["type"] == "playback.play" else 0.0)
        by = ops_mod.SERVER_AUTHOR if op["type"].startswith("participant.") else "p-host"
        record.update(seq=seq, ts=ts, by=by, client="c1", cseq=seq)
        record = ops_mod.validate(record, stamped=True)
        scene = apply_validated(scene, record)
        steps.append(
            {"record": msgpack.packb(record, use_bin_type=True).hex(), "hash": scene_hash(scene)}
        )
    golden = {"steps": steps, "snapshot": encode_scene(scene).hex()}
    (out / "scene.json").write_text(json.dumps(golden))
    return steps


# -- fresh .lat encodings ----------------------------------------------------------------------
def lat_cases() -> dict[str, tuple[lc.LatticeMesh, dict]]:
    """Meshes and encode options covering every flag, on the golden models and a few extras."""
    rng = np.random.default_rng(5)
    big = shapes.jittered(shapes.icosphere(2), amount=0.02, seed=3)
    big = big.with_weights(
        vertex_weights=np.round(rng.uniform(0, 1, big.n_vertices), 3),
        edge_weights=np.where(rng.uniform(0, 1, big.n_edges) < 0.2, 0.0, 1.0),
    )
    cases = {f"{name}_q12": (make(), {}) for name, make in golden_models().items()}
    cases.update(
        {
            "demo_lossless_reordered": (demo_model(), {"lossless": True}),
            "demo_tolerance_canonical": (demo_model(), {"tolerance": 0.01, "reorder": True}),
            "icosphere_weights_q16_meta": (
                big,
                {"position_bits": 16, "units": "cm", "metadata": {"n": 2**60, "pi": 3.25}},
            ),
            "mixed_lossless": (_mixed_weights(), {"lossless": True, "metadata": {"z": "ü"}}),
            "far_coordinates_f64_grid": (
                shapes.cube().with_vertices(shapes.cube().vertices * 1e39),
                {"position_bits": 10},
            ),
        }
    )
    return cases


def write_lat_golden(out: Path) -> list[str]:
    """Encode :func:`lat_cases` with the Python codec into ``out`` (NAME.lat + NAME.json with
    the decoded values the JS decoder must reproduce exactly); returns the names."""
    from lattice_core import codec

    out.mkdir(parents=True, exist_ok=True)
    for name, (mesh, options) in lat_cases().items():
        data = codec.encode(mesh, **options)
        decoded, info = codec.decode_with_info(data)
        (out / f"{name}.lat").write_bytes(data)
        expected = {
            "vertices": decoded.vertices.tolist(),
            "faces": [f.tolist() for f in decoded.faces],
            "vertex_weights": decoded.vertex_weights.tolist(),
            "edges": decoded.edges.tolist(),
            "edge_weights": decoded.edge_weights.tolist(),
            "units": info.units,
            "metadata": {k: (str(v) if isinstance(v, int) and abs(v) > 2**53 else v)
                         for k, v in info.metadata.items()},
            "position_bits": info.position_bits,
            "lossless": info.lossless,
        }  # fmt: skip
        (out / f"{name}.json").write_text(json.dumps({"name": name, "decoded": expected}))
    names = list(lat_cases())
    (out / "index.json").write_text(json.dumps(names))
    return names
