"""The jaw scene and the real jaw motion (issue 22's checks).

- the imported real track (every 1 ms pose of ``jaw_pose_hingeopenchew.raw``, sent through
  ``lattice track send``) reproduces the file's poses, re-orthonormalised, within 0.01 mm at
  every keyframe on every vertex of the mandible, as the server's scene and a viewer's mirror
  evaluate it, and through the shared playback (seek and pause);
- the incisal trail matches ``incisor_disp_hingeopenchew.raw`` once the best-fitting rest point
  is found (residual printed and bounded), and the scene's landmark is that point;
- the scene: maxilla fixed, the mandible's track looping at a quarter speed, three trails, and
  the teeth meeting at rest (the scene's own Lattice models, tessellated) and apart when open.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys

import numpy as np
import pytest

import lattice_core as lc
from clients.client import SessionClient
from lattice_core.closest import TriangleClosestPoints
from lattice_core.codec import decode
from lattice_core.motion import (
    fit_rest_point,
    import_track,
    pose_matrices,
    read_displacements,
    read_pose_file,
    track_op,
)
from scenes.build_assets import ASSETS, INCISOR_PATH, JAW_POSES, MANDIBLE, jaw_landmarks
from scenes.stage import build_scene
from session.optypes.motion import PART
from session.scene import scene_hash
from session.timeline import node_matrix
from session.trails import node_matrices, trail_path
from tests.server_support import mint, serve

REPO = ASSETS.parents[1]


def _mandible_vertices(shared_data) -> np.ndarray:
    import trimesh

    mesh = trimesh.load(shared_data / MANDIBLE, force="mesh", process=True)
    return np.asarray(mesh.vertices)


def _moved(matrices: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """(N, V, 3) the vertices under each of N matrices."""
    return (
        np.matmul(vertices[None], np.swapaxes(matrices[:, :3, :3], 1, 2)) + matrices[:, None, :3, 3]
    )


@pytest.mark.realdata
@pytest.mark.slow
@pytest.mark.asyncio
async def test_the_real_track_reproduces_the_file_within_0_01_mm(tmp_path, shared_data):
    series = read_pose_file(shared_data / JAW_POSES)
    track = import_track(series)
    path = tmp_path / "hinge.json"
    path.write_text(json.dumps(track_op(track, "hinge", "mandible")))
    vertices = _mandible_vertices(shared_data)
    running = await serve(tmp_path)
    sha = (await asyncio.to_thread(running.server.models.put_lat, _lat("mandible.lat"))).sha256
    presenter = SessionClient(running.url, mint(running, "presenter"))
    viewer = SessionClient(running.url, mint(running, "viewer"))
    try:
        await presenter.connect()
        await viewer.connect()
        await presenter.submit({"type": "node.add", "node": "mandible", "model": sha})
        link = running.server.link(mint(running, "presenter", name="Importer"))
        sent = await asyncio.to_thread(
            subprocess.run,
            [sys.executable, "-m", "lattice_cli", "track", "send", link, str(path)],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert sent.returncode == 0, sent.stderr
        assert "track 'hinge' (802 keyframes) on node 'mandible'" in sent.stdout
        live = running.server.rooms["s1"].committed_scene
        await viewer.wait_seq(running.server.rooms["s1"].committed)
        assert viewer.scene_hash() == scene_hash(live)
        times = np.asarray(live.tracks["hinge"].times)
        want = _moved(series.matrices, vertices)
        for scene in (live, viewer.scene):
            got = _moved(node_matrices(scene, "mandible", times), vertices)
            worst = float(np.linalg.norm(got - want, axis=2).max())
            assert worst < 0.01, f"{worst} mm"
        raw = np.loadtxt(shared_data / JAW_POSES)[:, 1:].reshape(-1, 4, 4)
        printed = float(np.linalg.norm(_moved(raw, vertices) - want, axis=2).max())
        print(
            f"\nkeyframes {len(times)}: poses reproduced within {worst:.2e} mm on "
            f"{len(vertices)} vertices; the re-orthonormalisation moved them by up to "
            f"{printed:.3f} mm from the printed matrices"
        )
        # Through the shared playback: seek to keyframes, paused; the pose at server time.
        for k in (0, 151, 316, 441, 801):
            await presenter.submit({"type": "playback.pause"})
            seq = await presenter.submit({"type": "playback.seek", "position": float(times[k])})
            await viewer.wait_seq(seq)
            shown = node_matrix(viewer.scene, "mandible", viewer.server_now() + 0.5)
            error = np.linalg.norm(_moved(shown[None], vertices)[0] - want[k], axis=1).max()
            assert error < 0.01, (k, error)
    finally:
        await presenter.close()
        await viewer.close()
        await running.stop()


def _lat(name: str) -> bytes:
    return (ASSETS / name).read_bytes()


@pytest.mark.realdata
def test_the_incisal_trail_matches_the_recorded_incisal_path(shared_data):
    """The rest point whose path best fits the recorded one, and the scene's trail of it."""
    from session.scene import EMPTY_SCENE, apply

    series = read_pose_file(shared_data / JAW_POSES)
    times, recorded = read_displacements(shared_data / INCISOR_PATH)
    count = len(series.times)
    assert np.allclose(times[:count], series.times)  # the recording runs on to 1.002 s
    vertices = _mandible_vertices(shared_data)
    free = fit_rest_point(series.matrices, recorded[:count])
    anywhere = fit_rest_point(series.matrices, recorded[:count], vertices)
    midline = fit_rest_point(
        series.matrices, recorded[:count], vertices[np.abs(vertices[:, 0]) <= 3.0]
    )
    print(
        f"\nincisal fit over {count} poses: free point {np.round(free.point, 2)} rms "
        f"{free.rms:.3f} max {free.max:.3f} mm (conditioning {free.conditioning:.3f}: the hinge "
        f"leaves x loose); best vertex {np.round(anywhere.point, 2)} rms {anywhere.rms:.3f}; "
        f"best midline vertex {np.round(midline.point, 2)} rms {midline.rms:.3f} max "
        f"{midline.max:.3f} mm"
    )
    assert free.rms <= anywhere.rms <= midline.rms < 0.25 and midline.max < 0.6
    landmarks = json.loads((ASSETS / "jaw_landmarks.json").read_text())
    assert np.allclose(landmarks["incisor"]["point"], midline.point)
    assert landmarks == jaw_landmarks(shared_data)
    # The scene's trail: the scene's track (0.01 s keyframes) carries the point along the
    # recorded path; compared at the 1 ms times the recording has, within the track.
    op = json.loads((ASSETS / "jaw_hingeopenchew.json").read_text())
    stamp = {"ts": 1.0, "by": "p", "client": None, "cseq": None}
    scene = apply(
        EMPTY_SCENE,
        {"type": "node.add", "node": "mandible", "model": "ab" * 32, "seq": 1, **stamp,
         "model_info": {"n_vertices": 4, "n_edges": 6, "n_patches": 12}},
    )  # fmt: skip
    scene = apply(scene, {**op, "seq": 2, **stamp})
    scene = apply(
        scene,
        {"type": "trail.add", "trail": "incisor", "node": "mandible", "seq": 3, **stamp,
         "point": landmarks["incisor"]["point"]},
    )  # fmt: skip
    trail_times, points = trail_path(scene, "incisor")
    path = points - points[0]
    file_times = times[:count] - times[0]
    expected = np.stack(
        [np.interp(trail_times, file_times, recorded[:count, i]) for i in range(3)], axis=1
    )
    residual = np.linalg.norm(path - expected, axis=1)
    print(
        f"scene trail ({len(trail_times)} samples of the 0.01 s track) against the recorded "
        f"path: rms {np.sqrt(np.mean(residual**2)):.3f} mm, max {residual.max():.3f} mm, over "
        f"a {np.linalg.norm(expected, axis=1).max():.1f} mm opening"
    )
    assert np.sqrt(np.mean(residual**2)) < 0.3 and residual.max() < 1.0


