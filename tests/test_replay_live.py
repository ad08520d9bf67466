"""Live replay: POST /api/replays opens a replay session; a host and an audience of clients
follow it; the host's play, rate, seek and pause are ordinary ops, and every viewer (a late
joiner too) shows the same moment, equal to a local player at the expected position. Also the
HTTP errors, and ``lattice replay --serve`` in a subprocess."""

from __future__ import annotations

import asyncio
import hashlib
import os
import signal
import sys
from pathlib import Path

import aiohttp
import pytest

from clients.client import SessionClient
from lattice_testkit.synthetic import synthetic_recording
from replay.format import Recording, RecordingError
from replay.live import ReplayFollower, replay_position
from replay.mirror import client_for
from replay.player import Player
from session.clock import ManualClock
from session.ops import OpRejected
from session.protocol import Limits
from session.server import ServerConfig, start_server

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def lrec() -> bytes:
    return asyncio.run(synthetic_recording(1500, 300.0, seed=21, keyframe_ops=100))


async def _post(http, running, data: bytes, token: str, **query) -> tuple[int, dict]:
    async with http.post(
        running.url + "/api/replays",
        data=data,
        params=query,
        headers={"Authorization": f"Bearer {token}"},
    ) as resp:
        return resp.status, await resp.json()


@pytest.mark.asyncio
async def test_an_audience_stays_on_the_hosts_moment(tmp_path, lrec):
    clock = ManualClock(2_000_000.0)
    limits = Limits(rate=100_000.0, burst=100_000)
    running = await start_server(ServerConfig(tmp_path, clock=clock, limits=limits), port=0)
    signer = running.server.signer
    clients: list[SessionClient] = []
    try:
        async with aiohttp.ClientSession() as http:
            status, info = await _post(
                http, running, lrec, signer.mint("*", "host"), session="talk", name="Lecture"
            )
        assert status == 201, info
        assert info["session"] == "talk" and info["replay"] == hashlib.sha256(lrec).hexdigest()
        recording = Recording.from_bytes(lrec)
        assert info["ops"] == recording.n_ops and info["duration"] == recording.duration

        async def join(role: str) -> ReplayFollower:
            client = SessionClient(running.url, signer.mint("talk", role), clock=clock)
            clients.append(client)
            await client.connect()
            return await ReplayFollower.open(client)

        host = await join("host")
        audience = [await join("viewer") for _ in range(3)]
        reference = Player(recording, clock=ManualClock())

        async def check(expected: float, followers: list[ReplayFollower]) -> None:
            """Every follower shows the moment at ``expected`` s, now (on the shared clock)."""
            head = host.client.seq
            for f in followers:
                await f.client.wait_seq(head, timeout=5)
            states = set()
            for f in followers:
                f.update()
                assert f.position() == pytest.approx(expected, abs=1e-6)
                states.add((f.player.seq, f.player.scene_hash()))
            reference.seek(expected)
            assert states == {(reference.seq, reference.scene_hash())}

        everyone = [host, *audience]
        await check(0.0, everyone)  # a new replay session waits, paused at the start
        await host.play()  # starts 0.15 s after the server receives it (PLAY_LEAD)
        clock.advance(10.15)
        await check(10.0, everyone)
        await host.set_rate(4.0)
        clock.advance(5.0)
        await check(30.0, everyone)
        await host.seek(12.5)  # backwards, still playing at 4x
        await check(12.5, everyone)
        clock.advance(2.0)
        await check(20.5, everyone)
        late = await join("viewer")  # joins mid-play: a snapshot carries the transport
        everyone.append(late)
        await check(20.5, everyone)
        await host.pause()
        clock.advance(60.0)
        await check(20.5, everyone)
        await host.seek(250.0)  # forwards, across many keyframes, paused
        await check(250.0, everyone)
        await host.set_rate(0.25)
        await host.play()
        clock.advance(4.15)
        await check(251.0, everyone)
        await host.seek(recording.duration + 100.0)  # past the end: the last moment
        await check(recording.duration, everyone)

        # Viewers cannot drive the transport; they see the host's moment and nothing else.
        with pytest.raises(OpRejected, match=r"forbidden: role viewer may not send playback\.seek"):
            await audience[0].seek(1.0)
        playback = host.client.scene.playback
        now = clock.now()
        assert replay_position(playback, now, recording.duration) == recording.duration

        # A local mirror of a follower's player is an ordinary SessionClient.
        mirror = client_for(audience[1].player)
        await mirror.connect()
        assert mirror.scene_hash() == audience[1].player.scene_hash()
        await mirror.close()
        audience[2].close()
        await host.seek(5.0)
        await audience[0].client.wait_seq(host.client.seq, timeout=5)
        assert audience[2].player.position() == recording.duration  # no longer following

        status = await running.server.store.get_session("talk")
        assert status.meta["replay"] == info["replay"] and status.meta["name"] == "Lecture"
    finally:
        for client in clients:
            await client.close()
        await running.stop()


