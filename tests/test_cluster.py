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


async def _burst(client: SessionClient, acked: list, stop_at: asyncio.Event, tag: str) -> None:
    """Post chat ops as fast as acks allow (at most 50 in flight) until ``stop_at``."""
    window = asyncio.Semaphore(50)

    async def one(i: int) -> None:
        try:
            cseq = client.send({"type": "chat.post", "text": f"{tag} {i}"})
            acked.append((client.client_id, cseq, await client.wait_acked(cseq)))
        except OpRejected:
            pass  # in flight when its connection died: never acked
        finally:
            window.release()

    i = 0
    tasks = []
    while not stop_at.is_set():
        await window.acquire()
        tasks.append(asyncio.create_task(one(i)))
        i += 1
    await asyncio.gather(*tasks, return_exceptions=True)


async def _logged(url: str, session: str) -> dict[tuple[str, int], list[int]]:
    import msgpack

    from session.store_redis import RedisOpLog, connect

    store = RedisOpLog(connect(url), node="reader")
    try:
        seen: dict[tuple[str, int], list[int]] = {}
        for record in await store.read(session, 0):
            op = msgpack.unpackb(record.data, raw=False)
            if op["client"] is not None:
                seen.setdefault((op["client"], op["cseq"]), []).append(op["seq"])
        return seen
    finally:
        await store.close()


@pytest.mark.slow
@pytest.mark.asyncio
async def test_sigkill_of_the_owner_mid_burst_loses_no_acked_op(tmp_path, redis_url):
    await ensure_session(None, "s1", store_url=redis_url)
    signer = signer_of(redis_url)
    procs = await spawn_processes(tmp_path, redis_url, 3)
    (owner_proc, url_a), (_, url_b), (_, url_c) = procs
    # The first to come makes A the owner; it also writes, and when A dies it goes on through
    # the other processes with its unacked ops (join links name no process).
    first = SessionClient(url_a, signer.mint("s1", "host"), fallback_urls=[url_b, url_c])
    await first.connect()
    writers = [
        first,
        *(SessionClient(u, signer.mint("s1", "editor")) for u in (url_b, url_b, url_c, url_c)),
    ]
    viewer = SessionClient(url_c, signer.mint("s1", "viewer"))
    acked: list[tuple[str, int, int]] = []
    stop_at = asyncio.Event()
    try:
        for client in (*writers[1:], viewer):
            await client.connect()
        tasks = [
            asyncio.create_task(_burst(w, acked, stop_at, f"w{i}")) for i, w in enumerate(writers)
        ]
        while len(acked) < 300:
            await asyncio.sleep(0.01)
        epoch_before = viewer.epoch
        owner_proc.send_signal(signal.SIGKILL)
        killed_at = asyncio.get_running_loop().time()
        # An op sent after the kill is acked once another process has taken over.
        await asyncio.wait_for(writers[1].submit({"type": "chat.post", "text": "after"}), 10)
        failover = asyncio.get_running_loop().time() - killed_at
        await asyncio.sleep(0.5)
        stop_at.set()
        await asyncio.gather(*tasks)
        await settle([*writers, viewer])
        hashes = {c.scene_hash() for c in (*writers, viewer)}
        assert len(hashes) == 1
        logged = await _logged(redis_url, "s1")
        missing = [a for a in acked if logged.get(a[:2]) != [a[2]]]
        assert not missing, f"{len(missing)} acked ops not logged exactly once: {missing[:3]}"
        twice = [k for k, seqs in logged.items() if len(seqs) > 1]
        assert not twice, twice[:3]
        assert failover < 3.0, failover
        # A new owner, and every client knows it (a starved machine may see a second takeover
        # when the new owner's renewal comes late: still one owner at a time, fenced).
        assert viewer.epoch > epoch_before
        assert {c.epoch for c in (*writers, viewer)} == {viewer.epoch}
        print(f"failover {failover:.2f} s, {len(acked)} acked ops")
    finally:
        stop_at.set()
        for client in (*writers, viewer):
            await client.close()
        await stop(procs)


async def _epochs(url: str, session: str) -> list[int]:
    """The epoch of the owner that appended each record, in order."""
    from redis.asyncio import Redis

    client = Redis.from_url(url)
    try:
        return [int(f[b"e"]) for _, f in await client.xrange(f"lattice:{{{session}}}:log")]
    finally:
        await client.aclose()


