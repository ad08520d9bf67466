"""The lesson scene (scenes/lesson.py, scenes/cleft_model.py): built through the demo's stage,
what its session holds, the teaching model's geometry (the flaps meet the face around them in
their cleft poses and each other after the repair, exactly), and its assets rebuilt from
../shared/data to the same bytes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lattice_core.codec import decode
from lattice_core.surface import round_mesh
from scenes.build_assets import ASSETS
from scenes.lesson_assets import ASSET_NAMES, NODES, TOLERANCE
from scenes.stage import build_scene
from session.optypes.lesson import lesson_of
from tests.server_support import serve

REPO = Path(__file__).resolve().parents[1]
#: Boundary samples (tessellation n = 6) beside a corner where two edges that met part again:
#: within half a millimetre of the other edge without being on it.
AT_A_CORNER = 6


def _mesh(node: str):
    return decode((ASSETS / NODES[node][0]).read_bytes())


def _boundary_curve(mesh, n: int = 6) -> np.ndarray:
    """Points of the rounded surface's boundary curves (tessellation level n)."""
    tm = round_mesh(mesh).tessellate(n)
    faces = tm.faces
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    unique, count = np.unique(edges, axis=0, return_counts=True)
    return tm.vertices[np.unique(unique[count == 1])]


def _gap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """For each point of a, the distance to the nearest point of b."""
    from scipy.spatial import cKDTree

    return cKDTree(b).query(a)[0]


@pytest.mark.asyncio
async def test_the_lesson_scene_is_built_with_its_flaps_marks_and_steps(tmp_path):
    running = await serve(tmp_path)
    try:
        session = await build_scene(running.server, "lesson")
        scene = (await running.server.room(session)).committed_scene
        content = json.loads((ASSETS / "lesson.json").read_text())
        assert set(scene.nodes) == set(NODES)
        assert {t.node for t in scene.tracks.values()} == {"rotation_flap", "advancement_flap"}
        assert set(scene.annotations) == set(content["annotations"])
        assert set(scene.incisions) == set(content["incisions"])
        lesson = lesson_of(scene)
        assert "teaching model derived from a real face scan" in lesson.title
        assert lesson.steps[0].step == lesson.current == "cleft"
        assert {k for k, n in scene.nodes.items() if n.visible} == {
            "face_cleft", "rotation_flap", "advancement_flap", "wound_bed"
        }  # fmt: skip
        assert [await build_scene(running.server, "lesson")] == [session]  # built once
    finally:
        await running.stop()


def test_the_flaps_meet_the_face_in_their_cleft_poses_and_each_other_after_the_repair():
    content = json.loads((ASSETS / "lesson.json").read_text())
    face = _boundary_curve(_mesh("face_cleft"))
    # The flaps' tracks at t = 0 (the cleft) and at their end (the repair).
    from session.state import Track

    flaps = {}
    for name in ("rotation_flap", "advancement_flap"):
        spec = next(t for t in content["tracks"].values() if t["node"] == name)
        track = Track(name, tuple(spec["times"]), tuple(map(tuple, spec["poses"])))
        flaps[name] = (_boundary_curve(_mesh(name)), track)

    def pose(points, keyframe):
        from scipy.spatial.transform import Rotation

        tx, ty, tz, qw, qx, qy, qz = keyframe
        return Rotation.from_quat([qx, qy, qz, qw]).apply(points) + np.array([tx, ty, tz])

    at_cleft = {n: pose(c, t.poses[0]) for n, (c, t) in flaps.items()}
    repaired = {n: pose(c, t.poses[-1]) for n, (c, t) in flaps.items()}
    # In the cleft pose the flaps' outer edges lie on the face's hole (within the .lat
    # quantisation of both): the unrepaired lip is one surface. Their cleft margins are free,
    # apart from the few samples beside the corners where margin and hole part.
    for name, curve in at_cleft.items():
        gap = _gap(curve, face)
        on = gap < 4 * TOLERANCE + 1e-3
        assert on.sum() > 100, name
        assert ((gap > 4 * TOLERANCE + 1e-3) & (gap < 0.5)).sum() <= 2 * AT_A_CORNER, name
    # After the repair the flaps are back where the scan's lip is (identity) and their cleft
    # margins coincide: the cleft is closed along the whole philtral column.
    for name, (_, track) in flaps.items():
        assert np.allclose(track.poses[-1], [0, 0, 0, 1, 0, 0, 0], atol=1e-9), name
    rot, adv = repaired["rotation_flap"], repaired["advancement_flap"]
    gap = _gap(rot, adv)
    shared = gap < 4 * TOLERANCE + 1e-3
    assert shared.sum() > 40
    assert ((gap > 4 * TOLERANCE + 1e-3) & (gap < 0.5)).sum() <= 2 * AT_A_CORNER
    # Before the repair the cleft is open: the margins are millimetres apart.
    assert _gap(at_cleft["rotation_flap"][shared], at_cleft["advancement_flap"]).max() > 3.0


@pytest.mark.realdata
def test_the_lesson_assets_rebuild_to_the_same_bytes(shared_data):
    only = [arg for name in ASSET_NAMES for arg in ("--only", name)]
    result = subprocess.run(
        [sys.executable, "-m", "scenes.build_assets", "--check", "--shared", str(shared_data),
         *only],
        capture_output=True, text=True, timeout=300, cwd=REPO, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.count("same bytes") == len(ASSET_NAMES)
