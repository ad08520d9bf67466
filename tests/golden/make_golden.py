"""Write the frozen v1 golden vectors into tests/golden/v1/ (run once; the output is committed).

The Python core is the reference; the JavaScript port (clients/web, ``npm test`` and
tests/test_web_golden.py) must reproduce these files, and tests check that the core still does.
Four kinds, each written only where it is missing (a kind's files go together):

- ``v1/NAME.lat`` + ``NAME.json``: .lat streams with the encoder input (floats as hex so they are
  exact), the encode options and the decoded result every decoder must reproduce exactly
  (vertices, faces, weights, edges in LatticeMesh.edges order, units, metadata, bits);
- ``v1/lat/NAME.lat`` + ``NAME.json``: more streams, every flag and the surface zoo (metadata
  integers beyond 2**53 as strings, for JSON readers without 64-bit integers);
- ``v1/surfaces/``: the surface zoo rounded and tessellated (layout below);
- ``v1/scene/scene.json``: stamped server records of every op type (msgpack, hex) with the
  scene hash after each one, and the final canonical scene bytes;
- ``v1/parts/NAME.json``: the same for the op types of a scene part added later (``volumes``:
  also the placement of slice images, ``slice_placement``, for a few volume geometries;
  ``motion``: ``track.extend`` and the trails, with every trail's path, ``trail_path``).

Layout of ``v1/surfaces/``::

    manifest.json  {"format": 1, "tolerance": 1e-6, "models": [{"name", "diagonal", "n_patches",
                    "input", "vertex_points", "samples", "file", "levels": [{"n", "n_triangles",
                    "n_vertices", "n_split", "floats": {name: [offset, count]},
                    "sha256": {name: hex}}]}]}
    NAME.f4.gz     gzip of the float32 little-endian arrays of every level, concatenated
                   ("floats" gives each one's offset and length in float32 elements)

``input`` holds the mesh exactly (floats survive JSON), ``samples`` some (patch, u, v) with the
expected evaluate() points and normals (float64). The float arrays of a level are ``vertices``,
``normals`` (welded) and ``split_normals``; the index arrays ``faces``, ``split_vertices`` and
``split_faces`` must be equal and are given by the sha256 of their int32 little-endian bytes.

    .venv/bin/python tests/golden/make_golden.py [--force]

Without --force it refuses to overwrite existing files: a format change needs a new version
folder (v2/), never rewritten v1 vectors.
"""

from __future__ import annotations

import argparse
import gzip
import hashlib
import json
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import lattice_core as lc
from lattice_core import LatticeMesh, codec
from lattice_core.demo import demo_model
from lattice_testkit import shapes
from lattice_testkit.shapes import mixed_polygons, two_components

OUT = Path(__file__).resolve().parent / "v1"
SURFACE_FORMAT = 1
#: Positions agree within this fraction of the bounding-box diagonal, normals within this.
TOLERANCE = 1e-6
#: Tessellation numbers frozen per model: n = 1 (corners only), 2 (one side sample), 3 and 5
#: (inner samples); fewer for the two largest models, to keep the folder small.
LEVELS = {"default": (1, 2, 3, 5), "open_grid": (1, 2, 3), "demo": (1, 2)}


# -- .lat streams ---------------------------------------------------------------------------------
def _creased(mesh: LatticeMesh, every: int, value: float = 0.0) -> LatticeMesh:
    weights = np.ones(mesh.n_edges)
    weights[::every] = value
    return mesh.with_weights(edge_weights=weights)


