"""The scene port on what v1's frozen golden vectors predate: measurement annotations, node
locks, incision edits and the playback segments that start at a clamped position.

:func:`write_scene_ops` has the Python scene stamp and apply a sequence of records and writes
each with the scene hash after it; ``clients/web/test/scene-ops.test.js`` applies the same
records with ``scene.js`` and must reach the same hashes and the same snapshot bytes. Run without
``LATTICE_WEB_SCENE_OPS`` it calls this module (``python -m tests.test_web_scene_ops OUT``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest

from lattice_testkit.web import WEB, node_executable
from session.ops import validate
from session.scene import EMPTY_SCENE, apply, encode_scene, scene_hash

INFO = {"n_vertices": 10, "n_edges": 20, "n_patches": 30}
SHA = "ab" * 32
SHA2 = "cd" * 32

OPS = [
    {"type": "participant.join", "participant": "p-h", "name": "Host", "role": "host"},
    {"type": "node.add", "node": "skin", "model": SHA, "opacity": 0.2},
    {"type": "node.add", "node": "bone", "model": SHA2},
    {"type": "node.lock", "node": "skin", "locked": True},
    {"type": "annotation.add", "annotation": "a", "anchor": ["bone", 1, 0.5, 0.5], "text": "n",
     "kind": "note"},
    {"type": "annotation.add", "annotation": "d", "anchor": ["bone", 0, 0.25, 0.75], "text": "",
     "kind": "distance", "anchors": [["skin", 29, 1, 0]]},
    {"type": "annotation.add", "annotation": "g", "anchor": ["bone", 2, 0, 0], "text": "gonial",
     "kind": "angle", "anchors": [["bone", 3, 0.5, 0.5], ["bone", 4, 1, 1]]},
    {"type": "annotation.edit", "annotation": "g", "anchors": [["bone", 5, 0.1, 0.2],
                                                             ["bone", 6, 0.3, 0.4]]},
    {"type": "annotation.edit", "annotation": "d", "text": "to the skin"},
    {"type": "incision.add", "incision": "i", "node": "bone", "points": [[0, 0, 0], [1, 1, 1]]},
    {"type": "incision.edit", "incision": "i", "closed": True},
    {"type": "incision.edit", "incision": "i", "points": [[2, 0.5, 0.5], [3, 0, 1], [4, 1, 0]]},
    {"type": "track.add", "track": "t", "node": "bone", "times": [0, 1],
     "poses": [[0, 0, 0, 1, 0, 0, 0], [1, 0, 0, 1, 0, 0, 0]]},
    {"type": "playback.play"},
    {"type": "playback.rate", "rate": 0.5, "ts_after": 5.0},  # past the end: clamped to 1.0
    {"type": "node.lock", "node": "skin", "locked": False},
    {"type": "node.remove", "node": "skin"},  # takes measurement d along
]  # fmt: skip


def write_scene_ops(out: Path) -> dict:
    """Write ``scene_ops.json``: every record (msgpack, hex) with the Python scene hash after it,
    and the final snapshot bytes; returns what it wrote."""
    out.mkdir(parents=True, exist_ok=True)
    scene, ts, steps = EMPTY_SCENE, 100.0, []
    for seq, op in enumerate(OPS, 1):
        record = {k: v for k, v in op.items() if k != "ts_after"}
        ts += op.get("ts_after", 0.5)
        if record["type"] == "node.add":
            record["model_info"] = INFO
        if record["type"].startswith("playback."):
            record["at"] = ts + (0.15 if record["type"] == "playback.play" else 0.0)
        by = "@server" if record["type"] == "participant.join" else "p-h"
        record.update(seq=seq, ts=ts, by=by, client=None, cseq=None)
        record = validate(record, stamped=True)  # defaults filled in, as the server logs it
        scene = apply(scene, record)
        steps.append({"record": msgpack.packb(record).hex(), "hash": scene_hash(scene)})
    written = {"steps": steps, "snapshot": encode_scene(scene).hex()}
    (out / "scene_ops.json").write_text(json.dumps(written))
    return written


def test_python_scene_takes_the_new_ops(tmp_path):
    written = write_scene_ops(tmp_path)
    assert len(written["steps"]) == len(OPS)
    snapshot = msgpack.unpackb(bytes.fromhex(written["snapshot"]))
    assert set(snapshot["annotations"]) == {"a", "g"}
    assert snapshot["playback"]["current"][1] == 1.0  # the rate change clamped the position


def test_node_scene_port_matches_python(tmp_path):
    node = node_executable()
    if node is None:
        pytest.skip("node is not installed: the JavaScript port cannot run")
    write_scene_ops(tmp_path)
    run = subprocess.run(
        [node, "--test", "test/scene-ops.test.js"],
        cwd=WEB,
        env={**os.environ, "LATTICE_WEB_SCENE_OPS": str(tmp_path)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    assert "# fail 0" in run.stdout and "# skipped 0" in run.stdout, run.stdout[-2000:]


if __name__ == "__main__":  # used by clients/web/test/scene-ops.test.js
    write_scene_ops(Path(sys.argv[1]))
