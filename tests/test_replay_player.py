"""Player: seeking backwards and forwards lands on the state of playing through; rates, pause,
step, loop on an injected clock; run() on real time; events; SessionClient on a Player."""

from __future__ import annotations

import asyncio
import random

import msgpack
import numpy as np
import pytest

from clients.client import SessionClient
from lattice_testkit.synthetic import synthetic_recording
from replay.format import Recording
from replay.mirror import PlayerFeed, client_for
from replay.player import INCREMENTAL_OPS, Player, transport_position
from session.clock import ManualClock
from session.ops import OpRejected
from session.scene import EMPTY_SCENE, Playback, Segment, apply, scene_hash


@pytest.fixture(scope="module")
def recording() -> Recording:
    # 3,000 ops over 10 minutes, a keyframe every 250 ops: jumps cross many keyframes, and
    # some exceed INCREMENTAL_OPS.
    data = asyncio.run(synthetic_recording(3000, 600.0, seed=9, keyframe_ops=250))
    return Recording.from_bytes(data)


@pytest.fixture(scope="module")
def through(recording) -> list[str]:
    """The scene hash after each op index, playing straight through with apply."""
    scene, out = EMPTY_SCENE, [scene_hash(EMPTY_SCENE)]
    for i in range(recording.n_ops):
        scene = apply(scene, msgpack.unpackb(recording.op_bytes(i)))
        out.append(scene_hash(scene))
    return out


def expected_index(recording: Recording, position: float) -> int:
    """Ops whose timestamp is at or before t0 + position (the documented rule)."""
    rel = recording.op_ts - recording.t0
    return int(np.count_nonzero(rel <= position))


def test_random_seeks_land_on_the_played_through_state(recording, through):
    clock = ManualClock()
    player = Player(recording, clock=clock)
    rng = random.Random(2)
    assert recording.n_ops > INCREMENTAL_OPS
    for _ in range(60):
        if rng.random() < 0.5:
            position = rng.choice((0.0, player.duration, rng.uniform(0, player.duration)))
            player.seek(position)
            assert player.index == expected_index(recording, position)
        else:
            seq = rng.randrange(0, recording.last_seq + 1)
            player.seek_seq(seq)
            assert player.seq == seq
        assert player.scene_hash() == through[player.index], player.index
    assert player.statistics().seeks > 10


def test_seek_to_each_keyframe_and_the_op_before_it(recording, through):
    player = Player(recording, clock=ManualClock())
    for keyframe in recording.keyframes:
        for seq in (keyframe.seq, keyframe.seq - 1, keyframe.seq + 1):
            if seq <= recording.last_seq:
                player.seek_seq(seq)
                assert player.scene_hash() == through[seq]
        assert keyframe.hash == through[keyframe.seq]


def test_step_forward_and_back(recording, through):
    player = Player(recording, clock=ManualClock())
    player.seek_seq(1000)
    for count in (1, 1, 5, -1, -7, 300, -2999, 5000, -1):
        target = min(max(player.index + count, 0), recording.n_ops)
        player.step(count)
        assert player.index == target and player.scene_hash() == through[target]
        assert not player.playing
    # A pinned index holds while the transport is unchanged, even for ops sharing a timestamp.
    player.seek_seq(0)
    assert recording.op_ts[0] == recording.t0  # position 0 alone would include op 1
    player.update()
    assert player.index == 0 and player.scene is EMPTY_SCENE


