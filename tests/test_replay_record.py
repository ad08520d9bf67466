"""Recording a real session: scripted SessionClients on a server (127.0.0.1, port 0) make
transforms, playback, annotations, chat, joins, leaves and a kick; it is recorded live and
exported from the running and the stopped server; the replay matches the server's scene hash at
every seq, hence at every keyframe and at the end. Plus the CLI of record and replay --info."""

from __future__ import annotations

import asyncio
import contextlib
import json
import random
import re
from pathlib import Path

import pytest

from clients.client import SessionClient
from lattice_cli import main
from replay.format import Recording
from replay.player import Player, verify
from replay.recorder import Recorder, export_data_dir, record_live_data_dir
from session.demo import jaw_track
from session.ops import IDENTITY
from session.protocol import Limits
from session.scene import scene_hash
from session.server import ServerConfig, start_server


def _moved(x: float, y: float = 0.0) -> list[float]:
    t = list(IDENTITY)
    t[3], t[7] = x, y
    return t


async def _until(predicate, timeout: float = 5.0) -> None:
    async with asyncio.timeout(timeout):
        while not predicate():
            await asyncio.sleep(0.005)


class Script:
    """Drives clients one step at a time and notes the server's committed hash after each."""

    def __init__(self, running) -> None:
        self.running = running
        self.server = running.server
        self.hashes: dict[int, str] = {}

    @property
    def room(self):
        return self.server.rooms["s1"]

    async def settle(self) -> None:
        await _until(lambda: self.room.committed == self.room.head)
        self.hashes[self.room.committed] = scene_hash(self.room.committed_scene)

    async def join(self, role: str, name: str) -> SessionClient:
        token = self.server.signer.mint("s1", role, name=name)
        client = SessionClient(self.running.url, token, reconnect=False)
        await client.connect()
        await self.settle()
        return client

    async def leave(self, client: SessionClient) -> None:
        before = self.room.head
        await client.close()
        await _until(lambda: self.room.head == before + 1)
        await self.settle()

    async def do(self, client: SessionClient, op: dict) -> int:
        seq = await client.submit(op)
        await self.settle()
        return seq


async def _scripted_session(script: Script, sha: str) -> None:
    times, poses = jaw_track()
    host = await script.join("host", "Dr. Alvarez")
    await script.do(host, {"type": "node.add", "node": "mandible", "model": sha, "name": "Jaw"})
    await script.do(host, {"type": "node.add", "node": "guide", "model": sha, "parent": "mandible"})
    await script.do(
        host,
        {"type": "track.add", "track": "jaw", "node": "mandible", "times": times, "poses": poses},
    )
    presenter = await script.join("presenter", "Dr. Baker")
    for i in range(4):
        await script.do(
            presenter, {"type": "node.transform", "node": "guide", "transform": _moved(i, -i)}
        )
    anchor = ["mandible", 3, 0.25, 0.75]
    await script.do(
        presenter,
        {"type": "annotation.add", "annotation": "a1", "anchor": anchor, "text": "left ramus"},
    )
    await script.do(presenter, {"type": "chat.post", "text": "Cut along the marked line"})
    editor = await script.join("editor", "Resident")
    await script.do(
        editor,
        {
            "type": "lattice.move",
            "node": "mandible",
            "indices": [0, 5, 9],
            "positions": [[0, 0, 1], [1, 2, 3], [4, 5, 6.5]],
        },
    )
    await script.do(
        editor,
        {"type": "lattice.weights", "node": "mandible", "target": "edge", "indices": [2],
         "weights": [0.0]},
    )  # fmt: skip
    await script.do(
        editor,
        {"type": "annotation.add", "annotation": "a2", "anchor": anchor, "text": "nerve?"},
    )
    await script.do(editor, {"type": "annotation.edit", "annotation": "a2", "text": "nerve"})
    await script.do(host, {"type": "playback.play", "loop": True})
    await script.do(host, {"type": "playback.rate", "rate": 2.0})
    await script.do(host, {"type": "playback.seek", "position": 1.0})
    await script.do(host, {"type": "playback.pause"})
    viewer = await script.join("viewer", "Student")
    await script.do(viewer, {"type": "chat.post", "text": "Why not a plate here?"})
    await script.leave(viewer)
    points = [[3, 0.1, 0.1], [3, 0.5, 0.2], [3, 0.9, 0.4]]
    await script.do(
        presenter,
        {"type": "incision.add", "incision": "cut1", "node": "mandible", "points": points},
    )
    await script.do(
        presenter,
        {"type": "incision.add", "incision": "cut2", "node": "guide", "points": points[:2]},
    )
    await script.do(presenter, {"type": "incision.remove", "incision": "cut2"})
    await script.do(
        host, {"type": "role.grant", "participant": viewer.participant, "role": "editor"}
    )
    await script.do(presenter, {"type": "node.opacity", "node": "guide", "opacity": 0.4})
    await script.do(presenter, {"type": "node.visibility", "node": "guide", "visible": False})
    await script.do(presenter, {"type": "node.color", "node": "mandible", "color": [1, 0.5, 0]})
    await script.leave(editor)
    intruder = await script.join("viewer", "Unknown")
    await script.do(host, {"type": "participant.kick", "participant": intruder.participant})
    await _until(lambda: not intruder.connected)
    await intruder.close()
    await script.do(host, {"type": "playback.play"})
    for i in range(3):
        await script.do(
            presenter, {"type": "node.transform", "node": "mandible", "transform": _moved(0, i)}
        )
    await script.do(presenter, {"type": "annotation.remove", "annotation": "a1"})
    await script.do(host, {"type": "node.remove", "node": "guide"})
    await script.leave(presenter)
    await script.leave(host)