def cases() -> dict[str, tuple[LatticeMesh, dict]]:
    weighted_mix = mixed_polygons().with_weights(
        vertex_weights=[1, 1, 0.5, 1, 0, 1, 1, 0.75, 1, 0.3],
        edge_weights={(0, 1): 0.0, (4, 7): 0.25, (3, 9): 0.0},
    )
    grid = shapes.open_grid(4, 3)
    grid = grid.with_weights(
        vertex_weights=np.linspace(0.2, 1.0, grid.n_vertices), edge_weights={(0, 1): 0.5}
    )
    return {
        "cube_default": (shapes.cube(), {}),
        "tetrahedron_lossless_metadata": (
            shapes.tetrahedron(),
            {"lossless": True, "metadata": {"name": "tetra", "count": -42, "scale": 0.5}},
        ),
        "mixed_polygons_weights_q10": (
            weighted_mix,
            {"position_bits": 10, "metadata": {"structure": "mandible"}},
        ),
        "torus_creases_q8_canonical": (
            codec.canonical_order(_creased(shapes.torus(6, 4), 5)),
            {"position_bits": 8},
        ),
        "open_grid_lossless_weights": (grid, {"lossless": True, "units": "cm"}),
        "two_components_q16": (two_components(), {"position_bits": 16, "units": "m"}),
        "icosahedron_hole_tolerance": (
            shapes.icosahedron_with_hole(),
            {"tolerance": 1e-3, "reorder": True},
        ),
    }


def _hex(values) -> list:
    return [float(x).hex() for x in values]


def describe(name: str, mesh: LatticeMesh, options: dict) -> dict:
    data = codec.encode(mesh, **options)
    decoded, info = codec.decode_with_info(data)
    changed = np.flatnonzero(mesh.edge_weights != 1)
    return {
        "name": name,
        "bytes": len(data),
        "options": options,
        "input": {
            "vertices": [_hex(row) for row in mesh.vertices],
            "faces": [f.tolist() for f in mesh.faces],
            "vertex_weights": _hex(mesh.vertex_weights),
            "edge_weights": [
                [mesh.edges[e].tolist(), float(mesh.edge_weights[e]).hex()] for e in changed
            ],
        },
        "decoded": {
            "vertices": decoded.vertices.tolist(),
            "faces": [f.tolist() for f in decoded.faces],
            "vertex_weights": decoded.vertex_weights.tolist(),
            "edges": decoded.edges.tolist(),
            "edge_weights": decoded.edge_weights.tolist(),
            "units": info.units,
            "metadata": info.metadata,
            "position_bits": info.position_bits,
            "lossless": info.lossless,
            "bounding_box": info.bounding_box.tolist(),
        },
    }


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
    """Named models of the surface golden vectors: weights, creases, darts, boundaries."""
    return {
        "cube": shapes.cube,
        "pentagonal_prism": lambda: shapes.prism(5),
        "creased_prism": _creased_prism,
        "open_grid": _weighted_grid,
        "open_box": shapes.open_box,
        "icosahedron_dart": _dart_icosahedron,
        "mixed_weights": _mixed_weights,
        "demo": demo_model,
    }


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


def _int_digest(array: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(array, dtype="<i4").tobytes()).hexdigest()


def write_surface_golden(out: Path) -> dict:
    """Write the surface zoo at the LEVELS into ``out``; returns the manifest."""
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(20261214)
    entries = []
    for name, make in golden_models().items():
        mesh = make()
        surface = lc.round_mesh(mesh)
        count = 32
        patch = rng.integers(0, surface.n_patches, count)
        u = rng.uniform(0, 1, count)
        v = rng.uniform(0, 1, count)
        u[:8], v[:8] = [0, 1, 0, 1, 0.5, 0, 1, 0.25], [0, 0, 1, 1, 0, 0.5, 0.5, 1]
        points, normals = surface.evaluate(patch, u, v)
        chunks: list[np.ndarray] = []
        offset = 0
        levels = []
        for n in LEVELS.get(name, LEVELS["default"]):
            tri = surface.tessellate(n)
            floats = {}
            for array, values in (
                ("vertices", tri.vertices),
                ("normals", tri.normals),
                ("split_normals", tri.split_normals),
            ):
                chunks.append(np.ascontiguousarray(values, dtype="<f4").ravel())
                floats[array] = [offset, chunks[-1].size]
                offset += chunks[-1].size
            levels.append(
                {
                    "n": n,
                    "n_triangles": tri.n_triangles,
                    "n_vertices": len(tri.vertices),
                    "n_split": len(tri.split_vertices),
                    "floats": floats,
                    "sha256": {
                        "faces": _int_digest(tri.faces),
                        "split_vertices": _int_digest(tri.split_vertices),
                        "split_faces": _int_digest(tri.split_faces),
                    },
                }
            )
        file = f"{name}.f4.gz"
        (out / file).write_bytes(gzip.compress(np.concatenate(chunks).tobytes(), 9, mtime=0))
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
                "file": file,
                "levels": levels,
            }
        )
    manifest = {"format": SURFACE_FORMAT, "tolerance": TOLERANCE, "models": entries}
    (out / "manifest.json").write_text(json.dumps(manifest) + "\n")
    return manifest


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
    out.mkdir(parents=True, exist_ok=True)
    (out / "scene.json").write_text(json.dumps(golden, indent=0) + "\n")
    return steps


