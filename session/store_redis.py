"""The op log in Redis: one stream per session, fenced appends, a lease per session's owner.

Keys (``P`` is the key prefix, ``{S}`` the session id as a hash tag, so that in a Redis Cluster
every key of one session is on one shard):

    P:sessions          set of session ids
    P:{S}:info          hash: epoch, head, created, meta (JSON), archived (last archived seq)
    P:{S}:log           stream: one entry per record, id "<seq>-0", fields t (ts), d (bytes),
                        e (the epoch of the owner that appended it)
    P:{S}:snap          hash: seq, epoch, data (the latest snapshot)
    P:{S}:archive       list of zlib-compressed msgpack chunks of records trimmed from the stream
    P:{S}:archive-index list of "first:last" seqs, one per chunk
    P:{S}:lease         string "node:epoch" with an expiry: who owns the session now

Every write is one Lua script, so each is atomic, and each checks the caller's epoch against the
session's: a writer whose epoch is older (a paused owner whose lease lapsed and was taken) is
refused with :class:`~session.store.FencedError`. :meth:`RedisOpLog.acquire` takes the lease and
bumps the epoch only when nobody else holds the lease (:class:`LeaseHeld` otherwise).

Durability is Redis's: with ``appendonly yes`` and ``appendfsync always`` Redis fsyncs its AOF
before it answers, so an append that returned survives a crash of Redis; with ``wait_replicas``
the store also waits for that many replicas to have the write (``WAIT``). :func:`durability`
reads the server's configuration and says which of these holds.

Trimming: after each snapshot the stream keeps ``retain`` records behind it (the resume tail);
older ones move into compressed archive chunks, so the stream's memory stays bounded while
:meth:`RedisOpLog.read` still returns the whole history.
"""

from __future__ import annotations

import asyncio
import json
import os
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

import msgpack
import redis.asyncio as aioredis
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import RedisError, ResponseError
from redis.exceptions import TimeoutError as RedisTimeoutError

from session.store import (
    FencedError,
    LogRecord,
    OrderError,
    SessionExists,
    SessionInfo,
    SessionNotFound,
    Snapshot,
    StoreError,
    StoreStatistics,
    StoreUnavailable,
)

PASSWORD_ENV = "LATTICE_REDIS_PASSWORD"
ARCHIVE_CHUNK = 4096  # records per archive chunk


class LeaseHeld(StoreError):
    """Another process owns the session (its lease has not expired)."""

    def __init__(self, holder: str, ttl_ms: int) -> None:
        super().__init__(f"the session is owned by {holder} for {ttl_ms} ms more")
        self.holder = holder
        self.ttl_ms = ttl_ms


_CREATE = """
if redis.call('EXISTS', KEYS[1]) == 1 then return 0 end
redis.call('HSET', KEYS[1], 'epoch', 0, 'head', 0, 'created', ARGV[1], 'meta', ARGV[2],
           'archived', 0)
redis.call('SADD', KEYS[2], ARGV[3])
return 1
"""

_ACQUIRE = """
if redis.call('EXISTS', KEYS[1]) == 0 then return redis.error_reply('NOSESSION') end
local holder = redis.call('GET', KEYS[2])
if holder then
  local node = string.match(holder, '^(.*):%d+$')
  if node ~= ARGV[1] then
    return redis.error_reply('OWNED ' .. redis.call('PTTL', KEYS[2]) .. ' ' .. holder)
  end
end
local epoch = redis.call('HINCRBY', KEYS[1], 'epoch', 1)
redis.call('SET', KEYS[2], ARGV[1] .. ':' .. epoch, 'PX', ARGV[2])
return epoch
"""

_RENEW = """
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('PEXPIRE', KEYS[1], ARGV[2]) end
return 0
"""

_RELEASE = """
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end
return 0
"""