@pytest.mark.asyncio
async def test_record_a_scripted_session_and_replay_it(tmp_path, demo_lat):
    data = tmp_path / "data"
    running = await start_server(
        ServerConfig(data, limits=Limits(rate=100_000.0, burst=100_000)), port=0
    )
    live_path, running_path, stopped_path = (tmp_path / f"{n}.lrec" for n in "lrs")
    partial: list[tuple[int, Recording]] = []

    def peek(recorder: Recorder) -> None:  # what a crash right now would leave behind
        partial.append((recorder.ops, Recording.read(live_path)))

    stop = asyncio.Event()
    try:
        await running.server.create_session("s1", name="Mandible planning")
        sha = (await asyncio.to_thread(running.server.models.put_lat, demo_lat)).sha256
        live = asyncio.create_task(
            record_live_data_dir(
                data, "s1", live_path, stop, poll=0.01, keyframe_ops=7, on_batch=peek
            )
        )
        script = Script(running)
        await _scripted_session(script, sha)
        head = script.room.committed
        assert sorted(script.hashes) == list(range(1, head + 1))  # every seq was observed
        stop.set()
        live_summary = await live
        summary = await export_data_dir(data, "s1", running_path, keyframe_ops=7)
        rows = await running.server.store.read("s1", 0)
    finally:
        stop.set()
        await running.stop()
    await export_data_dir(data, "s1", stopped_path, keyframe_ops=7)

    assert summary.ops == live_summary.ops == head >= 40
    assert running_path.read_bytes() == stopped_path.read_bytes() == live_path.read_bytes()
    recording = Recording.read(running_path)
    assert recording.damage is None and recording.header.meta["name"] == "Mandible planning"
    assert [recording.op_bytes(i) for i in range(head)] == [r.data for r in rows]
    assert list(recording.models) == [sha]

    hashes = script.hashes
    assert len(recording.keyframes) == summary.keyframes >= head // 7
    for keyframe in recording.keyframes:
        assert keyframe.hash == hashes[keyframe.seq]
    assert verify(recording).hash == hashes[head]
    player = Player(recording)
    for seq in range(head, 0, -1):  # backwards through every seq: jumps via keyframes
        player.seek_seq(seq)
        assert player.scene_hash() == hashes[seq], seq
    player.seek(player.duration)
    assert player.seq == head and player.scene_hash() == hashes[head]
    types = {recording.op(i)["type"] for i in range(head)}
    assert {"participant.join", "participant.leave", "participant.kick", "chat.post"} <= types
    assert {"playback.seek", "node.transform", "annotation.edit", "lattice.move"} <= types

    # While it was being written, the live file always played up to its last flushed record.
    assert partial
    for ops, cut in partial:
        assert cut.n_ops == ops and "ends without an index" in str(cut.damage)