# -- scene parts ---------------------------------------------------------------------------------
def _volume_ops() -> list[dict]:
    """Ops of the ``volumes`` part: CT defaults and given presets, every slice and window op,
    an oblique mirrored volume, removal back to an absent part."""
    ct = {"shape": [64, 48, 30], "affine": [0.9, 0, 0, -30.5, 0, 0.9, 0, -22.25, 0, 0, 2.5, 7,
                                            0, 0, 0, 1],
          "index_axes": [2, 1, 0], "modality": "CT", "window": [400, 40]}  # fmt: skip
    oblique = {"shape": [20, 30, 10], "affine": [0.8, 0.6, 0, 1, -0.6, 0.8, 0, 2, 0, 0, -3, 3,
                                                 0, 0, 0, 1],
               "index_axes": [2, 1, 0], "modality": "MR", "window": [1000.5, 250.25]}  # fmt: skip
    data = "cd" * 32
    return [
        {"type": "participant.join", "participant": "p-host", "name": "Dr. Host", "role": "host"},
        {
            "type": "node.add",
            "node": "skin",
            "model": "ab" * 32,
            "name": "Skin",
            "model_info": {"n_vertices": 8, "n_edges": 12, "n_patches": 24},
        },
        {"type": "volume.add", "volume": "ct", "data": data, "name": "Head CT", "volume_info": ct},
        {"type": "volume.slice", "volume": "ct", "axis": "axial", "index": 29, "shown": True},
        {"type": "volume.slice", "volume": "ct", "axis": "coronal", "shown": True},
        {"type": "volume.slice", "volume": "ct", "axis": "sagittal", "index": 0},
        {"type": "volume.window", "volume": "ct", "window": 2000, "level": 500},
        {"type": "volume.window", "volume": "ct", "window": 80.5, "level": -40, "axis": "axial"},
        {
            "type": "volume.add",
            "volume": "mr",
            "data": data,
            "presets": {"t2": [900, 450.5], "a": [1, -1]},
            "volume_info": oblique,
        },
        {"type": "volume.slice", "volume": "mr", "axis": "sagittal", "index": 19, "shown": True},
        {"type": "volume.slice", "volume": "ct", "axis": "axial", "shown": False},
        {"type": "volume.remove", "volume": "ct"},
        {"type": "volume.remove", "volume": "mr"},
        {"type": "volume.add", "volume": "ct2", "data": data, "volume_info": ct},
    ]