_APPEND = """
local epoch = redis.call('HGET', KEYS[1], 'epoch')
if not epoch then return redis.error_reply('NOSESSION') end
if epoch ~= ARGV[1] then return redis.error_reply('FENCED ' .. epoch) end
local head = tonumber(redis.call('HGET', KEYS[1], 'head'))
local first = tonumber(ARGV[2])
local n = tonumber(ARGV[3])
if n == 0 then return head end
if first ~= head + 1 then return redis.error_reply('ORDER ' .. head) end
for i = 0, n - 1 do
  redis.call('XADD', KEYS[2], (first + i) .. '-0', 't', ARGV[4 + 2 * i], 'd', ARGV[5 + 2 * i],
             'e', ARGV[1])
end
redis.call('HSET', KEYS[1], 'head', first + n - 1)
return first + n - 1
"""

_SNAPSHOT = """
local epoch = redis.call('HGET', KEYS[1], 'epoch')
if not epoch then return redis.error_reply('NOSESSION') end
if epoch ~= ARGV[1] then return redis.error_reply('FENCED ' .. epoch) end
local seq = tonumber(ARGV[2])
if seq < 0 or seq > tonumber(redis.call('HGET', KEYS[1], 'head')) then
  return redis.error_reply('ORDER ' .. redis.call('HGET', KEYS[1], 'head'))
end
local current = tonumber(redis.call('HGET', KEYS[2], 'seq') or '-1')
if seq >= current then redis.call('HSET', KEYS[2], 'seq', seq, 'epoch', epoch, 'data', ARGV[3]) end
return 1
"""

_ARCHIVE = """
local epoch = redis.call('HGET', KEYS[1], 'epoch')
if epoch ~= ARGV[1] then return redis.error_reply('FENCED ' .. tostring(epoch)) end
local archived = tonumber(redis.call('HGET', KEYS[1], 'archived'))
if tonumber(ARGV[2]) ~= archived + 1 then return redis.error_reply('ORDER ' .. archived) end
redis.call('RPUSH', KEYS[3], ARGV[4])
redis.call('RPUSH', KEYS[4], ARGV[2] .. ':' .. ARGV[3])
redis.call('HSET', KEYS[1], 'archived', ARGV[3])
redis.call('XTRIM', KEYS[2], 'MINID', (tonumber(ARGV[3]) + 1) .. '-0')
return 1
"""


@dataclass(frozen=True, slots=True)
class Durability:
    """What an acknowledged append survives with this Redis (docs/deploy.md)."""

    appendonly: bool
    appendfsync: str | None
    replicas: int
    wait_replicas: int

    @property
    def durable(self) -> bool:
        return (self.appendonly and self.appendfsync == "always") or self.wait_replicas > 0

    def describe(self) -> str:
        parts = []
        if self.appendonly and self.appendfsync == "always":
            parts.append("Redis fsyncs its append-only file before it answers")
        if self.wait_replicas:
            parts.append(f"{self.wait_replicas} replica(s) have the write (WAIT)")
        if parts:
            return "acks follow only durable appends: " + " and ".join(parts)
        return (
            f"acks are NOT durable: appendonly={'yes' if self.appendonly else 'no'}, "
            f"appendfsync={self.appendfsync}; a crash of Redis can lose acked ops"
        )


def _key(prefix: str, session: str, part: str) -> str:
    return f"{prefix}:{{{session}}}:{part}"


def connect(url: str, **options: Any) -> aioredis.Redis:
    """An asyncio Redis client for ``redis://HOST:PORT/DB`` or ``rediss://...``; a password
    comes from $LATTICE_REDIS_PASSWORD, never from the URL (it would show in ``ps``)."""
    parts = urlsplit(url)
    if parts.scheme not in ("redis", "rediss"):
        raise ValueError(f"--store {url!r}: expected redis://HOST:PORT/DB or rediss://...")
    if parts.password:
        raise ValueError(
            f"--store: put the Redis password in ${PASSWORD_ENV}, not in the URL "
            "(command lines are visible to every user of the machine)"
        )
    password = os.environ.get(PASSWORD_ENV) or None
    return aioredis.Redis.from_url(url, password=password, **options)


