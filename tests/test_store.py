"""Conformance suite for op-log backends (every OpLog must pass it), plus SQLite durability."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Callable
from pathlib import Path

import pytest
import pytest_asyncio

from session.store import (
    SNAPSHOT_KEEP,
    FencedError,
    LogRecord,
    MemoryOpLog,
    OpLog,
    OrderError,
    SessionExists,
    SessionNotFound,
    SqliteOpLog,
)
from tests.redis_support import RedisServer

Factory = Callable[[Path], OpLog]


def _redis_log(tmp: Path) -> OpLog:
    from session.store_redis import RedisOpLog, connect

    # One server for the whole run; each test has keys of its own (a fresh prefix).
    return RedisOpLog(connect(_REDIS.url), node="test", prefix=f"t{tmp.name}", retain=5)


BACKENDS: dict[str, Factory] = {
    "memory": lambda tmp: MemoryOpLog(),
    "sqlite": lambda tmp: SqliteOpLog(tmp / "log.db"),
    "redis": _redis_log,
}
_REDIS: RedisServer


@pytest.fixture(scope="module")
def redis_server(tmp_path_factory):
    global _REDIS
    _REDIS = RedisServer(tmp_path_factory.mktemp("redis")).start()
    yield _REDIS
    _REDIS.stop()


def records(start: int, count: int, ts: float = 1.0) -> list[LogRecord]:
    return [LogRecord(s, ts + s, f"op{s}".encode()) for s in range(start, start + count)]


@pytest_asyncio.fixture(params=sorted(BACKENDS))
async def store(request, tmp_path) -> AsyncIterator[OpLog]:
    if request.param == "redis":
        request.getfixturevalue("redis_server")
    log = BACKENDS[request.param](tmp_path)
    yield log
    await log.close()


@pytest.mark.asyncio
async def test_sessions(store):
    info = await store.create_session("b", created=5.0, meta={"name": "x"})
    await store.create_session("a", created=6.0)
    assert (info.epoch, info.head, info.meta) == (0, 0, {"name": "x"})
    with pytest.raises(SessionExists):
        await store.create_session("a", created=7.0)
    assert [i.session for i in await store.list_sessions()] == ["a", "b"]
    assert await store.get_session("zz") is None
    with pytest.raises(SessionNotFound):
        await store.acquire("zz")
    with pytest.raises(SessionNotFound):
        await store.read("zz", 0)


@pytest.mark.asyncio
async def test_append_is_ordered(store):
    await store.create_session("s", created=0.0)
    epoch = await store.acquire("s")
    await store.append("s", epoch, records(1, 3))
    with pytest.raises(OrderError, match="expected 4"):
        await store.append("s", epoch, records(5, 1))  # gap
    with pytest.raises(OrderError):
        await store.append("s", epoch, records(3, 2))  # overlap
    with pytest.raises(OrderError):
        await store.append("s", epoch, [LogRecord(4, 0.0, b""), LogRecord(6, 0.0, b"")])
    await store.append("s", epoch, records(4, 2))
    got = await store.read("s", 0)
    assert [r.seq for r in got] == [1, 2, 3, 4, 5]
    assert got[2] == LogRecord(3, 4.0, b"op3")
    assert [r.seq for r in await store.read("s", 2, limit=2)] == [3, 4]
    assert await store.read("s", 5) == []
    assert (await store.get_session("s")).head == 5


@pytest.mark.asyncio
async def test_epoch_fencing(store):
    await store.create_session("s", created=0.0)
    old = await store.acquire("s")
    await store.append("s", old, records(1, 2))
    new = await store.acquire("s")
    assert new == old + 1
    with pytest.raises(FencedError, match=f"epoch {old} is fenced"):
        await store.append("s", old, records(3, 1))
    with pytest.raises(FencedError):
        await store.put_snapshot("s", old, 2, b"snap")
    await store.append("s", new, records(3, 1))
    assert (await store.get_session("s")).epoch == new
    assert len(await store.read("s", 0)) == 3  # the fenced write left nothing behind


@pytest.mark.asyncio
async def test_snapshots(store):
    await store.create_session("s", created=0.0)
    epoch = await store.acquire("s")
    assert await store.latest_snapshot("s") is None
    await store.append("s", epoch, records(1, 10))
    with pytest.raises(OrderError, match="beyond head"):
        await store.put_snapshot("s", epoch, 11, b"x")
    for seq in range(1, 8):
        await store.put_snapshot("s", epoch, seq, f"snap{seq}".encode())
    snap = await store.latest_snapshot("s")
    assert (snap.seq, snap.epoch, snap.data) == (7, epoch, b"snap7")
    await store.put_snapshot("s", epoch, 3, b"late")  # an older one never becomes the latest
    assert (await store.latest_snapshot("s")).seq == 7
    assert SNAPSHOT_KEEP >= 1


@pytest.mark.asyncio
async def test_concurrent_appends_keep_order(store):
    """Appends issued back to back without waiting commit in order (and, in SQLite, share
    transactions: group commit)."""
    await store.create_session("s", created=0.0)
    await store.create_session("t", created=0.0)
    es, et = await store.acquire("s"), await store.acquire("t")
    tasks = []
    for i in range(50):
        tasks.append(asyncio.create_task(store.append("s", es, records(1 + 2 * i, 2))))
        tasks.append(asyncio.create_task(store.append("t", et, records(1 + i, 1))))
    await asyncio.gather(*tasks)
    assert [r.seq for r in await store.read("s", 0)] == list(range(1, 101))
    assert [r.seq for r in await store.read("t", 0)] == list(range(1, 51))
    stats = store.statistics()
    assert stats.records >= 150
    if isinstance(store, SqliteOpLog):
        assert stats.commits < 100 and stats.largest_batch > 2


@pytest.mark.asyncio
async def test_sqlite_survives_reopen_and_fences_across_instances(tmp_path):
    path = tmp_path / "log.db"
    first = SqliteOpLog(path)
    await first.create_session("s", created=1.0, meta={"k": 1})
    e1 = await first.acquire("s")
    await first.append("s", e1, records(1, 5))
    await first.put_snapshot("s", e1, 5, b"snap")
    second = SqliteOpLog(path)  # e.g. a restarted server while the old one still runs
    e2 = await second.acquire("s")
    with pytest.raises(FencedError):
        await first.append("s", e1, records(6, 1))
    await second.append("s", e2, records(6, 1))
    await first.close()
    await second.close()
    third = SqliteOpLog(path)
    info = await third.get_session("s")
    assert (info.head, info.epoch, info.meta) == (6, e2, {"k": 1})
    assert [r.data for r in await third.read("s", 4)] == [b"op5", b"op6"]
    assert (await third.latest_snapshot("s")).data == b"snap"
    await third.close()


@pytest.mark.asyncio
async def test_sqlite_uses_wal_and_full_sync(tmp_path):
    import sqlite3

    log = SqliteOpLog(tmp_path / "log.db")
    await log.create_session("s", created=0.0)
    await log.close()
    db = sqlite3.connect(tmp_path / "log.db")
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    db.close()

    # synchronous is a setting of each connection: read it on the store's own, on its thread.
    settings: list[tuple[str, int]] = []

    class Probed(SqliteOpLog):
        def _connect(self) -> sqlite3.Connection:
            db = super()._connect()
            mode = db.execute("PRAGMA journal_mode").fetchone()[0]
            settings.append((mode, db.execute("PRAGMA synchronous").fetchone()[0]))
            return db

    probed = Probed(tmp_path / "log.db")
    await probed.close()
    assert settings == [("wal", 2)]  # 2 = FULL: every commit is fsynced


# -- Redis only: leases, trimming, durability, outages ------------------------------------------


def _redis(server: RedisServer, node: str, **options):
    from session.store_redis import RedisOpLog, connect

    return RedisOpLog(connect(server.url), node=node, prefix="lease", **options)


@pytest.mark.asyncio
async def test_redis_lease_has_one_owner_and_fences_the_old_one(redis_server):
    from session.store_redis import LeaseHeld

    a = _redis(redis_server, "node-a", lease_ms=300)
    b = _redis(redis_server, "node-b", lease_ms=300)
    try:
        await a.create_session("owned", created=0.0)
        epoch_a = await a.acquire("owned")
        with pytest.raises(LeaseHeld, match="owned by node-a"):
            await b.acquire("owned")
        assert await a.renew("owned", epoch_a)
        assert await a.owner("owned") == f"node-a:{epoch_a}"
        await a.append("owned", epoch_a, records(1, 3))
        await asyncio.sleep(0.4)  # a stops renewing (paused): its lease lapses
        epoch_b = await b.acquire("owned")
        assert epoch_b == epoch_a + 1
        assert not await a.renew("owned", epoch_a)  # a finds out it lost the lease
        with pytest.raises(FencedError, match=f"epoch {epoch_a} is fenced"):
            await a.append("owned", epoch_a, records(4, 1))  # and cannot append any more
        await b.append("owned", epoch_b, records(4, 2))
        assert [r.seq for r in await b.read("owned", 0)] == [1, 2, 3, 4, 5]
        await b.release("owned", epoch_b)
        assert await a.owner("owned") is None  # released: a takes over at once
        assert await a.acquire("owned") == epoch_b + 1
    finally:
        await a.close()
        await b.close()


@pytest.mark.asyncio
async def test_redis_trims_the_stream_behind_snapshots_and_still_reads_everything(redis_server):
    log = _redis(redis_server, "node-t", retain=100)
    try:
        await log.create_session("long", created=0.0)
        epoch = await log.acquire("long")
        for start in range(1, 10_001, 500):
            await log.append("long", epoch, records(start, 500))
            await log.put_snapshot("long", epoch, start + 499, b"snap")
        length = await log.client.xlen(log.key("long", "log"))
        assert length <= 100 + 500, length  # bounded by the retention, not the history
        everything = await log.read("long", 0)
        assert [r.seq for r in everything] == list(range(1, 10_001))
        assert everything[1234].data == b"op1235"
        assert [r.seq for r in await log.read("long", 4095, limit=3)] == [4096, 4097, 4098]
        assert [r.seq for r in await log.read("long", 9990)] == list(range(9991, 10_001))
    finally:
        await log.close()


@pytest.mark.asyncio
async def test_redis_acked_records_survive_a_redis_kill_and_an_outage_is_reported(tmp_path):
    from session.store_redis import StoreUnavailable, durability

    server = RedisServer(tmp_path / "redis").start()
    log = _redis(server, "node-k")
    try:
        report = await durability(log.client)
        assert report.durable and "fsyncs its append-only file" in report.describe()
        await log.create_session("k", created=0.0)
        epoch = await log.acquire("k")
        await log.append("k", epoch, records(1, 200))  # returned: fsynced
        server.kill()
        with pytest.raises(StoreUnavailable, match="unreachable"):
            await log.append("k", epoch, records(201, 1))
        server.start()  # on the same port, from its append-only file
        assert [r.seq for r in await log.read("k", 0)] == list(range(1, 201))
        await log.append("k", epoch, records(201, 1))
    finally:
        await log.close()
        server.stop()


@pytest.mark.asyncio
async def test_redis_durability_is_reported_as_it_is(tmp_path):
    from session.store_redis import durability

    server = RedisServer(tmp_path / "redis", appendfsync="everysec").start()
    log = _redis(server, "node-d")
    try:
        report = await durability(log.client)
        assert not report.durable
        assert "NOT durable" in report.describe() and "appendfsync=everysec" in report.describe()
    finally:
        await log.close()
        server.stop()


def test_a_redis_password_is_refused_on_the_command_line():
    from session.store_redis import connect

    with pytest.raises(ValueError, match="LATTICE_REDIS_PASSWORD"):
        connect("rediss://user:secret@127.0.0.1:6379/0")
    with pytest.raises(ValueError, match="expected redis://"):
        connect("http://127.0.0.1:6379")