def _gap(upper: TriangleClosestPoints, lower: np.ndarray, pose: np.ndarray) -> tuple:
    moved = lower @ pose[:3, :3].T + pose[:3, 3]
    _, _, distance = upper(moved)
    return float(distance.min()), int((distance < 0.5).sum())


@pytest.mark.slow
@pytest.mark.asyncio
async def test_the_jaw_scene_moves_the_mandible_with_its_trails_and_the_teeth_meet(tmp_path):
    running = await serve(tmp_path)
    try:
        session = await build_scene(running.server, "jaw")
        scene = (await running.server.room(session)).committed_scene
    finally:
        await running.stop()
    assert {t.node for t in scene.tracks.values()} == {"mandible"}  # the maxilla is fixed
    assert scene.playback.loop and scene.playback.current.rate == 0.25
    trails = scene.part(PART)
    assert sorted(t.name for t in trails.values()) == [
        "Condyle (+x)",
        "Condyle (-x)",
        "Lower incisor",
    ]
    assert {t.node for t in trails.values()} == {"mandible"}
    opening = {
        name: float(np.linalg.norm(np.ptp(trail_path(scene, k)[1], axis=0)))
        for k, name in ((k, t.name) for k, t in trails.items())
    }
    assert opening["Lower incisor"] > 14.0 and 1.0 < opening["Condyle (+x)"] < 5.0
    # The teeth: the scene's own surfaces as every client tessellates them.
    lower = lc.round_mesh(decode(_lat("mandible.lat"))).tessellate(4).vertices
    teeth = lc.round_mesh(decode(_lat("upper_teeth.lat"))).tessellate(4)
    upper = TriangleClosestPoints(np.asarray(teeth.vertices), np.asarray(teeth.faces))
    track = scene.tracks["hinge_open_chew"]
    poses = pose_matrices(np.asarray(track.times), np.asarray(track.poses), np.array([0, 0.31]))
    rest, widest = (node_matrices(scene, "mandible", np.array([0.0, 0.31]))[k] for k in (0, 1))
    assert np.allclose(rest, poses[0]) and np.allclose(widest, poses[1])
    gap, touching = _gap(upper, np.asarray(lower), rest)
    assert gap < 0.05 and touching > 100, (gap, touching)  # they meet at rest
    gap, touching = _gap(upper, np.asarray(lower), widest)
    assert gap > 5.0 and touching == 0, gap  # and part when the mouth opens