def test_play_pause_rate_on_a_manual_clock(recording, through):
    clock = ManualClock(5000.0)
    player = Player(recording, clock=clock)
    assert player.position() == 0.0 and not player.playing
    player.play()
    clock.advance(10.0)
    player.update()
    assert player.position() == pytest.approx(10.0)
    assert player.index == expected_index(recording, 10.0)
    player.set_rate(4.0)
    clock.advance(5.0)
    assert player.update() is player.scene and player.position() == pytest.approx(30.0)
    assert player.scene_hash() == through[expected_index(recording, 30.0)]
    player.pause()
    clock.advance(100.0)
    player.update()
    assert player.position() == pytest.approx(30.0)
    player.play(rate=0.25)
    clock.advance(8.0)
    player.update()
    assert player.position() == pytest.approx(32.0) and player.rate == 0.25
    player.seek(100.0)  # keeps playing
    clock.advance(4.0)
    assert player.update() is player.scene and player.position() == pytest.approx(101.0)
    player.play(rate=16.0)
    clock.advance(1000.0)
    player.update()
    assert player.position() == player.duration and player.index == recording.n_ops
    assert player.scene_hash() == through[-1]
    player.play()  # at the end: starts over
    assert player.position() == 0.0


def test_loop_wraps_around(recording):
    clock = ManualClock()
    player = Player(recording, clock=clock)
    player.seek(player.duration - 1.0)
    player.play(loop=True)
    clock.advance(3.0)
    player.update()
    assert player.position() == pytest.approx(2.0)
    assert player.index == expected_index(recording, player.position())


BAD = [
    ("rate 0", lambda p: p.set_rate(0), r"rate=0 is outside"),
    ("rate 17", lambda p: p.set_rate(17), r"rate=17 is outside"),
    ("rate nan", lambda p: p.play(rate=float("nan")), r"rate=nan is not a finite number"),
    ("rate str", lambda p: p.set_rate("2"), r"rate='2' is not a finite number"),
    ("rate bool", lambda p: p.set_rate(True), r"rate=True"),
    ("seek negative", lambda p: p.seek(-1.0), r"position=-1.0 must be finite and >= 0"),
    ("seek nan", lambda p: p.seek(float("nan")), r"position=nan must be finite"),
    ("seek str", lambda p: p.seek("1"), r"position='1' is not a number"),
    ("seq beyond", lambda p: p.seek_seq(10**6), r"seq=1000000 is outside 0..3000"),
    ("seq float", lambda p: p.seek_seq(1.0), r"seq=1.0 is not an integer"),
    ("step float", lambda p: p.step(0.5), r"count=0.5 is not an integer"),
    ("follow", lambda p: p.follow("x"), r"playback='x' is not a session.scene.Playback"),
    ("event", lambda p: p.on("tick", print), r"event='tick' is not one of op, seek, transport"),
]