@pytest.mark.asyncio
async def test_record_and_replay_info_on_the_command_line(tmp_path, demo_lat, capsys):
    data = tmp_path / "data"
    running = await start_server(ServerConfig(data), port=0)
    try:
        await running.server.create_session("s1")
        host = SessionClient(running.url, running.server.signer.mint("s1", "host"))
        await host.connect()
        rng = random.Random(1)
        for _ in range(5):
            await host.submit({"type": "chat.post", "text": f"note {rng.random():.3f}"})
        await host.close()
        await _until(lambda: running.server.rooms["s1"].committed == 7)  # join, 5 chats, leave
        out = tmp_path / "talk.lrec"
        argv = ["record", "--data", str(data), "--session", "s1", "-o", str(out)]
        assert await asyncio.to_thread(main, argv) == 0
        assert "7 ops (seq 1..7)" in capsys.readouterr().out
    finally:
        await running.stop()
    assert await asyncio.to_thread(main, ["replay", str(out), "--info", "--verify", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["ops"] == 7 and info["op_types"]["chat.post"] == 5 and info["damage"] is None
    assert info["verified"]["keyframes"] == 1
    assert await asyncio.to_thread(main, ["replay", str(out), "--info"]) == 0
    text = capsys.readouterr().out
    assert re.search(r"status +complete", text) and "chat.post 5" in text

    out.write_bytes(out.read_bytes()[:-30])
    assert await asyncio.to_thread(main, ["replay", str(out), "--info"]) == 0
    assert "DAMAGED: recording stops at byte" in capsys.readouterr().out

    bad = [
        (["record", "--data", str(tmp_path / "nowhere"), "--session", "s1", "-o", str(out)],
         "nowhere/session.db does not exist"),
        (["record", "--data", str(data), "--session", "s9", "-o", str(out)],
         "session 's9' is not in the store"),
        (["record", "--data", str(data), "--session", "s1", "-o", str(out), "--from-head"],
         "--from-head needs --follow"),
        (["replay", str(tmp_path / "missing.lrec"), "--info"], "No such file"),
        (["replay", str(data / "session.db"), "--info"], "not a .lrec file"),
        (["replay", str(out), "--serve", "--json"], "--verify and --json go with --info"),
    ]  # fmt: skip
    for argv, message in bad:
        assert await asyncio.to_thread(main, argv) == 2, argv
        assert message in capsys.readouterr().err
    assert not (tmp_path / "nowhere").exists()  # a mistyped --data creates nothing


@pytest.mark.asyncio
async def test_live_recording_from_the_head(tmp_path, demo_lat):
    data = tmp_path / "data"
    running = await start_server(ServerConfig(data), port=0)
    path = Path(tmp_path / "tail.lrec")
    stop = asyncio.Event()
    try:
        await running.server.create_session("s1")
        host = SessionClient(running.url, running.server.signer.mint("s1", "host"))
        await host.connect()
        for i in range(3):
            await host.submit({"type": "chat.post", "text": f"before {i}"})
        room = running.server.rooms["s1"]
        start, start_hash = room.committed, scene_hash(room.committed_scene)
        task = asyncio.create_task(
            record_live_data_dir(data, "s1", path, stop, from_head=True, poll=0.01)
        )
        await _until(lambda: path.exists() and path.stat().st_size > 0)
        for i in range(2):
            await host.submit({"type": "chat.post", "text": f"after {i}"})
        await _until(lambda: room.committed == start + 2)
        end_hash = scene_hash(room.committed_scene)
        await asyncio.sleep(0.05)
        stop.set()
        summary = await task
        await host.close()
    finally:
        stop.set()
        with contextlib.suppress(Exception):
            await running.stop()
    recording = Recording.read(path)
    assert recording.start_seq == start and summary.first_seq == start + 1
    assert recording.n_ops >= 2
    player = Player(recording)
    assert player.seq == start and player.scene_hash() == start_hash
    player.seek_seq(start + 2)
    assert player.scene_hash() == end_hash
    assert verify(recording).keyframes == len(recording.keyframes) >= 2
