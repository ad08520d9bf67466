"""The op types of recorded motion (session.optypes.motion): ``track.extend`` and ``trail.*``.

One table of refusals; what apply does (appending, the scene's keyframe budget, node.remove
taking trails along, the part's encoding); trail paths against the playback's own pose at every
sample; and on a live server: roles, a track of 5,000 keyframes sent through
``clients.tracks.send_track``, every mirror equal, the log replayed after a restart equal.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from clients.client import SessionClient
from clients.tracks import send_track
from session.ops import OpRejected
from session.optype import STAGE_ROLES, permissions
from session.optypes.motion import MAX_SCENE_KEYFRAMES, MAX_TRAILS, PART, TRAIL_COLOR, Trail
from session.scene import (
    EMPTY_SCENE,
    apply,
    encode_scene,
    scene_from_wire,
    scene_hash,
    scene_to_wire,
)
from session.server import ServerConfig, start_server
from session.state import Playback, Segment, replace
from session.store import SqliteOpLog
from session.timeline import node_matrix
from session.trails import MAX_TRAIL_SAMPLES, TRAIL_GRID, trail_path, trail_times
from tests.server_support import mint, serve, upload
from tests.test_scene import SHA, Log, assert_rejected, base_log


def hinge(count: int, step: float, start: float = 0.0) -> tuple[list[float], list[list[float]]]:
    """Keyframes of a rotation about x through (0, 30, 80) by up to 0.3 rad."""
    times, poses = [], []
    for k in range(count):
        t = start + step * k
        a = 0.3 * math.sin(math.pi * t) ** 2
        c, s = math.cos(a), math.sin(a)
        ty = 30 - (c * 30 - s * 80)
        tz = 80 - (s * 30 + c * 80)
        times.append(round(t, 9))
        poses.append([0.0, ty, tz, math.cos(a / 2), math.sin(a / 2), 0.0, 0.0])
    return times, poses


def motion_log() -> Log:
    log = base_log()
    times, poses = hinge(11, 0.1)
    log.do({"type": "track.add", "track": "jaw", "node": "n1", "times": times, "poses": poses})
    log.do({"type": "trail.add", "trail": "inc", "node": "n1", "point": [0, -48, 44.7]})
    return log


Q = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]

# (id, op, code, text in message): every refusal of the motion op types, in one table.
REJECTIONS = [
    (
        "extend-no-track",
        {"type": "track.extend", "times": [2], "poses": [Q]},
        "missing_field",
        "'track'",
    ),
    (
        "extend-unknown",
        {"type": "track.extend", "track": "x", "times": [2], "poses": [Q]},
        "not_found",
        "track='x'",
    ),
    (
        "extend-before-end",
        {"type": "track.extend", "track": "jaw", "times": [1.0], "poses": [Q]},
        "bad_value",
        "times[0]=1.0 is not after the track's last time 1.0",
    ),
    (
        "extend-not-increasing",
        {"type": "track.extend", "track": "jaw", "times": [3, 2], "poses": [Q, Q]},
        "bad_value",
        "times[1]=2.0 is not after times[0]=3.0",
    ),
    (
        "extend-empty",
        {"type": "track.extend", "track": "jaw", "times": [], "poses": []},
        "out_of_range",
        "times has 0 items",
    ),
    (
        "extend-too-many",
        {
            "type": "track.extend",
            "track": "jaw",
            "times": list(range(2, 2003)),
            "poses": [Q] * 2001,
        },
        "out_of_range",
        "times has 2001 items; expected 1..2000",
    ),
    (
        "extend-poses-short",
        {"type": "track.extend", "track": "jaw", "times": [2, 3], "poses": [Q]},
        "out_of_range",
        "poses has 1 items; expected 2..2",
    ),
    (
        "extend-not-unit",
        {"type": "track.extend", "track": "jaw", "times": [2], "poses": [[0, 0, 0, 2, 0, 0, 0]]},
        "bad_value",
        "quaternion has norm 2.0",
    ),
    (
        "extend-nan",
        {"type": "track.extend", "track": "jaw", "times": [2], "poses": [[math.nan, *Q[1:]]]},
        "not_finite",
        "poses[0][0]=nan",
    ),
    (
        "extend-late",
        {"type": "track.extend", "track": "jaw", "times": [2e6], "poses": [Q]},
        "out_of_range",
        "times[0]=2000000.0 is outside",
    ),
    (
        "extend-node",
        {"type": "track.extend", "track": "jaw", "node": "n1", "times": [2], "poses": [Q]},
        "unknown_field",
        "track.extend has no field 'node'",
    ),
    (
        "trail-no-point",
        {"type": "trail.add", "trail": "t2", "node": "n1"},
        "missing_field",
        "'point'",
    ),
    (
        "trail-unknown-node",
        {"type": "trail.add", "trail": "t2", "node": "nx", "point": [0, 0, 0]},
        "not_found",
        "node='nx'",
    ),
    (
        "trail-exists",
        {"type": "trail.add", "trail": "inc", "node": "n1", "point": [0, 0, 0]},
        "exists",
        "trail='inc' already exists",
    ),
    (
        "trail-bad-id",
        {"type": "trail.add", "trail": "@t", "node": "n1", "point": [0, 0, 0]},
        "bad_value",
        "trail='@t' is not an id",
    ),
    (
        "trail-point-inf",
        {"type": "trail.add", "trail": "t2", "node": "n1", "point": [0, math.inf, 0]},
        "not_finite",
        "point[1]=inf is not finite",
    ),
    (
        "trail-point-far",
        {"type": "trail.add", "trail": "t2", "node": "n1", "point": [0, 0, 1e7]},
        "out_of_range",
        "point[2]=10000000.0 is outside",
    ),
    (
        "trail-point-2d",
        {"type": "trail.add", "trail": "t2", "node": "n1", "point": [0, 0]},
        "out_of_range",
        "point has 2 items; expected 3..3",
    ),
    (
        "trail-color",
        {"type": "trail.add", "trail": "t2", "node": "n1", "point": [0, 0, 0], "color": [1, 2, 0]},
        "out_of_range",
        "color[1]=2.0 is outside [0.0, 1.0]",
    ),
    (
        "trail-name-long",
        {"type": "trail.add", "trail": "t2", "node": "n1", "point": [0, 0, 0], "name": "x" * 201},
        "too_long",
        "name has 201 characters",
    ),
    (
        "trail-name-type",
        {"type": "trail.add", "trail": "t2", "node": "n1", "point": [0, 0, 0], "name": 5},
        "wrong_type",
        "name=5 (int) is not a string",
    ),
    (
        "trail-remove-unknown",
        {"type": "trail.remove", "trail": "nope"},
        "not_found",
        "trail='nope' is not a trail",
    ),
    (
        "trail-remove-extra",
        {"type": "trail.remove", "trail": "inc", "node": "n1"},
        "unknown_field",
        "trail.remove has no field 'node'",
    ),
]


@pytest.mark.parametrize(
    ("op", "code", "text"), [r[1:] for r in REJECTIONS], ids=[r[0] for r in REJECTIONS]
)
def test_rejections(op, code, text):
    log = motion_log()
    assert_rejected(log, log.stamp(op), code, text)


def test_extend_appends_within_the_scene_budget():
    log = motion_log()
    times, poses = hinge(5, 0.1, start=1.1)
    log.do({"type": "track.extend", "track": "jaw", "times": times, "poses": poses})
    track = log.scene.tracks["jaw"]
    assert len(track.times) == 16 and track.times[-1] == pytest.approx(1.5)
    assert track.node == "n1"
    # the budget: 64 tracks of 2,000 keyframes
    assert MAX_SCENE_KEYFRAMES == 128_000
    full = dict(log.scene.tracks)
    for k in range(63):
        full[f"t{k}"] = type(track)("n1", tuple(range(2000)), (tuple(Q),) * 2000)
    crowded = replace(log.scene, tracks=full)
    held = sum(len(t.times) for t in full.values())
    room = MAX_SCENE_KEYFRAMES - held
    ok = {"type": "track.extend", "track": "jaw", "times": [2.0 + k for k in range(room)]}
    assert (
        len(apply(crowded, log.stamp({**ok, "poses": [Q] * room})).tracks["jaw"].times) == 16 + room
    )
    over = {**ok, "times": [*ok["times"], 1e5], "poses": [Q] * (room + 1)}
    with pytest.raises(OpRejected, match=rf"hold {held} keyframes; {room + 1} more would pass"):
        apply(crowded, log.stamp(over))


def test_trails_are_a_part_removed_with_their_node():
    plain = base_log()
    log = motion_log()
    trail = log.scene.part(PART)["inc"]
    assert trail == Trail("n1", (0.0, -48.0, 44.7), "", TRAIL_COLOR, "p-host")
    wire = scene_to_wire(log.scene)
    assert list(wire).index("trails") == sorted(wire).index("trails")
    assert wire["trails"] == {
        "inc": {"by": "p-host", "color": list(TRAIL_COLOR), "name": "", "node": "n1",
                "point": [0.0, -48.0, 44.7]}
    }  # fmt: skip
    assert scene_hash(scene_from_wire(msgpack.unpackb(encode_scene(log.scene)))) == scene_hash(
        log.scene
    )
    log.do({"type": "trail.remove", "trail": "inc"})
    assert PART not in scene_to_wire(log.scene)  # an empty part is absent
    log.do({"type": "trail.add", "trail": "c", "node": "n1", "point": [1, 2, 3], "name": "L"})
    log.do({"type": "node.add", "node": "n2", "model": SHA})
    log.do({"type": "trail.add", "trail": "d", "node": "n2", "point": [1, 2, 3]})
    log.do({"type": "node.remove", "node": "n1"})
    assert set(log.scene.part(PART)) == {"d"}
    log.do({"type": "node.remove", "node": "n2"})
    assert log.scene.parts == {} and "tracks" in scene_to_wire(log.scene)
    assert PART not in scene_to_wire(log.scene) and not scene_to_wire(plain.scene).get(PART)
    for k in range(MAX_TRAILS):
        plain.do({"type": "trail.add", "trail": f"t{k}", "node": "n1", "point": [0, 0, k]})
    with pytest.raises(OpRejected, match=r"already has 64 trails"):
        apply(plain.scene, plain.stamp({"type": "trail.add", "trail": "x", "node": "n1",
                                        "point": [0, 0, 0]}))  # fmt: skip


def test_the_motion_types_are_staged_like_tracks():
    table = permissions()["ops"]
    for kind in ("track.extend", "trail.add", "trail.remove"):
        assert table[kind] == sorted(STAGE_ROLES)


def test_a_trail_follows_the_playback_pose_at_every_sample():
    log = motion_log()
    log.do({"type": "node.add", "node": "head", "model": SHA,
            "transform": [1, 0, 0, 5, 0, 0, -1, 0, 0, 1, 0, 2, 0, 0, 0, 1]})  # fmt: skip
    log.do({"type": "node.add", "node": "jaw", "model": SHA, "parent": "head"})
    times, poses = hinge(3, 0.45)  # sparse: the grid draws its slerp arcs
    log.do({"type": "track.add", "track": "j2", "node": "jaw", "times": times, "poses": poses})
    log.do({"type": "trail.add", "trail": "tip", "node": "jaw", "point": [0, -40, 40]})
    scene = log.scene
    samples = trail_times(scene, "jaw")
    assert samples[0] == 0.0 and samples[-1] == 1.0  # the longest track's end
    assert set(times) <= set(samples.tolist()) and len(samples) == TRAIL_GRID + 1 + 2
    got_times, points = trail_path(scene, "tip")
    assert np.array_equal(got_times, samples)
    for k, position in enumerate(samples):
        # the playback's own matrix with the timeline paused at that position
        paused = replace(scene, playback=Playback(Segment(False, float(position), 1.0, 0.0)))
        m = node_matrix(paused, "jaw", 0.0)
        assert np.abs(m[:3, :3] @ [0, -40, 40] + m[:3, 3] - points[k]).max() < 1e-9
    own = trail_times(scene, "n1")  # the grid and its own track's keyframes, not j2's
    assert set(scene.tracks["jaw"].times) <= set(own.tolist())
    grid = {k / TRAIL_GRID for k in range(TRAIL_GRID + 1)}
    assert 0.45 not in set(own.tolist()) and len(own) == len(grid | set(own.tolist()))


def test_a_dense_trail_is_sampled_uniformly():
    log = base_log()
    times, poses = hinge(2000, 0.0005)
    log.do({"type": "track.add", "track": "jaw", "node": "n1", "times": times, "poses": poses})
    more_t, more_p = hinge(2000, 0.0005, start=1.0)
    log.do({"type": "track.extend", "track": "jaw", "times": more_t, "poses": more_p})
    log.do({"type": "trail.add", "trail": "inc", "node": "n1", "point": [0, -48, 44.7]})
    samples, points = trail_path(log.scene, "inc")
    assert len(samples) == MAX_TRAIL_SAMPLES and samples[-1] == more_t[-1]
    assert np.allclose(np.diff(samples), more_t[-1] / (MAX_TRAIL_SAMPLES - 1))
    assert points.shape == (MAX_TRAIL_SAMPLES, 3)


@pytest.mark.asyncio
async def test_a_long_track_and_trails_reach_everyone_durably(tmp_path):
    from lattice_core.codec import encode
    from lattice_core.demo import demo_model

    running = await serve(tmp_path)
    sha = await upload(running, encode(demo_model()))
    presenter = SessionClient(running.url, mint(running, "presenter"))
    editor = SessionClient(running.url, mint(running, "editor"))
    viewer = SessionClient(running.url, mint(running, "viewer"))
    try:
        for client in (presenter, editor, viewer):
            await client.connect()
        await presenter.submit({"type": "node.add", "node": "mandible", "model": sha})
        times, poses = hinge(5000, 0.0004)
        op = {"type": "track.add", "track": "jaw", "node": "mandible", "times": times,
              "poses": poses}  # fmt: skip
        seq = await send_track(presenter, op)
        trail = {"type": "trail.add", "trail": "inc", "node": "mandible", "point": [0, -48, 44.7],
                 "name": "Lower incisor"}  # fmt: skip
        for refused in (editor, viewer):
            with pytest.raises(OpRejected, match=r"may not send trail\.add"):
                await refused.submit(trail)
            with pytest.raises(OpRejected, match=r"may not send track\.extend"):
                await refused.submit({"type": "track.extend", "track": "jaw", "times": [9.0],
                                      "poses": [Q]})  # fmt: skip
        seq = await presenter.submit(trail)
        await viewer.wait_seq(seq)
        assert viewer.scene.tracks["jaw"].times == tuple(times)
        assert viewer.scene.part(PART)["inc"].name == "Lower incisor"
        live = running.server.rooms["s1"].committed_scene
        assert viewer.scene_hash() == editor.scene_hash() == scene_hash(live)
        late = SessionClient(running.url, mint(running, "viewer"))
        await late.connect()  # from the snapshot
        assert late.scene.part(PART) == live.part(PART)
        assert late.scene.tracks == live.tracks
        await late.close()
    finally:
        for client in (presenter, editor, viewer):
            await client.close()
        await running.stop()  # commits everything queued, the leaves included
    live = running.server.rooms["s1"].committed_scene
    store = SqliteOpLog(tmp_path / "data" / "session.db")
    try:
        records = [msgpack.unpackb(r.data, raw=False) for r in await store.read("s1", 0)]
    finally:
        await store.close()
    assert [r["type"] for r in records].count("track.extend") == 2
    scene = EMPTY_SCENE
    for record in records:
        scene = apply(scene, record)
    assert scene_hash(scene) == scene_hash(live)  # replayed from the log
    again = await start_server(ServerConfig(tmp_path / "data"))  # a restart reads it back
    try:
        room = await again.server.room("s1")
        assert scene_hash(room.committed_scene) == scene_hash(live)
    finally:
        await again.stop()


def test_server_still_reproduces_the_frozen_motion_records_and_paths():
    """tests/golden/v1/parts/motion.json, which the browser's port is checked against."""
    import json
    from pathlib import Path

    golden = json.loads(
        (Path(__file__).parent / "golden" / "v1" / "parts" / "motion.json").read_text()
    )
    scene = EMPTY_SCENE
    for k, step in enumerate(golden["steps"]):
        record = msgpack.unpackb(bytes.fromhex(step["record"]), raw=False)
        scene = apply(scene, record)
        assert scene_hash(scene) == step["hash"], f"after record {k} ({record['type']})"
    assert encode_scene(scene).hex() == golden["snapshot"]
    assert sorted(golden["paths"]) == sorted(scene.part(PART))
    for trail, want in golden["paths"].items():
        times, points = trail_path(scene, trail)
        assert times.tolist() == want["times"]
        assert np.abs(points.ravel() - want["points"]).max() < 1e-12


