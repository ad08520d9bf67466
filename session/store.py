"""The op log: an ordered, fenced, durable record of every session's ops, plus snapshots.

:class:`OpLog` is the interface the server depends on; :class:`SqliteOpLog` (the embedded default)
and :class:`MemoryOpLog` (tests, benchmarks) implement it, and tests/test_store.py is the
conformance suite every backend (a Redis Streams one later) must pass.

Ordering and fencing are explicit in the interface:
- a session's records have consecutive sequence numbers 1, 2, 3, ...; :meth:`OpLog.append` of a
  batch whose first seq is not head + 1 raises :class:`OrderError`;
- a writer first calls :meth:`OpLog.acquire`, which bumps the session's epoch and returns it;
  every append and snapshot carries that epoch, and one from an older epoch raises
  :class:`FencedError`. So once a new owner acquired a session, a stale owner cannot write.
- :meth:`OpLog.append` returns only when the records are durable (SQLite: committed with
  ``synchronous=FULL`` in WAL mode, i.e. fsynced). Appends that arrive while a commit is in flight
  share the next transaction (group commit), across all sessions of the store.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import queue
import sqlite3
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

SNAPSHOT_KEEP = 3  # newest snapshots kept per session


@dataclass(frozen=True, slots=True)
class LogRecord:
    """One sequenced op: seq, server timestamp (s) and bytes (from protocol.encode_record)."""

    seq: int
    ts: float
    data: bytes


@dataclass(frozen=True, slots=True)
class SessionInfo:
    session: str
    epoch: int
    head: int  # seq of the last durable record, 0 when empty
    created: float
    meta: Mapping[str, Any]


@dataclass(frozen=True, slots=True)
class Snapshot:
    seq: int
    epoch: int
    data: bytes


@dataclass(frozen=True, slots=True)
class StoreStatistics:
    commits: int  # transactions committed
    records: int  # records appended
    largest_batch: int  # most records in one transaction
    last_commit_ms: float  # duration of the last commit, fsync included


class StoreError(Exception):
    """Base of the store's errors."""


class SessionNotFound(StoreError):
    pass


class SessionExists(StoreError):
    pass


class FencedError(StoreError):
    """A write carried an epoch older than the session's current one (another owner took over)."""


class OrderError(StoreError):
    """A batch does not continue the session's sequence (gap, overlap or non-consecutive)."""


class OpLog(Protocol):
    async def create_session(
        self, session: str, *, created: float, meta: Mapping[str, Any] | None = None
    ) -> SessionInfo:
        """Create an empty session at epoch 0; SessionExists if it is there already."""
        ...

    async def get_session(self, session: str) -> SessionInfo | None: ...

    async def list_sessions(self) -> list[SessionInfo]:
        """All sessions, ordered by id."""
        ...

    async def acquire(self, session: str) -> int:
        """Become the session's writer: bump and return its epoch (fencing older writers)."""
        ...

    async def append(self, session: str, epoch: int, records: Sequence[LogRecord]) -> None:
        """Durably append consecutive records starting at head + 1.

        Calls take effect in call order, so a writer may issue the next append before the
        previous one returns. Raises SessionNotFound, FencedError (stale epoch) or OrderError;
        nothing of that call is written then.
        """
        ...

    async def read(self, session: str, after: int, limit: int | None = None) -> list[LogRecord]:
        """Records with seq > after, ascending, at most ``limit``."""
        ...

    async def put_snapshot(self, session: str, epoch: int, seq: int, data: bytes) -> None:
        """Store a snapshot of the state after ``seq`` (seq <= head); fenced like append."""
        ...

    async def latest_snapshot(self, session: str) -> Snapshot | None: ...

    def statistics(self) -> StoreStatistics: ...

    async def close(self) -> None: ...


