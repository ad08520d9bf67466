"""SessionClient against a real server: convergence under random interleaved ops with random
disconnects and resumes (hypothesis, seeded), exactly-once resends, restart and backoff,
local tessellation with caching, and the viewer's offscreen screenshot."""

from __future__ import annotations

import asyncio
import contextlib
import os
import random
import socket
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from clients.client import ClientRejected, SessionClient, WouldBlock, parse_link
from session.ops import IDENTITY, OpRejected
from session.protocol import Limits
from session.server import ServerConfig, start_server


async def serve(data: Path, port: int = 0, **config):
    limits = Limits(rate=100_000.0, burst=100_000)
    running = await start_server(ServerConfig(data, limits=limits, **config), port=port)
    if await running.server.store.get_session("s1") is None:
        await running.server.create_session("s1")
    return running


def test_parse_link():
    assert parse_link("http://127.0.0.1:8765/join#token=abc") == ("http://127.0.0.1:8765", "abc")
    assert parse_link("ws://h:1/ws?token=t") == ("http://h:1", "t")
    assert parse_link("https://h") == ("https://h", None)
    with pytest.raises(ValueError, match="is not an http"):
        parse_link("ftp://h")
    with pytest.raises(ValueError, match="no token"):
        SessionClient("http://h:1")


# -- convergence ----------------------------------------------------------------------------


def op_for(rng: random.Random, name: str, scene, sha: str) -> dict:
    nodes = sorted(scene.nodes)
    r = rng.random()
    if not nodes or r < 0.1:
        return {"type": "node.add", "node": f"n{rng.randrange(4)}", "model": sha}
    node = rng.choice(nodes)
    if r < 0.4:
        t = list(IDENTITY)
        t[3] = rng.uniform(-10, 10)
        return {"type": "node.transform", "node": node, "transform": t}
    if r < 0.55:
        return {
            "type": "annotation.add",
            "annotation": f"a-{name}-{rng.randrange(20)}",
            "anchor": [node, rng.randrange(700), rng.random(), rng.random()],
            "text": "x",
        }
    if r < 0.65:
        return {
            "type": "lattice.move",
            "node": node,
            "indices": [rng.randrange(184)],
            "positions": [[rng.random(), rng.random(), rng.random()]],
        }
    if r < 0.72:
        return {"type": "node.remove", "node": node}
    if r < 0.85:
        return {"type": "chat.post", "text": f"{name}: {rng.randrange(100)}"}
    if r < 0.92:
        return {"type": "playback.seek", "position": rng.uniform(0, 5)}
    return {"type": "node.opacity", "node": node, "opacity": rng.random()}


async def converge(tmp: Path, seed: int, n_clients: int, steps: int, sha_data: bytes) -> None:
    rng = random.Random(seed)
    running = await serve(tmp)
    try:
        sha = (await asyncio.to_thread(running.server.models.put_lat, sha_data)).sha256
        clients = [
            SessionClient(
                running.url,
                running.server.signer.mint("s1", "presenter"),
                backoff_base=0.005,
                backoff_cap=0.02,
                rng=random.Random(seed + i),
            )
            for i in range(n_clients)
        ]
        for c in clients:
            await c.connect()
        sent: dict[str, list[int]] = {c.client_id: [] for c in clients}
        for _ in range(steps):
            c = rng.choice(clients)
            action = rng.random()
            if action < 0.8:
                with contextlib.suppress(WouldBlock):
                    sent[c.client_id].append(c.send(op_for(rng, c.client_id, c.scene, sha)))
            elif action < 0.9:
                await c.drop_connection()  # network cut; resumes by itself
            else:
                await asyncio.sleep(rng.uniform(0, 0.01))
        outcomes = {}
        for c in clients:
            for cseq in sent[c.client_id]:
                try:
                    outcomes[(c.client_id, cseq)] = await asyncio.wait_for(c.wait_acked(cseq), 20)
                except OpRejected:
                    outcomes[(c.client_id, cseq)] = None  # rejected by the scene, e.g. a race
        state = None
        for c in clients:
            await c.wait_synced(timeout=20)
        head = running.server.rooms["s1"].committed
        for c in clients:
            await c.wait_seq(head, timeout=20)
        state = await clients[0].server_state()
        hashes = {c.scene_hash() for c in clients}
        assert hashes == {state["hash"]}, (seed, hashes, state)
        logged = {}
        for record in await running.server.store.read("s1", 0):
            op = msgpack.unpackb(record.data, raw=False)
            if op["client"] is not None:
                key = (op["client"], op["cseq"])
                assert key not in logged, f"{key} applied twice"
                logged[key] = op["seq"]
        for key, seq in outcomes.items():
            assert logged.get(key) == seq, key  # acked once at its seq; rejected never logged
        assert sum(c.statistics().resumes for c in clients) > 0
        for c in clients:
            await c.close()
    finally:
        await running.stop()