class RedisOpLog:
    """:class:`~session.store.OpLog` on Redis; see the module docstring.

    Args:
        client: an asyncio Redis client (:func:`connect`).
        node: this process's name in leases (unique per process).
        prefix: key prefix.
        lease_ms: how long a lease lasts unless renewed (:meth:`renew`).
        retain: records kept in the stream behind the latest snapshot.
        wait_replicas: replicas every append waits for (WAIT), 0 for none.
    """

    def __init__(
        self,
        client: aioredis.Redis,
        *,
        node: str,
        prefix: str = "lattice",
        lease_ms: int = 2000,
        retain: int = 10_000,
        wait_replicas: int = 0,
    ) -> None:
        self.client = client
        self.node = node
        self.prefix = prefix
        self.lease_ms = lease_ms
        self.retain = retain
        self.wait_replicas = wait_replicas
        self._create = client.register_script(_CREATE)
        self._acquire = client.register_script(_ACQUIRE)
        self._renew = client.register_script(_RENEW)
        self._release = client.register_script(_RELEASE)
        self._append = client.register_script(_APPEND)
        self._snapshot = client.register_script(_SNAPSHOT)
        self._archive = client.register_script(_ARCHIVE)
        self._write_locks: dict[str, asyncio.Lock] = {}
        self._commits = 0
        self._appended = 0
        self._largest = 0
        self._last_commit_ms = 0.0

    def key(self, session: str, part: str) -> str:
        return _key(self.prefix, session, part)

    async def _call(self, command, *args: Any, _context: dict | None = None, **kwargs: Any) -> Any:
        """Run a Redis call, turning its errors into the store's (worded as the other
        backends word them, with ``_context``: session, epoch, seq)."""
        try:
            return await command(*args, **kwargs)
        except (RedisConnectionError, RedisTimeoutError, OSError) as exc:
            raise StoreUnavailable(f"Redis is unreachable: {exc}") from exc
        except ResponseError as exc:
            raise _store_error(str(exc), _context or {}) from exc
        except RedisError as exc:
            raise StoreError(f"Redis: {exc}") from exc

    # -- sessions ---------------------------------------------------------------------------
    async def create_session(
        self, session: str, *, created: float, meta: Mapping[str, Any] | None = None
    ) -> SessionInfo:
        made = await self._call(
            self._create,
            keys=[self.key(session, "info"), f"{self.prefix}:sessions"],
            args=[repr(float(created)), json.dumps(dict(meta or {})), session],
        )
        if not made:
            raise SessionExists(f"session {session!r} exists")
        return SessionInfo(session, 0, 0, float(created), dict(meta or {}))

    async def get_session(self, session: str) -> SessionInfo | None:
        info = await self._call(self.client.hgetall, self.key(session, "info"))
        return _info(session, info) if info else None

    async def list_sessions(self) -> list[SessionInfo]:
        ids = sorted(
            s.decode() for s in await self._call(self.client.smembers, f"{self.prefix}:sessions")
        )
        pipe = self.client.pipeline(transaction=False)
        for session in ids:
            pipe.hgetall(self.key(session, "info"))
        rows = await self._call(pipe.execute)
        return [_info(s, row) for s, row in zip(ids, rows, strict=True) if row]

    # -- ownership --------------------------------------------------------------------------
    async def acquire(self, session: str) -> int:
        """Take the session's lease (LeaseHeld if another process holds it) and a new epoch."""
        return int(
            await self._call(
                self._acquire,
                keys=[self.key(session, "info"), self.key(session, "lease")],
                args=[self.node, self.lease_ms],
            )
        )

    async def renew(self, session: str, epoch: int) -> bool:
        """Extend the lease taken at ``epoch``; False if it was lost (expired and taken)."""
        return bool(
            await self._call(
                self._renew,
                keys=[self.key(session, "lease")],
                args=[f"{self.node}:{epoch}", self.lease_ms],
            )
        )

    async def release(self, session: str, epoch: int) -> None:
        """Give the lease up (a clean shutdown), so another process takes over at once."""
        await self._call(
            self._release, keys=[self.key(session, "lease")], args=[f"{self.node}:{epoch}"]
        )

    async def owner(self, session: str) -> str | None:
        """The lease holder ("node:epoch"), or None while nobody holds it."""
        value = await self._call(self.client.get, self.key(session, "lease"))
        return None if value is None else value.decode()

    # -- records ----------------------------------------------------------------------------
    async def append(self, session: str, epoch: int, records: Sequence[LogRecord]) -> None:
        for i in range(1, len(records)):
            if records[i].seq != records[0].seq + i:
                raise OrderError(
                    f"session {session!r}: record {i} has seq {records[i].seq}, "
                    f"expected {records[0].seq + i}"
                )
        args: list[Any] = [epoch, records[0].seq if records else 0, len(records)]
        for record in records:
            args += [repr(float(record.ts)), record.data]
        lock = self._write_locks.setdefault(session, asyncio.Lock())
        async with lock:  # calls take effect in call order (the interface's promise)
            started = asyncio.get_running_loop().time()
            await self._call(
                self._append,
                keys=[self.key(session, "info"), self.key(session, "log")],
                args=args,
                _context={"session": session, "epoch": epoch, "seq": args[1], "what": "append"},
            )
            if self.wait_replicas and records:
                got = await self._call(self.client.wait, self.wait_replicas, 5000)
                if got < self.wait_replicas:
                    raise StoreUnavailable(
                        f"only {got} of {self.wait_replicas} replicas acknowledged the append"
                    )
        self._commits += 1
        self._appended += len(records)
        self._largest = max(self._largest, len(records))
        self._last_commit_ms = (asyncio.get_running_loop().time() - started) * 1000

    async def read(self, session: str, after: int, limit: int | None = None) -> list[LogRecord]:
        info = await self._call(self.client.hgetall, self.key(session, "info"))
        if not info:
            raise SessionNotFound(f"session {session!r} does not exist")
        out: list[LogRecord] = []
        archived = int(info.get(b"archived", b"0"))
        if after < archived:
            out = await self._read_archive(session, after, limit)
        if limit is not None and len(out) >= limit:
            return out[:limit]
        start = max(after, archived, out[-1].seq if out else 0)
        count = None if limit is None else limit - len(out)
        entries = await self._call(
            self.client.xrange, self.key(session, "log"), f"{start + 1}-0", "+", count
        )
        out += [record_of_entry(entry) for entry in entries]
        return out

    async def _read_archive(self, session: str, after: int, limit: int | None) -> list[LogRecord]:
        index = await self._call(self.client.lrange, self.key(session, "archive-index"), 0, -1)
        out: list[LogRecord] = []
        for i, span in enumerate(index):
            last = int(span.decode().split(":")[1])
            if last <= after:
                continue
            chunk = await self._call(self.client.lindex, self.key(session, "archive"), i)
            for seq, ts, data in msgpack.unpackb(zlib.decompress(chunk)):
                if seq > after:
                    out.append(LogRecord(seq, ts, data))
            if limit is not None and len(out) >= limit:
                break
        return out

    async def wait_records(
        self, session: str, after: int, timeout: float, limit: int = 1000
    ) -> list[LogRecord]:
        """Records after ``after``, waiting up to ``timeout`` seconds for the first one
        (a blocking XREAD): how a process that does not own the session follows it."""
        reply = await self._call(
            self.client.xread,
            {self.key(session, "log"): f"{after}-0"},
            count=limit,
            block=max(1, int(timeout * 1000)),
        )
        if not reply:
            return []
        return [record_of_entry(entry) for entry in reply[0][1]]

    # -- snapshots --------------------------------------------------------------------------
    async def put_snapshot(self, session: str, epoch: int, seq: int, data: bytes) -> None:
        lock = self._write_locks.setdefault(session, asyncio.Lock())
        async with lock:
            await self._call(
                self._snapshot,
                keys=[self.key(session, "info"), self.key(session, "snap")],
                args=[epoch, seq, bytes(data)],
                _context={"session": session, "epoch": epoch, "seq": seq, "what": "snapshot"},
            )
            await self._trim(session, epoch, seq)

    async def _trim(self, session: str, epoch: int, snapshot_seq: int) -> None:
        """Move records more than ``retain`` behind the snapshot into archive chunks."""
        info = await self._call(self.client.hgetall, self.key(session, "info"))
        archived = int(info.get(b"archived", b"0"))
        upto = snapshot_seq - self.retain
        while upto - archived > 0:
            last = min(upto, archived + ARCHIVE_CHUNK)
            entries = await self._call(
                self.client.xrange, self.key(session, "log"), f"{archived + 1}-0", f"{last}-0"
            )
            records = [record_of_entry(e) for e in entries]
            chunk = zlib.compress(
                msgpack.packb([[r.seq, r.ts, r.data] for r in records], use_bin_type=True), 6
            )
            await self._call(
                self._archive,
                keys=[
                    self.key(session, "info"),
                    self.key(session, "log"),
                    self.key(session, "archive"),
                    self.key(session, "archive-index"),
                ],
                args=[epoch, archived + 1, last, chunk],
            )
            archived = last

    async def latest_snapshot(self, session: str) -> Snapshot | None:
        if not await self._call(self.client.exists, self.key(session, "info")):
            raise SessionNotFound(f"session {session!r} does not exist")
        snap = await self._call(self.client.hgetall, self.key(session, "snap"))
        if not snap:
            return None
        return Snapshot(int(snap[b"seq"]), int(snap[b"epoch"]), bytes(snap[b"data"]))

    def statistics(self) -> StoreStatistics:
        return StoreStatistics(
            self._commits, self._appended, self._largest, round(self._last_commit_ms, 3)
        )

    async def close(self) -> None:
        await self.client.aclose()