def _check_batch(session: str, head: int, records: Sequence[LogRecord]) -> None:
    for i, record in enumerate(records):
        if record.seq != head + 1 + i:
            raise OrderError(
                f"session {session!r}: record {i} has seq {record.seq}, expected {head + 1 + i}"
            )


def _check_epoch(session: str, current: int, epoch: int) -> None:
    if epoch != current:
        raise FencedError(
            f"session {session!r} is at epoch {current}; a write with epoch {epoch} is fenced"
        )


# -- in-memory backend ------------------------------------------------------------------------


class MemoryOpLog:
    """OpLog kept in dicts; same semantics, no durability. For tests and benchmarks."""

    def __init__(self) -> None:
        self._sessions: dict[str, SessionInfo] = {}
        self._records: dict[str, list[LogRecord]] = {}
        self._snapshots: dict[str, list[Snapshot]] = {}
        self._commits = 0
        self._appended = 0
        self._largest = 0

    def _info(self, session: str) -> SessionInfo:
        info = self._sessions.get(session)
        if info is None:
            raise SessionNotFound(f"session {session!r} does not exist")
        return info

    async def create_session(
        self, session: str, *, created: float, meta: Mapping[str, Any] | None = None
    ) -> SessionInfo:
        if session in self._sessions:
            raise SessionExists(f"session {session!r} exists")
        info = SessionInfo(session, 0, 0, created, dict(meta or {}))
        self._sessions[session] = info
        self._records[session] = []
        self._snapshots[session] = []
        return info

    async def get_session(self, session: str) -> SessionInfo | None:
        return self._sessions.get(session)

    async def list_sessions(self) -> list[SessionInfo]:
        return [self._sessions[k] for k in sorted(self._sessions)]

    async def acquire(self, session: str) -> int:
        info = self._info(session)
        self._sessions[session] = SessionInfo(
            session, info.epoch + 1, info.head, info.created, info.meta
        )
        return info.epoch + 1

    async def append(self, session: str, epoch: int, records: Sequence[LogRecord]) -> None:
        # Checked and written at call time, so calls take effect in call order (as the SQLite
        # backend's FIFO does); the yield stands for the commit a durable backend waits for.
        info = self._info(session)
        _check_epoch(session, info.epoch, epoch)
        _check_batch(session, info.head, records)
        self._records[session].extend(records)
        if records:
            self._sessions[session] = SessionInfo(
                session, info.epoch, records[-1].seq, info.created, info.meta
            )
        self._commits += 1
        self._appended += len(records)
        self._largest = max(self._largest, len(records))
        await asyncio.sleep(0)

    async def read(self, session: str, after: int, limit: int | None = None) -> list[LogRecord]:
        self._info(session)
        records = self._records[session]
        # Records are dense from seq 1, so the index is seq - 1.
        start = max(0, after)
        end = len(records) if limit is None else min(len(records), start + limit)
        return records[start:end]

    async def put_snapshot(self, session: str, epoch: int, seq: int, data: bytes) -> None:
        info = self._info(session)
        _check_epoch(session, info.epoch, epoch)
        if not 0 <= seq <= info.head:
            raise OrderError(f"snapshot seq {seq} is beyond head {info.head}")
        snaps = [s for s in self._snapshots[session] if s.seq != seq]
        snaps.append(Snapshot(seq, epoch, bytes(data)))
        snaps.sort(key=lambda s: s.seq)
        self._snapshots[session] = snaps[-SNAPSHOT_KEEP:]

    async def latest_snapshot(self, session: str) -> Snapshot | None:
        self._info(session)
        snaps = self._snapshots[session]
        return snaps[-1] if snaps else None

    def statistics(self) -> StoreStatistics:
        return StoreStatistics(self._commits, self._appended, self._largest, 0.0)

    async def close(self) -> None:
        return None


# -- SQLite backend ---------------------------------------------------------------------------