@settings(
    max_examples=6,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(seed=st.integers(0, 2**16), n_clients=st.integers(2, 4))
def test_clients_converge_under_random_ops_and_disconnects(
    tmp_path_factory, demo_lat, seed, n_clients
):
    tmp = tmp_path_factory.mktemp("converge")
    asyncio.run(converge(tmp, seed, n_clients, 150, demo_lat))


# -- exactly once, restart, backoff ---------------------------------------------------------


@pytest.mark.asyncio
async def test_resend_after_drop_is_exactly_once(tmp_path):
    running = await serve(tmp_path / "data")
    try:
        client = SessionClient(
            running.url, running.server.signer.mint("s1", "editor"), backoff_base=0.01
        )
        await client.connect()
        cseqs = [client.send({"type": "chat.post", "text": f"m{i}"}) for i in range(50)]
        await client.drop_connection()  # most of them are still in flight
        seqs = [await client.wait_acked(c) for c in cseqs]
        await client.wait_synced(timeout=10)
        texts = [m.text for m in client.scene.chat]
        assert texts.count("m0") == 1 and len([t for t in texts if t.startswith("m")]) == 50
        assert len(set(seqs) - {None}) == len([s for s in seqs if s is not None])
        assert client.acked_nowait(cseqs[-1]) == seqs[-1]
        with pytest.raises(WouldBlock):
            client.acked_nowait(10_000)
        with pytest.raises(OpRejected, match="is not finite"):
            client.send({"type": "node.opacity", "node": "n", "opacity": float("nan")})
        with pytest.raises(OpRejected) as info:
            await client.submit({"type": "node.opacity", "node": "nope", "opacity": 0.5})
        assert info.value.code == "not_found"
        await client.close()
    finally:
        await running.stop()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.asyncio
async def test_reconnects_with_backoff_across_a_restart(tmp_path):
    data = tmp_path / "data"
    port = free_port()
    running = await serve(data, port)
    client = SessionClient(
        running.url,
        running.server.signer.mint("s1", "editor"),
        backoff_base=0.01,
        backoff_cap=0.05,
        rng=random.Random(7),
    )
    await client.connect()
    first_epoch = client.epoch
    await client.submit({"type": "chat.post", "text": "before"})
    await running.stop()
    pending = client.send({"type": "chat.post", "text": "while down"})
    started = time.monotonic()
    await asyncio.sleep(0.4)
    attempts = client.statistics().reconnects
    # full jitter on [0, min(0.05, 0.01 * 2^k)]: at most 0.05 s apart, so several tries
    assert attempts >= 6, attempts
    running = await serve(data, port)
    try:
        seq = await asyncio.wait_for(client.wait_acked(pending), 10)
        await client.wait_synced(timeout=10)
        assert client.epoch == first_epoch + 1  # a new writer: fresh snapshot, not a tail
        assert [m.text for m in client.scene.chat] == ["before", "while down"]
        assert seq is not None
        assert time.monotonic() - started < 5
        await client.close()
    finally:
        await running.stop()


@pytest.mark.asyncio
async def test_rejected_token_stops_the_client(tmp_path):
    running = await serve(tmp_path / "data")
    try:
        client = SessionClient(running.url, "bogus.token", reconnect=True)
        with pytest.raises(ClientRejected) as info:
            await client.connect(timeout=5)
        assert info.value.code == "bad_token" and info.value.close_code == 4001
        await client.close()
    finally:
        await running.stop()


# -- tessellation and viewer ----------------------------------------------------------------


@pytest.mark.asyncio
async def test_local_tessellation_is_cached_and_warm(tmp_path, demo_lat):
    running = await serve(tmp_path / "data")
    try:
        sha = (await asyncio.to_thread(running.server.models.put_lat, demo_lat)).sha256
        client = SessionClient(running.url, running.server.signer.mint("s1", "presenter"), n=3)
        await client.connect()
        await client.submit({"type": "node.add", "node": "a", "model": sha})
        await client.submit({"type": "node.add", "node": "b", "model": sha})
        ta = await client.tessellation("a")
        tb = await client.tessellation("b")
        assert ta is tb  # one tessellation per (model, n)
        stats = client.statistics()
        assert (stats.models_downloaded, stats.tessellations) == (1, 1)
        await client.submit(
            {"type": "lattice.move", "node": "a", "indices": [0], "positions": [[0.0, 60.0, 5.0]]}
        )
        moved = await client.tessellation("a")
        assert moved is not ta and moved.faces.shape == ta.faces.shape
        assert not (moved.vertices == ta.vertices).all()
        assert await client.tessellation("b") is tb  # other nodes keep theirs
        assert await client.tessellation("a") is moved
        client.set_lod(5)
        fine = await client.tessellation("b")
        assert len(fine.faces) > len(tb.faces)
        stats = client.statistics()
        assert stats.models_downloaded == 1 and stats.tessellations == 3
        await client.close()
    finally:
        await running.stop()


@pytest.mark.asyncio
async def test_viewer_screenshot(tmp_path, demo_lat):
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    from clients.viewer import screenshot

    running = await serve(tmp_path / "data")
    try:
        sha = (await asyncio.to_thread(running.server.models.put_lat, demo_lat)).sha256
        host = SessionClient(running.url, running.server.signer.mint("s1", "host"))
        await host.connect()
        await host.submit({"type": "node.add", "node": "jaw", "model": sha})
        await host.submit(
            {
                "type": "annotation.add",
                "annotation": "a",
                "text": "here",
                "anchor": ["jaw", 0, 0.5, 0.5],
            }
        )
        await host.submit(
            {
                "type": "incision.add",
                "incision": "i",
                "node": "jaw",
                "points": [[0, 0.2, 0.2], [1, 0.8, 0.8], [2, 0.5, 0.5]],
            }
        )
        link = running.server.link(running.server.signer.mint("s1", "viewer"))
        out = await screenshot(link, tmp_path / "shot.png", n=3, size=(320, 240))
        from PIL import Image

        image = Image.open(out)
        assert image.size == (320, 240)
        assert len(np.unique(np.asarray(image.convert("L")))) > 10  # something was drawn
        await host.close()
    finally:
        await running.stop()


@pytest.mark.asyncio
async def test_wait_synced_fails_fast_once_a_non_reconnecting_client_lost_its_server(tmp_path):
    running = await serve(tmp_path / "data")
    client = SessionClient(running.url, running.server.signer.mint("s1", "viewer"), reconnect=False)
    await client.connect()
    await running.stop()
    with pytest.raises(ClientRejected, match="disconnected"):
        await client.wait_synced(timeout=5)
    await client.close()


@pytest.mark.asyncio
async def test_a_record_the_mirror_cannot_apply_triggers_a_resync_not_a_crash(tmp_path):
    running = await serve(tmp_path / "data")
    client = SessionClient(running.url, running.server.signer.mint("s1", "viewer"))
    try:
        await client.connect()
        before = client.scene
        bogus = {"seq": client.seq + 1, "type": "node.remove", "node": "nope", "by": "x", "st": 0.0}
        client._apply_ops([bogus])
        assert client.statistics().divergences == 1
        assert client.scene is before  # nothing half-applied
        await client.wait_synced(timeout=5)  # the fresh snapshot arrived
        assert client.connected and client.error is None
    finally:
        await client.close()
        await running.stop()


# -- what the welcome tells the client --------------------------------------------------------


class ScriptedServer:
    """A WebSocket endpoint that speaks just enough of the protocol to script what a client is
    told: each connection reads hello, sends ``welcomes[k]`` (None: no welcome) and closes with
    ``codes[k]``. The real server's welcome is tested in tests/test_server.py."""

    def __init__(self, welcomes: list[dict | None], codes: list[int]) -> None:
        self.welcomes, self.codes = welcomes, codes
        self.connections = 0
        self.url = ""

    async def __aenter__(self) -> ScriptedServer:
        from aiohttp import web

        async def ws_handler(request):
            ws = web.WebSocketResponse()
            await ws.prepare(request)
            k = min(self.connections, len(self.codes) - 1)
            self.connections += 1
            await ws.receive()  # hello
            welcome = self.welcomes[k]
            if welcome is not None:
                frame = {
                    "t": "welcome",
                    "v": 1,
                    "session": "s1",
                    "participant": "p1",
                    "role": "viewer",
                    "epoch": 1,
                    "head": 0,
                    "server_time": 0.0,
                    "mode": "resume",
                    "limits": {},
                    **welcome,
                }
                await ws.send_bytes(msgpack.packb(frame))
            await ws.close(code=self.codes[k])
            return ws

        app = web.Application()
        app.router.add_get("/ws", ws_handler)
        self._runner = web.AppRunner(app)
        await self._runner.setup()
        site = web.TCPSite(self._runner, "127.0.0.1", 0)
        await site.start()
        self.url = f"http://127.0.0.1:{self._runner.addresses[0][1]}"
        return self

    async def __aexit__(self, *exc) -> None:
        await self._runner.cleanup()


PERMISSIONS = {"ops": {"chat.post": ["host", "editor"]}, "eph": {"drag": ["host"]}, "own_only": {}}


@pytest.mark.asyncio
async def test_the_welcome_decides_which_close_codes_end_reconnecting():
    from session.protocol import CLOSE_FORBIDDEN

    # The first server does not count 4003 as fatal: the client reconnects; the second does.
    welcomes = [
        {"fatal_close_codes": [4001], "permissions": PERMISSIONS},
        {"fatal_close_codes": [CLOSE_FORBIDDEN]},
    ]
    async with ScriptedServer(welcomes, [CLOSE_FORBIDDEN, CLOSE_FORBIDDEN]) as server:
        client = SessionClient(server.url, "t", backoff_base=0.01, backoff_cap=0.02)
        with contextlib.suppress(ClientRejected, TimeoutError):
            await client.connect(timeout=5)
        for _ in range(200):
            if client.error is not None:
                break
            await asyncio.sleep(0.01)
        await client.close()
    assert server.connections == 2
    assert client.error is not None and client.error.close_code == CLOSE_FORBIDDEN
    assert client.fatal_close_codes == {CLOSE_FORBIDDEN}
    assert client.permissions == PERMISSIONS  # kept: the second welcome sent none


@pytest.mark.asyncio
async def test_before_any_welcome_the_protocol_codes_end_reconnecting():
    from session.protocol import CLOSE_UNAUTHORIZED

    async with ScriptedServer([None], [CLOSE_UNAUTHORIZED]) as server:
        client = SessionClient(server.url, "t", backoff_base=0.01, backoff_cap=0.02)
        with pytest.raises(ClientRejected):
            await client.connect(timeout=5)
        await client.close()
    assert server.connections == 1 and client.error.close_code == CLOSE_UNAUTHORIZED
    assert client.permissions is None


@pytest.mark.asyncio
async def test_a_malformed_close_code_list_is_ignored(caplog):
    from session.protocol import CLOSE_NO_SESSION

    welcomes = [{"fatal_close_codes": "all of them", "permissions": ["nope"]}]
    async with ScriptedServer(welcomes, [CLOSE_NO_SESSION]) as server:
        client = SessionClient(server.url, "t", backoff_base=0.01, backoff_cap=0.02)
        with contextlib.suppress(ClientRejected, TimeoutError):
            await client.connect(timeout=5)
        for _ in range(200):
            if client.error is not None:
                break
            await asyncio.sleep(0.01)
        await client.close()
    assert server.connections == 1  # the fallback list still holds 4004
    assert client.permissions is None
    assert "fatal_close_codes='all of them' is not a list of ints" in caplog.text


@pytest.mark.asyncio
async def test_the_client_keeps_what_the_real_server_welcomes_it_with(tmp_path):
    from session.optype import permissions
    from session.protocol import FATAL_CLOSE_CODES

    running = await serve(tmp_path / "data")
    client = SessionClient(running.url, running.server.signer.mint("s1", "viewer"))
    try:
        assert client.permissions is None  # nothing before the first welcome
        await client.connect()
        assert client.fatal_close_codes == frozenset(FATAL_CLOSE_CODES)
        assert client.permissions == permissions()
    finally:
        await client.close()
        await running.stop()