def sync_client(url: str) -> Any:
    """A blocking Redis client for the same URL (the model store runs in worker threads)."""
    import redis

    connect(url)  # the same checks of the URL
    return redis.Redis.from_url(url, password=os.environ.get(PASSWORD_ENV) or None)


def secret_from_redis(client: Any, prefix: str) -> bytes:
    """The token-signing secret every process of a cluster shares: 32 random bytes in
    ``P:secret``, created by the first process that asks (SET NX)."""
    key = f"{prefix}:secret"
    client.set(key, os.urandom(32), nx=True)
    secret = client.get(key)
    if secret is None or len(secret) < 16:
        raise StoreError(f"{key} in Redis does not hold a signing secret")
    return bytes(secret)


async def durability(client: aioredis.Redis, wait_replicas: int = 0) -> Durability:
    """Read the Redis server's persistence settings (CONFIG GET, INFO replication)."""
    config = await client.config_get("append*")
    replication = await client.info("replication")
    return Durability(
        appendonly=config.get("appendonly") == "yes",
        appendfsync=config.get("appendfsync"),
        replicas=int(replication.get("connected_slaves", 0)),
        wait_replicas=wait_replicas,
    )


def _store_error(text: str, context: Mapping[str, Any]) -> StoreError:
    word, _, rest = text.partition(" ")
    session = context.get("session")
    if word == "NOSESSION":
        return SessionNotFound(f"session {session!r} does not exist")
    if word == "FENCED":
        return FencedError(
            f"session {session!r} is at epoch {rest}; a write with epoch "
            f"{context.get('epoch')} is fenced"
        )
    if word == "ORDER":
        if context.get("what") == "snapshot":
            return OrderError(f"snapshot seq {context.get('seq')} is beyond head {rest}")
        return OrderError(
            f"session {session!r}: record 0 has seq {context.get('seq')}, expected {int(rest) + 1}"
        )
    if word == "OWNED":
        ttl, _, holder = rest.partition(" ")
        return LeaseHeld(holder, int(ttl))
    return StoreError(f"Redis: {text}")


def _info(session: str, row: Mapping[bytes, bytes]) -> SessionInfo:
    return SessionInfo(
        session,
        int(row[b"epoch"]),
        int(row[b"head"]),
        float(row[b"created"]),
        json.loads(row[b"meta"]),
    )


def record_of_entry(entry: tuple[bytes, Mapping[bytes, bytes]]) -> LogRecord:
    entry_id, fields = entry
    return LogRecord(int(entry_id.split(b"-")[0]), float(fields[b"t"]), bytes(fields[b"d"]))