@pytest.mark.asyncio
async def test_replay_http_api(tmp_path, lrec):
    running = await start_server(ServerConfig(tmp_path), port=0)
    signer = running.server.signer
    admin = signer.mint("*", "host")
    try:
        await running.server.create_session("plain")
        async with aiohttp.ClientSession() as http:
            viewer = signer.mint("plain", "viewer")
            status, body = await _post(http, running, lrec, viewer)
            assert (status, body["error"]) == (403, "forbidden")
            status, body = await _post(http, running, b"LREC junk", admin)
            assert status == 400 and body["error"] == "bad_recording"
            assert "format version" in body["message"]
            status, body = await _post(http, running, lrec, admin, session="bad id!")
            assert (status, body["error"]) == (400, "bad_value")
            status, body = await _post(http, running, lrec[:-40], admin, autoplay="1")
            assert status == 201 and "recording stops at byte" in body["damage"]
            session = body["session"]
            status, body = await _post(http, running, lrec, admin, session=session)
            assert (status, body["error"]) == (409, "exists")

            url = running.url + f"/api/replays/{body and hashlib.sha256(lrec[:-40]).hexdigest()}"
            token = {"Authorization": f"Bearer {signer.mint(session, 'viewer')}"}
            async with http.get(url, headers=token) as resp:
                assert resp.status == 200 and await resp.read() == lrec[:-40]
                etag = resp.headers["ETag"]
            async with http.get(url, headers={**token, "If-None-Match": etag}) as resp:
                assert resp.status == 304
            async with http.get(url) as resp:
                assert resp.status == 401
            async with http.get(running.url + "/api/replays/" + "0" * 64, headers=token) as resp:
                assert resp.status == 404
            async with http.get(running.url + "/api/replays/../secret.key", headers=token) as resp:
                assert resp.status == 404
            async with http.get(running.url + f"/api/sessions/{session}", headers=token) as resp:
                state = await resp.json()
            assert state["meta"]["replay"] == hashlib.sha256(lrec[:-40]).hexdigest()
        room = running.server.rooms[session]
        assert room.scene.playback.current.playing  # autoplay
        # The embedded model can be fetched by its hash like any uploaded model.
        (sha,) = Recording.from_bytes(lrec).models
        assert running.server.models.entry(sha) is not None

        plain = SessionClient(running.url, signer.mint("plain", "viewer"))
        await plain.connect()
        with pytest.raises(RecordingError, match="'plain' is not a replay session"):
            await ReplayFollower.open(plain)
        await plain.close()
    finally:
        await running.stop()


@pytest.mark.slow
@pytest.mark.asyncio
async def test_lattice_replay_serve(tmp_path, lrec):
    path = tmp_path / "talk.lrec"
    path.write_bytes(lrec)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "lattice_cli",
        "replay",
        str(path),
        "--serve",
        "--port",
        "0",
        "--autoplay",
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        env=env,
    )
    try:
        lines = []
        async with asyncio.timeout(30):
            while len(lines) < 3:
                line = (await proc.stdout.readline()).decode()
                assert line, (await proc.stderr.read()).decode()
                lines.append(line.strip())
        assert "serving" in lines[0] and lines[1].startswith("host:   http://127.0.0.1:")
        viewer_link = lines[2].removeprefix("viewer: ")
        client = SessionClient(viewer_link)
        try:
            await client.connect()
            await client.sync_clock(samples=3)
            follower = await ReplayFollower.open(client)
            await asyncio.sleep(0.3)  # the autoplay starts PLAY_LEAD after the session opened
            assert follower.player.playing and follower.position() > 0.0
            follower.update()
            assert follower.player.seq > 0
        finally:
            await client.close()
    finally:
        proc.send_signal(signal.SIGINT)
        async with asyncio.timeout(15):
            assert await proc.wait() == 0