@pytest.mark.parametrize(("call", "message"), [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_arguments(recording, call, message):
    player = Player(recording, clock=ManualClock())
    player.seek_seq(17)
    with pytest.raises(ValueError, match=message):
        call(player)
    assert player.seq == 17 and not player.playing  # nothing changed


def test_rate_range_covers_a_quarter_to_sixteen(recording):
    player = Player(recording, clock=ManualClock())
    for rate in (0.25, 0.5, 1.0, 2.0, 16.0, 1 / 16):
        player.set_rate(rate)
        assert player.rate == rate


def test_seek_beyond_the_end_clamps(recording, through):
    player = Player(recording, clock=ManualClock())
    player.seek(player.duration * 10)
    assert player.position() == player.duration and player.scene_hash() == through[-1]


def test_events(recording):
    clock = ManualClock()
    player = Player(recording, clock=clock)
    ops, seeks, transports = [], [], []

    def on_op(record, scene):
        ops.append((record["seq"], scene))

    player.on("op", on_op)
    player.on("seek", lambda scene, seq: seeks.append(seq))
    player.on("transport", transports.append)
    player.seek_seq(10)  # forward by a few ops: one op event each
    assert [s for s, _ in ops] == list(range(1, 11)) and ops[-1][1] is player.scene
    player.seek_seq(5)  # backward: a jump
    player.seek_seq(5 + INCREMENTAL_OPS + 1)  # far forward: a jump
    assert seeks == [5, 5 + INCREMENTAL_OPS + 1]
    assert len(transports) == 3 and all(isinstance(t, Playback) for t in transports)
    player.off("op", on_op)
    player.off("op", on_op)  # not registered any more: no error
    player.step()
    assert len(ops) == 10


def test_follow_an_external_transport_with_a_future_anchor(recording):
    clock = ManualClock(100.0)
    player = Player(recording, clock=clock)
    # As a session schedules a play 0.15 s ahead: paused at 20 s until 100.15, then playing.
    shared = Playback(Segment(True, 20.0, 2.0, 100.15), Segment(False, 20.0, 1.0, 90.0), False)
    player.follow(shared)
    assert player.position() == 20.0
    clock.advance(1.15)
    player.update()
    assert player.position() == pytest.approx(22.0)
    assert transport_position(shared, 101.15, player.duration) == player.position()


@pytest.mark.asyncio
async def test_run_applies_ops_on_time():
    # 40 ops over about 2 s of session time, played at 8x: done in about a quarter second.
    recording = Recording.from_bytes(await synthetic_recording(40, 2.0, seed=4))
    player = Player(recording)
    task = asyncio.create_task(player.run())
    try:
        player.play(rate=8.0)
        started = asyncio.get_running_loop().time()
        while player.index < recording.n_ops:
            await asyncio.sleep(0.01)
            assert asyncio.get_running_loop().time() - started < 5.0, player.statistics()
        elapsed = asyncio.get_running_loop().time() - started
        # Never early (the last op is due at duration / 8); late only by scheduling delays.
        assert recording.duration / 8.0 - 0.02 <= elapsed < recording.duration / 8.0 + 2.0
    finally:
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task


@pytest.mark.asyncio
async def test_session_client_on_a_player(recording, through):
    clock = ManualClock()
    player = Player(recording, clock=clock)
    client = client_for(player, n=2)
    assert client.feed.player is player and not client.connected
    ops, snapshots, states = [], [], []
    client.on("op", lambda record, scene: ops.append(record["seq"]))
    client.on("snapshot", lambda scene: snapshots.append(scene))
    client.on("state", states.append)
    await client.connect()
    await client.wait_synced(timeout=1)
    assert client.connected and client.session == "synthetic" and states == [True]
    assert client.seq == 0 and client.scene is player.scene
    player.seek_seq(12)
    assert ops == list(range(1, 13)) and client.seq == 12
    assert client.scene_hash() == through[12] == (await client.server_state())["hash"]
    player.seek_seq(3)
    assert client.seq == 3 and client.scene is snapshots[-1] and client.scene_hash() == through[3]
    player.seek(300.0)
    assert client.server_now() == pytest.approx(recording.t0 + 300.0)
    assert await client.sync_clock() == 0.0
    wait = asyncio.create_task(client.wait_seq(player.seq + 1, timeout=2))
    await asyncio.sleep(0)
    player.step()
    await wait
    with pytest.raises(OpRejected, match="forbidden: this client mirrors a feed"):
        client.send({"type": "chat.post", "text": "hello"})
    node = sorted(client.scene.nodes)[0]
    tri = await client.tessellation(node, n=1)
    assert len(tri.faces) > 0 and client.statistics().models_downloaded == 1
    with pytest.raises(ConnectionError):
        await client.download("/api/health")
    await client.close()
    assert not client.connected and states == [True, False]
    player.step()
    assert client.seq == player.seq - 1  # detached: no longer follows


def test_session_client_needs_a_url_or_a_feed(recording):
    with pytest.raises(ValueError, match="url is required"):
        SessionClient()
    with pytest.raises(ValueError, match="not both"):
        SessionClient("http://127.0.0.1:1", "t", feed=PlayerFeed(Player(recording)))


@pytest.mark.slow
def test_screenshot_of_a_recording(tmp_path, capsys):
    from lattice_cli import main

    path = tmp_path / "talk.lrec"
    path.write_bytes(asyncio.run(synthetic_recording(30, 10.0, seed=5)))
    out = tmp_path / "shot.png"
    argv = ["replay", str(path), "--screenshot", str(out), "--at", "5", "--n", "2"]
    assert main([*argv, "--size", "160x120"]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    from PIL import Image

    pixels = np.asarray(Image.open(out).convert("RGB"))
    assert pixels.shape == (120, 160, 3)
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 20  # the models, not just background