def _lesson_ops() -> list[dict]:
    """Ops of the ``lesson`` part: a lesson set whole, steps added in place and removed, every
    kind of segment (played, held, none), going to steps and off the lesson, at a changed rate,
    and back to an absent part."""
    cam = {"eye": [0, -190, -4], "target": [4, 0, -5.5], "up": [0, 0, 1], "fov": 28}
    info = {"n_vertices": 8, "n_edges": 12, "n_patches": 24}
    nodes = [
        {"type": "node.add", "node": node, "model": "ab" * 32, "name": node, "model_info": info}
        for node in ("face", "flap", "bed")
    ]
    ops = [
        {"type": "participant.join", "participant": "p-host", "name": "Dr. Host", "role": "host"},
        *nodes,
        {"type": "annotation.add", "annotation": "bow", "anchor": ["flap", 3, 0.25, 0.5],
         "text": "Cupid's bow"},
        {"type": "incision.add", "incision": "cut", "node": "flap",
         "points": [[0, 0.5, 0.5], [5, 0.125, 1]]},
        {"type": "track.add", "track": "t", "node": "flap", "times": [0, 4],
         "poses": [[1, 0, 0, 1, 0, 0, 0], [0, 0, 0, 1, 0, 0, 0]]},
        {"type": "lesson.set", "title": "Cleft (teaching model)", "steps": [
            {"step": "a", "title": "Before", "text": "The cleft.", "camera": cam,
             "nodes": [["face", 1], ["flap", 0.5]], "segment": [0, 0]},
            {"step": "b", "camera": {**cam, "fov": 30.5}, "nodes": [["flap", 1]],
             "annotations": ["bow"], "incisions": ["cut"], "segment": [0.5, 4]},
            {"step": "c", "camera": cam, "nodes": [], "segment": None},
        ]},
        {"type": "lesson.go", "step": "a"},
        {"type": "lesson.step.add", "step": "mid", "index": 1, "camera": cam,
         "nodes": [["bed", 0.25]], "text": "Between"},
        {"type": "lesson.step.add", "step": "end", "camera": cam},
        {"type": "lesson.go", "step": "b"},
        {"type": "playback.rate", "rate": 2.0},
        {"type": "lesson.go", "step": "b"},
        {"type": "lesson.go", "step": "c"},
        {"type": "lesson.go", "step": "a"},
        {"type": "lesson.step.remove", "step": "a"},
        {"type": "lesson.go", "step": "mid"},
        {"type": "lesson.go", "step": None},
        {"type": "lesson.set", "steps": [{"step": "only", "camera": cam}]},
        {"type": "lesson.go", "step": "only"},
        {"type": "lesson.set", "steps": []},
        {"type": "lesson.go", "step": None},
        {"type": "lesson.set", "title": "Again", "steps": [{"step": "x", "camera": cam}]},
    ]  # fmt: skip
    # The server's stamp: a step's segment starts 0.125 s after the op (write_part_golden
    # stamps op k at 2000 + 0.125 k).
    for seq, op in enumerate(ops, start=1):
        if op["type"] in ("lesson.go", "playback.rate"):
            op["at"] = 2000.0 + 0.125 * (seq + 1)
    return ops


def _placements() -> list[dict]:
    """``slice_placement`` of a few geometries (axis-aligned, flipped, oblique, mirrored) at
    every index axis."""
    from lattice_core.volume.slices import slice_placement

    cases = [
        ([[0.9, 0, 0, -30.5], [0, 0.9, 0, -22.25], [0, 0, 2.5, 7]], [64, 48, 30]),
        ([[1, 0, 0, 0], [0, 0, -2, 10], [0, 3, 0, -5]], [10, 12, 14]),  # j down, k up: coronal
        ([[0.8, 0.6, 0, 1], [-0.6, 0.8, 0, 2], [0, 0, -3, 3]], [20, 30, 10]),
        ([[0, 0, 1.5, 4], [0.5, 0, 0, -1], [0, -0.5, 0.2, 0]], [7, 9, 11]),
    ]
    out = []
    for rows, shape in cases:
        affine = np.array([*rows, [0, 0, 0, 1]], dtype=float)
        for axis in range(3):
            for index in (0, shape[axis] - 1):
                matrix = slice_placement(affine, tuple(shape), axis, index)
                out.append({"affine": affine.ravel().tolist(), "shape": shape, "axis": axis,
                            "index": index, "pixel_to_world": matrix.ravel().tolist()})  # fmt: skip
    return out


