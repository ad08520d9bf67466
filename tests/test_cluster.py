"""Several server processes on one real redis-server (session.cluster): one owner per session,
the others follow it; clients on any process see the same session."""

from __future__ import annotations

import asyncio
import signal

import pytest
import pytest_asyncio

from clients.client import SessionClient
from session.auth import TokenSigner
from session.cli import ensure_session
from session.ops import OpRejected
from session.store_redis import secret_from_redis, sync_client
from tests.redis_support import RedisServer
from tests.server_support import spawn_server

LEASE_MS = "600"


@pytest_asyncio.fixture
async def redis_url(tmp_path):
    server = RedisServer(tmp_path / "redis").start()
    yield server.url
    server.stop()


def signer_of(url: str) -> TokenSigner:
    client = sync_client(url)
    try:
        return TokenSigner(secret_from_redis(client, "lattice"))
    finally:
        client.close()


async def spawn_processes(tmp_path, url: str, count: int):
    procs = []
    for i in range(count):
        procs.append(
            await spawn_server(tmp_path / f"data{i}", "--store", url, "--redis-lease-ms", LEASE_MS)
        )
    return procs


async def stop(procs) -> None:
    for proc, _ in procs:
        if proc.returncode is None:
            proc.send_signal(signal.SIGTERM)
    for proc, _ in procs:
        await asyncio.wait_for(proc.wait(), 20)


async def settle(clients: list[SessionClient], timeout: float = 10.0) -> None:
    """Until every client mirrors the same seq (the highest any of them has)."""
    deadline = asyncio.get_running_loop().time() + timeout
    while True:
        target = max(c.seq for c in clients)
        if all(c.seq == target for c in clients):
            await asyncio.sleep(0.3)
            if max(c.seq for c in clients) == target:
                return
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError([c.seq for c in clients])
        await asyncio.sleep(0.05)


@pytest.mark.asyncio
async def test_two_processes_serve_one_session(tmp_path, redis_url):
    await ensure_session(None, "s1", store_url=redis_url)
    signer = signer_of(redis_url)
    procs = await spawn_processes(tmp_path, redis_url, 2)
    (_, url_a), (_, url_b) = procs
    host = SessionClient(url_a, signer.mint("s1", "host", participant="p-host"))
    viewer = SessionClient(url_b, signer.mint("s1", "viewer", participant="p-view"))
    presenter = SessionClient(url_b, signer.mint("s1", "presenter", participant="p-pres"))
    clients = [host, viewer, presenter]
    try:
        for client in clients:
            await client.connect()
        # An op sent to the follower is sequenced by the owner and acked where it was sent.
        seq = await presenter.submit({"type": "chat.post", "text": "from b"})
        await host.wait_seq(seq)
        assert host.scene.chat[-1].text == "from b"
        seq = await host.submit({"type": "chat.post", "text": "from a"})
        await viewer.wait_seq(seq)
        # Roles are the owner's: a viewer on the follower is refused there too.
        with pytest.raises(OpRejected, match="role viewer may not send"):
            await viewer.submit({"type": "playback.play"})
        # The same op again (a resend) is applied once.
        cseq = presenter.send({"type": "chat.post", "text": "once"})
        first = await presenter.wait_acked(cseq)
        await settle(clients)
        assert sum(m.text == "once" for m in host.scene.chat) == 1 and first > 0
        # Ephemeral frames cross processes.
        got = asyncio.get_running_loop().create_future()
        viewer.on("ephemeral", lambda frame: got.done() or got.set_result(frame))
        host.send_ephemeral("pointer", anchor=None)
        frame = await asyncio.wait_for(got, 5)
        assert frame["by"] == "p-host" and frame["kind"] == "pointer"
        await settle(clients)
        assert len({c.scene_hash() for c in clients}) == 1
        online = {p for p, person in host.scene.participants.items() if person.online}
        assert online == {"p-host", "p-view", "p-pres"}
        # A kick on the owner closes the kicked participant's connection on the follower.
        await host.submit({"type": "participant.kick", "participant": "p-view"})
        for _ in range(100):
            if viewer.error is not None:
                break
            await asyncio.sleep(0.05)
        assert viewer.error is not None and viewer.error.close_code == 4003
    finally:
        for client in clients:
            await client.close()
        await stop(procs)