@pytest.mark.slow
@pytest.mark.asyncio
async def test_a_paused_owner_is_fenced_when_it_wakes(tmp_path, redis_url):
    await ensure_session(None, "s1", store_url=redis_url)
    signer = signer_of(redis_url)
    procs = await spawn_processes(tmp_path, redis_url, 2)
    (owner_proc, url_a), (_, url_b) = procs
    on_owner = SessionClient(url_a, signer.mint("s1", "editor"))
    await on_owner.connect()  # the first to come: A owns
    on_follower = SessionClient(url_b, signer.mint("s1", "editor"))
    await on_follower.connect()
    acked: list[tuple[str, int, int]] = []
    stop_at = asyncio.Event()
    tasks = [
        asyncio.create_task(_burst(c, acked, stop_at, t))
        for c, t in ((on_owner, "a"), (on_follower, "b"))
    ]
    try:
        while len(acked) < 200:
            await asyncio.sleep(0.01)
        owner_proc.send_signal(signal.SIGSTOP)  # paused past its lease, mid-burst
        await asyncio.wait_for(on_follower.submit({"type": "chat.post", "text": "taken over"}), 10)
        owner_proc.send_signal(signal.SIGCONT)  # it wakes up believing it still owns
        await asyncio.sleep(2.0)
        stop_at.set()
        await asyncio.gather(*tasks)
        epochs = await _epochs(redis_url, "s1")
        assert max(epochs) == 2  # the follower took over from the paused owner
        new = epochs.index(max(epochs))
        assert all(e == max(epochs) for e in epochs[new:]), "the old owner appended after"
        logged = await _logged(redis_url, "s1")
        missing = [a for a in acked if logged.get(a[:2]) != [a[2]]]
        assert not missing, f"{len(missing)} acked ops not logged exactly once: {missing[:3]}"
    finally:
        stop_at.set()
        owner_proc.send_signal(signal.SIGCONT)
        for client in (on_owner, on_follower):
            await client.close()
        await stop(procs)


@pytest.mark.slow
@pytest.mark.asyncio
async def test_redis_killed_and_restarted_from_its_aof_loses_no_acked_op(tmp_path):
    redis = RedisServer(tmp_path / "redis").start()
    await ensure_session(None, "s1", store_url=redis.url)
    signer = signer_of(redis.url)
    procs = await spawn_processes(tmp_path, redis.url, 2)
    (_, url_a), (_, url_b) = procs
    writers = [SessionClient(u, signer.mint("s1", "editor")) for u in (url_a, url_b)]
    acked: list[tuple[str, int, int]] = []
    stop_at = asyncio.Event()
    try:
        for client in writers:
            await client.connect()
        tasks = [
            asyncio.create_task(_burst(c, acked, stop_at, f"w{i}")) for i, c in enumerate(writers)
        ]
        while len(acked) < 200:
            await asyncio.sleep(0.01)
        redis.kill()
        before = len(acked)
        await asyncio.sleep(1.0)
        assert len(acked) - before < 100  # nothing (beyond what was in flight) acked meanwhile
        redis.start()
        # Edits resume (a client that reconnected meanwhile waits out its backoff, up to 10 s).
        await asyncio.wait_for(writers[1].submit({"type": "chat.post", "text": "back"}), 45)
        stop_at.set()
        await asyncio.gather(*tasks)
        await settle(writers, timeout=20)
        assert writers[0].scene_hash() == writers[1].scene_hash()
        logged = await _logged(redis.url, "s1")
        missing = [a for a in acked if logged.get(a[:2]) != [a[2]]]
        assert not missing, f"{len(missing)} acked ops not logged exactly once: {missing[:3]}"
    finally:
        stop_at.set()
        for client in writers:
            await client.close()
        await stop(procs)
        redis.stop()


@pytest.mark.slow
@pytest.mark.asyncio
async def test_lattice_bots_spread_over_several_processes(tmp_path, redis_url):
    from clients.bots.config import RunConfig
    from clients.bots.options import options_for
    from clients.bots.runner import run

    signer = signer_of(redis_url)
    procs = await spawn_processes(tmp_path, redis_url, 2)
    urls = [url for _, url in procs]
    try:
        outcome = await run(
            RunConfig(
                url=urls[0],
                also=tuple(urls[1:]),
                scenario="conference",
                clients=8,
                duration=3.0,
                token=signer.mint("*", "host"),
                options=options_for("conference"),
            )
        )
        report = outcome.report
        assert report["passed"], report["failures"]
        assert report["converged"] is True and report["bots_joined"] == 8
        assert report["errors"] == 0 and report["gaps"] == 0 and report["duplicates"] == 0
    finally:
        await stop(procs)