def _hinge(count: int, step: float, start: float = 0.0) -> tuple[list[float], list[list[float]]]:
    """Keyframes of an opening about an x axis through (0, 30, 80) mm with a little roll."""
    import math

    times, poses = [], []
    for k in range(count):
        t = start + step * k
        a, r = 0.3 * math.sin(math.pi * t) ** 2, 0.05 * math.sin(2 * math.pi * t)
        qx = (math.cos(r / 2) * math.sin(a / 2), math.cos(r / 2) * math.cos(a / 2))
        w, x, y, z = (
            qx[1],
            qx[0],
            -math.sin(r / 2) * math.sin(a / 2),
            math.sin(r / 2) * math.cos(a / 2),
        )
        times.append(t)
        poses.append([0.1 * k, 30 * (1 - math.cos(a)) + 80 * math.sin(a), -2.0 * a, w, x, y, z])
    return times, poses


def _motion_ops() -> list[dict]:
    """Ops of the ``trails`` part and ``track.extend``: a jaw under a transformed head, a sparse
    track extended, trails with and without name and colour, one removed, one taken along by
    its node's removal."""
    times, poses = _hinge(7, 0.15)
    more_t, more_p = _hinge(4, 0.15, start=1.05)
    sha = "ab" * 32
    info = {"n_vertices": 8, "n_edges": 12, "n_patches": 24}
    head = [0, 1, 0, 5, -1, 0, 0, -2, 0, 0, 1, 3.5, 0, 0, 0, 1]
    return [
        {"type": "participant.join", "participant": "p-host", "name": "Dr. Host", "role": "host"},
        {"type": "node.add", "node": "head", "model": sha, "transform": head, "model_info": info},
        {"type": "node.add", "node": "jaw", "model": sha, "parent": "head", "model_info": info},
        {"type": "track.add", "track": "open", "node": "jaw", "times": times, "poses": poses},
        {"type": "track.extend", "track": "open", "times": more_t, "poses": more_p},
        {
            "type": "trail.add",
            "trail": "incisor",
            "node": "jaw",
            "point": [0, -48, 44.7],
            "name": "Lower incisor",
            "color": [1, 0.5, 0.25],
        },
        {"type": "trail.add", "trail": "condyle", "node": "jaw", "point": [55.1, 31.5, 84.1]},
        {"type": "trail.add", "trail": "nasion", "node": "head", "point": [0, -90, 120]},
        {"type": "playback.play", "loop": True, "at": 2001.5},
        {"type": "node.add", "node": "tool", "model": sha, "model_info": info},
        {"type": "trail.add", "trail": "tip", "node": "tool", "point": [1, 2, 3], "name": "tip"},
        {"type": "trail.remove", "trail": "nasion"},
        {"type": "node.remove", "node": "tool"},
        {"type": "trail.add", "trail": "nasion2", "node": "head", "point": [0, -90, 121]},
    ]


def _trail_paths(bare_ops: list[dict]) -> dict:
    """session/trails.py trail_path of every trail of the scene the ops build."""
    from session.optypes.motion import PART
    from session.scene import EMPTY_SCENE, apply_validated
    from session.trails import trail_path

    scene = EMPTY_SCENE
    for record in _stamped(bare_ops):
        scene = apply_validated(scene, record)
    out = {}
    for trail in sorted(scene.part(PART)):
        times, points = trail_path(scene, trail)
        out[trail] = {"times": times.tolist(), "points": points.ravel().tolist()}
    return out


def _stamped(bare_ops: list[dict]) -> list[dict]:
    """The server's records of ``bare_ops``: validated, stamped (seq from 1, ts from 2000.125
    in steps of 0.125 s). Server-derived fields written in a bare op are taken as the server's
    stamp."""
    from session import ops as ops_mod
    from session.optype import OP_TYPES

    records = []
    ts = 2000.0
    for seq, bare in enumerate(bare_ops, start=1):
        ts += 0.125
        bare = dict(bare)
        derived = {k: bare.pop(k) for k in OP_TYPES[bare["type"]].server_fields if k in bare}
        record = {**ops_mod.validate(bare, stamped=False), **derived}
        by = ops_mod.SERVER_AUTHOR if record["type"].startswith("participant.") else "p-host"
        record.update(seq=seq, ts=ts, by=by, client="c1", cseq=seq)
        records.append(ops_mod.validate(record, stamped=True))
    return records


