"""A lesson given in a live conference and replayed from its recording: a presenter walks the
cleft-lip lesson (forwards, back, and off the lesson) while a viewer follows; the viewer may
not lead; the recording exported from the server replays with the server's scene hash at every
step, the current step and the shown nodes of each step included."""

from __future__ import annotations

import pytest

from clients.client import SessionClient
from replay.player import Player
from replay.recorder import export_data_dir
from session.ops import OpRejected
from session.optypes.lesson import lesson_of
from session.scene import scene_hash
from session.server import ServerConfig, start_server
from tests.lesson_support import build_lesson


@pytest.mark.asyncio
async def test_a_recorded_lesson_replays_with_the_same_scene_hash_at_every_step(tmp_path):
    data = tmp_path / "data"
    running = await start_server(ServerConfig(data))
    try:
        await running.server.create_session("s1")
        content = await build_lesson(running.server)
        room = running.server.rooms["s1"]
        signer = running.server.signer
        presenter = SessionClient(running.url, signer.mint("s1", "presenter", name="Surgeon"))
        viewer = SessionClient(running.url, signer.mint("s1", "viewer", name="Trainee"))
        await presenter.connect()
        await viewer.connect()
        with pytest.raises(OpRejected, match=r"role viewer may not send lesson\.go"):
            await viewer.submit({"type": "lesson.go", "step": "design"})
        order = [s["step"] for s in content["lesson"]["steps"]]
        walk = [*order, "flaps", "design", None, "repaired"]  # back twice, off, and to the end
        steps: list[tuple[int, str | None, str]] = []
        for step in walk:
            seq = await presenter.submit({"type": "lesson.go", "step": step})
            await viewer.wait_seq(seq)
            assert room.committed_scene is not None
            live = scene_hash(room.committed_scene)
            assert viewer.scene_hash() == live  # the viewer follows, step by step
            assert lesson_of(viewer.scene).current == step
            steps.append((seq, step, live))
        await presenter.close()
        await viewer.close()
        recording = tmp_path / "lesson.lrec"
        await export_data_dir(data, "s1", recording, keyframe_ops=5)
    finally:
        await running.stop()
    player = Player.open(recording)
    for seq, step, live in steps:
        scene = player.seek_seq(seq)
        assert player.scene_hash() == live, f"step {step} (seq {seq}) replays differently"
        assert lesson_of(scene).current == step
        if step is None:
            continue
        wanted = dict(next(s for s in content["lesson"]["steps"] if s["step"] == step)["nodes"])
        shown = {k: n.opacity for k, n in scene.nodes.items() if n.visible}
        assert shown == wanted
    # Stepping backwards through the recording gives the same scenes as going forwards.
    for seq, step, live in reversed(steps):
        player.seek_seq(seq)
        assert player.scene_hash() == live, f"step {step} (seq {seq}) backwards"