_SCHEMA = """
CREATE TABLE IF NOT EXISTS sessions (
    id TEXT PRIMARY KEY, epoch INTEGER NOT NULL, head INTEGER NOT NULL,
    created REAL NOT NULL, meta TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS ops (
    session TEXT NOT NULL, seq INTEGER NOT NULL, ts REAL NOT NULL, data BLOB NOT NULL,
    PRIMARY KEY (session, seq)) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS snapshots (
    session TEXT NOT NULL, seq INTEGER NOT NULL, epoch INTEGER NOT NULL, data BLOB NOT NULL,
    PRIMARY KEY (session, seq)) WITHOUT ROWID;
"""

_WRITE_KINDS = frozenset({"create", "acquire", "append", "snapshot"})


class _Job:
    __slots__ = ("args", "future", "kind", "loop")

    def __init__(self, kind: str, args: tuple, loop: asyncio.AbstractEventLoop | None) -> None:
        self.kind = kind
        self.args = args
        self.loop = loop
        self.future: asyncio.Future | None = None if loop is None else loop.create_future()


def _resolve(future: asyncio.Future, result: Any, error: BaseException | None) -> None:
    if future.cancelled():
        return
    if error is not None:
        future.set_exception(error)
    else:
        future.set_result(result)


class SqliteOpLog:
    """OpLog in one SQLite file (WAL, synchronous=FULL) driven by one writer thread.

    All database work runs on that thread, so the event loop never blocks on fsync. The thread
    takes every job queued while it was busy and runs all writes in one transaction: one fsync
    acknowledges a whole batch of appends from any number of sessions (group commit). Reads run
    after the batch's commit, so a read sees every append queued before it.

    Args:
        path: database file; created with its tables if missing. Several processes may open it
            (e.g. ``lattice token`` while the server runs); fencing keeps writers apart.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        _private_file(self.path)
        self._jobs: queue.SimpleQueue[_Job | None] = queue.SimpleQueue()
        self._commits = 0
        self._appended = 0
        self._largest = 0
        self._last_commit_ms = 0.0
        ready: queue.SimpleQueue[BaseException | None] = queue.SimpleQueue()
        self._thread = threading.Thread(
            target=self._run, args=(ready,), name=f"sqlite-oplog:{self.path.name}", daemon=True
        )
        self._thread.start()
        error = ready.get()
        if error is not None:
            raise error
        self._closed = False

    # -- thread side --------------------------------------------------------------------------
    def _connect(self) -> sqlite3.Connection:
        db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=True)
        db.execute("PRAGMA busy_timeout = 10000")
        db.execute("PRAGMA journal_mode = WAL")
        db.execute("PRAGMA synchronous = FULL")
        db.executescript(_SCHEMA)
        return db

    def _run(self, ready: queue.SimpleQueue) -> None:
        try:
            db = self._connect()
        except BaseException as exc:  # reported to the constructor
            ready.put(exc)
            return
        ready.put(None)
        try:
            while True:
                job = self._jobs.get()
                if job is None:
                    break
                batch = [job]
                stop = False
                while True:
                    try:
                        more = self._jobs.get_nowait()
                    except queue.Empty:
                        break
                    if more is None:
                        stop = True
                        break
                    batch.append(more)
                try:
                    self._run_batch(db, batch)
                except Exception as exc:  # a bug must not leave awaiting coroutines hanging
                    error = StoreError(f"store thread failed: {exc!r}")
                    for item in batch:
                        if item.future is not None and item.loop is not None:
                            item.loop.call_soon_threadsafe(_resolve, item.future, None, error)
                if stop:
                    break
        finally:
            db.close()

    def _run_batch(self, db: sqlite3.Connection, batch: list[_Job]) -> None:
        writes = [j for j in batch if j.kind in _WRITE_KINDS]
        reads = [j for j in batch if j.kind not in _WRITE_KINDS]
        results: list[tuple[_Job, Any, BaseException | None]] = []
        if writes:
            started = time.perf_counter()
            try:
                db.execute("BEGIN IMMEDIATE")
                heads: dict[str, tuple[int, int]] = {}
                for job in writes:
                    try:
                        results.append((job, self._write(db, job, heads), None))
                    except StoreError as exc:
                        results.append((job, None, exc))
                for session, (_, head) in heads.items():
                    db.execute("UPDATE sessions SET head = ? WHERE id = ?", (head, session))
                db.execute("COMMIT")
            except sqlite3.Error as exc:
                if db.in_transaction:
                    db.execute("ROLLBACK")
                error = StoreError(f"SQLite commit failed: {exc}")
                results = [(job, None, error) for job in writes]
            else:
                n = sum(len(j.args[2]) for j, _, e in results if j.kind == "append" and e is None)
                self._commits += 1
                self._appended += n
                self._largest = max(self._largest, n)
                self._last_commit_ms = (time.perf_counter() - started) * 1e3
        for job in reads:
            try:
                results.append((job, self._read(db, job), None))
            except StoreError as exc:
                results.append((job, None, exc))
            except sqlite3.Error as exc:
                results.append((job, None, StoreError(f"SQLite read failed: {exc}")))
        for job, result, error in results:
            if job.future is not None and job.loop is not None:
                # RuntimeError: the loop was closed, nobody waits any more.
                with contextlib.suppress(RuntimeError):
                    job.loop.call_soon_threadsafe(_resolve, job.future, result, error)

    @staticmethod
    def _session_row(db, session: str, heads: dict) -> tuple[int, int]:
        if session in heads:
            return heads[session]
        row = db.execute("SELECT epoch, head FROM sessions WHERE id = ?", (session,)).fetchone()
        if row is None:
            raise SessionNotFound(f"session {session!r} does not exist")
        heads[session] = (row[0], row[1])
        return heads[session]

    def _write(self, db: sqlite3.Connection, job: _Job, heads: dict) -> Any:
        if job.kind == "create":
            session, created, meta = job.args
            row = db.execute("SELECT 1 FROM sessions WHERE id = ?", (session,)).fetchone()
            if row is not None:
                raise SessionExists(f"session {session!r} exists")
            db.execute(
                "INSERT INTO sessions (id, epoch, head, created, meta) VALUES (?, 0, 0, ?, ?)",
                (session, created, json.dumps(meta, sort_keys=True)),
            )
            return SessionInfo(session, 0, 0, created, meta)
        if job.kind == "acquire":
            (session,) = job.args
            epoch, head = self._session_row(db, session, heads)
            db.execute("UPDATE sessions SET epoch = ? WHERE id = ?", (epoch + 1, session))
            heads[session] = (epoch + 1, head)
            return epoch + 1
        if job.kind == "append":
            session, epoch, records = job.args
            current, head = self._session_row(db, session, heads)
            _check_epoch(session, current, epoch)
            _check_batch(session, head, records)
            db.executemany(
                "INSERT INTO ops (session, seq, ts, data) VALUES (?, ?, ?, ?)",
                [(session, r.seq, r.ts, r.data) for r in records],
            )
            if records:
                heads[session] = (current, records[-1].seq)
            return None
        session, epoch, seq, data = job.args  # snapshot
        current, head = self._session_row(db, session, heads)
        _check_epoch(session, current, epoch)
        if not 0 <= seq <= head:
            raise OrderError(f"snapshot seq {seq} is beyond head {head}")
        db.execute(
            "INSERT OR REPLACE INTO snapshots (session, seq, epoch, data) VALUES (?, ?, ?, ?)",
            (session, seq, epoch, data),
        )
        db.execute(
            "DELETE FROM snapshots WHERE session = ? AND seq NOT IN "
            "(SELECT seq FROM snapshots WHERE session = ? ORDER BY seq DESC LIMIT ?)",
            (session, session, SNAPSHOT_KEEP),
        )
        return None

    def _read(self, db: sqlite3.Connection, job: _Job) -> Any:
        if job.kind == "get":
            (session,) = job.args
            row = db.execute(
                "SELECT id, epoch, head, created, meta FROM sessions WHERE id = ?", (session,)
            ).fetchone()
            return None if row is None else _info_from_row(row)
        if job.kind == "list":
            rows = db.execute(
                "SELECT id, epoch, head, created, meta FROM sessions ORDER BY id"
            ).fetchall()
            return [_info_from_row(r) for r in rows]
        session = job.args[0]
        if db.execute("SELECT 1 FROM sessions WHERE id = ?", (session,)).fetchone() is None:
            raise SessionNotFound(f"session {session!r} does not exist")
        if job.kind == "read":
            _, after, limit = job.args
            rows = db.execute(
                "SELECT seq, ts, data FROM ops WHERE session = ? AND seq > ? ORDER BY seq LIMIT ?",
                (session, after, -1 if limit is None else limit),
            ).fetchall()
            return [LogRecord(r[0], r[1], bytes(r[2])) for r in rows]
        row = db.execute(
            "SELECT seq, epoch, data FROM snapshots WHERE session = ? ORDER BY seq DESC LIMIT 1",
            (session,),
        ).fetchone()
        return None if row is None else Snapshot(row[0], row[1], bytes(row[2]))

    # -- loop side ----------------------------------------------------------------------------
    async def _submit(self, kind: str, *args: Any) -> Any:
        if self._closed:
            raise StoreError(f"store {self.path} is closed")
        job = _Job(kind, args, asyncio.get_running_loop())
        self._jobs.put(job)
        assert job.future is not None
        return await job.future

    async def create_session(
        self, session: str, *, created: float, meta: Mapping[str, Any] | None = None
    ) -> SessionInfo:
        return await self._submit("create", session, created, dict(meta or {}))

    async def get_session(self, session: str) -> SessionInfo | None:
        return await self._submit("get", session)

    async def list_sessions(self) -> list[SessionInfo]:
        return await self._submit("list")

    async def acquire(self, session: str) -> int:
        return await self._submit("acquire", session)

    async def append(self, session: str, epoch: int, records: Sequence[LogRecord]) -> None:
        await self._submit("append", session, epoch, tuple(records))

    async def read(self, session: str, after: int, limit: int | None = None) -> list[LogRecord]:
        return await self._submit("read", session, after, limit)

    async def put_snapshot(self, session: str, epoch: int, seq: int, data: bytes) -> None:
        await self._submit("snapshot", session, epoch, seq, bytes(data))

    async def latest_snapshot(self, session: str) -> Snapshot | None:
        return await self._submit("latest", session)

    def statistics(self) -> StoreStatistics:
        return StoreStatistics(
            self._commits, self._appended, self._largest, round(self._last_commit_ms, 3)
        )

    async def close(self) -> None:
        """Finish queued jobs, then stop the thread and close the database."""
        if self._closed:
            return
        self._closed = True
        self._jobs.put(None)
        await asyncio.to_thread(self._thread.join)


def _private_file(path: Path) -> None:
    """Create the database file 0600 (or narrow it) before SQLite opens it: SQLite gives its
    -wal and -shm files the database file's mode, and the log holds patient data."""
    os.close(os.open(path, os.O_RDWR | os.O_CREAT, 0o600))
    for suffix in ("", "-wal", "-shm"):
        with contextlib.suppress(FileNotFoundError):
            os.chmod(f"{path}{suffix}", 0o600)


def _info_from_row(row: tuple) -> SessionInfo:
    return SessionInfo(row[0], row[1], row[2], row[3], json.loads(row[4]))


def open_store(data_dir: str | Path) -> SqliteOpLog:
    """The SQLite op log of a data directory (``DATA/session.db``), creating the directory
    (mode 0700: it holds patient data) if needed."""
    data_dir = Path(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
    return SqliteOpLog(data_dir / "session.db")