@pytest.mark.asyncio
async def test_lattice_view_draws_the_trails(tmp_path):
    import os

    from PIL import Image

    from lattice_core.codec import encode
    from lattice_core.demo import demo_model

    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    from clients.viewer import screenshot

    running = await serve(tmp_path)
    sha = await upload(running, encode(demo_model()))
    host = SessionClient(running.url, mint(running, "host"))
    try:
        await host.connect()
        await host.submit({"type": "node.add", "node": "n", "model": sha})
        times, poses = hinge(21, 0.05)
        await host.submit(
            {"type": "track.add", "track": "t", "node": "n", "times": times, "poses": poses}
        )
        link = running.server.link(mint(running, "viewer"))
        magenta = np.array([255, 0, 255])

        async def magenta_pixels(name: str) -> int:
            shot = np.asarray(Image.open(await screenshot(link, tmp_path / name, n=3)))
            return int((np.abs(shot[..., :3].astype(int) - magenta).max(axis=2) < 40).sum())

        assert await magenta_pixels("plain.png") == 0
        await host.submit({"type": "trail.add", "trail": "tip", "node": "n",
                           "point": [0, -40, 40], "color": [1, 0, 1]})  # fmt: skip
        assert await magenta_pixels("trail.png") > 50
    finally:
        await host.close()
        await running.stop()