def write_part_golden(out: Path, name: str, bare_ops: list[dict], **extra) -> list[dict]:
    """Stamped records of ``bare_ops`` (:func:`_stamped`) with the scene hash after each, the
    final canonical scene bytes and ``extra``, into ``out/NAME.json``."""
    import msgpack

    from session.scene import EMPTY_SCENE, apply_validated, encode_scene, scene_hash

    scene = EMPTY_SCENE
    steps = []
    for record in _stamped(bare_ops):
        scene = apply_validated(scene, record)
        steps.append(
            {"record": msgpack.packb(record, use_bin_type=True).hex(), "hash": scene_hash(scene)}
        )
    golden = {"steps": steps, "snapshot": encode_scene(scene).hex(), **extra}
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(golden, indent=0) + "\n")
    return steps


# -- more .lat streams ----------------------------------------------------------------------
def lat_cases() -> dict[str, tuple[lc.LatticeMesh, dict]]:
    """Meshes and encode options covering every flag, on the golden models and a few extras."""
    rng = np.random.default_rng(5)
    big = shapes.jittered(shapes.icosphere(2), amount=0.02, seed=3)
    big = big.with_weights(
        vertex_weights=np.round(rng.uniform(0, 1, big.n_vertices), 3),
        edge_weights=np.where(rng.uniform(0, 1, big.n_edges) < 0.2, 0.0, 1.0),
    )
    # The demo model is frozen twice below with other options.
    cases = {
        f"{name}_q12": (make(), {}) for name, make in golden_models().items() if name != "demo"
    }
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
    return list(lat_cases())


def write_root_lat(out: Path) -> None:
    for name, (mesh, options) in cases().items():
        description = describe(name, mesh, options)
        (out / f"{name}.lat").write_bytes(codec.encode(mesh, **options))
        (out / f"{name}.json").write_text(json.dumps(description, indent=1) + "\n")
        print(f"wrote {name}.lat: {description['bytes']} bytes")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--force", action="store_true", help="overwrite existing vectors")
    args = parser.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    kinds: list[tuple[str, list[Path], Callable[[], object]]] = [
        (
            ".lat streams",
            [OUT / f"{name}{suffix}" for name in cases() for suffix in (".lat", ".json")],
            lambda: write_root_lat(OUT),
        ),
        ("more .lat streams", [OUT / "lat"], lambda: write_lat_golden(OUT / "lat")),
        ("surfaces", [OUT / "surfaces"], lambda: write_surface_golden(OUT / "surfaces")),
        ("scene", [OUT / "scene"], lambda: write_scene_golden(OUT / "scene")),
        (
            "scene part volumes",
            [OUT / "parts" / "volumes.json"],
            lambda: write_part_golden(
                OUT / "parts", "volumes", _volume_ops(), placements=_placements()
            ),
        ),
        (
            "scene part trails",
            [OUT / "parts" / "motion.json"],
            lambda: write_part_golden(
                OUT / "parts", "motion", _motion_ops(), paths=_trail_paths(_motion_ops())
            ),
        ),
        (
            "scene part lesson",
            [OUT / "parts" / "lesson.json"],
            lambda: write_part_golden(OUT / "parts", "lesson", _lesson_ops()),
        ),
    ]
    for label, targets, write in kinds:
        there = [t for t in targets if t.exists()]
        if there and not args.force:
            print(f"{label}: {there[0]} exists; golden vectors are frozen (skipped)")
            continue
        write()
        print(f"{label}: written")
    return 0


if __name__ == "__main__":
    sys.exit(main())
