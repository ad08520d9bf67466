"""The state one server process shares between its WebSocket and HTTP handlers.

:class:`SessionServer` holds the rooms, the op log, the model and volume stores, the slice
images, the token signer, the job runner and the limits on uploads, and answers the questions
both kinds of handler ask: which role does this token have in its session now (a kick or a
revoke counts at once, whatever the token says), may it read this model or volume, and which
model bytes go inline on a new connection.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import logging
import multiprocessing
import os
import secrets
import socket
import weakref
from collections import OrderedDict
from collections.abc import AsyncIterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from aiohttp import web

from lattice_core.atomic import atomic_write, remove_stale_temporaries
from session.auth import AuthError, Claims, TokenSigner, load_secret
from session.clock import Clock, MonotonicClock
from session.connection import Connection
from session.jobs import Busy, JobRunner, limit_memory
from session.listener import ConnectionGate, ConnectionLimits
from session.models import FILE_MODE, ModelEntry, ModelStore, inspect_lat, private_folder
from session.ops import read_id
from session.optypes.volumes import volumes as scene_volumes
from session.protocol import CLOSE_GOING_AWAY, Limits, encode_frame
from session.room import Room, RoomConfig
from session.scene import role_of
from session.slice_images import SliceImages
from session.store import OpLog, SessionInfo, SessionNotFound, open_store
from session.volumes import VolumeStore

if TYPE_CHECKING:
    from session.cluster import ClusterNode

log = logging.getLogger("lattice.session")

# Default SO_SNDBUF of a WebSocket connection (ServerConfig.socket_send_buffer): 64 KiB is
# more than a second of drags for a room of 200 and the tail of a snapshot; the kernel
# doubles it.
SOCKET_SEND_BUFFER = 64 << 10
UPLOADS_FOLDER = "uploads"


@dataclass
class ServerConfig:
    """Everything a server needs; only ``data_dir`` is required.

    data_dir: holds session.db, secret.key, models/, replays/ and uploads/ (created 0700).
    limits: per-connection protocol limits.
    room: snapshot and resume-ring settings.
    clock: server time (default MonotonicClock).
    store: op log override (default: SQLite in data_dir).
    public_url: base of join links (default http://HOST:PORT of the listening socket).
    max_upload: bytes of one dense-mesh or recording upload; bodies are streamed to a file
        in ``uploads/`` and refused as soon as they pass it.
    max_model_bytes: bytes of one .lat upload (Lattice models are a few KB).
    max_uploads / max_uploads_per_session: uploads in flight at once, in total and for one
        session; more are refused with 429 (``busy``).
    max_jobs / max_jobs_per_session / job_memory: conversion and reconstruction jobs at once,
        and the address space of each job's process (session.jobs).
    decode_slots: .lat decodes at once, each in a worker process of its own (capped at
        ``job_memory``), and recording checks at once (worker threads).
    socket_send_buffer: SO_SNDBUF requested for every WebSocket connection (Linux doubles it
        and stops autotuning it), so that a slow client holds at most its send queue
        (``limits.send_queue_bytes``) plus this much kernel memory; autotuning would grow it
        to ``net.ipv4.tcp_wmem``'s maximum (4 MB by default). It also caps the bytes in flight
        per connection: at 100 ms round trip, 128 KiB moves about 1.3 MB/s, so raise it for
        large snapshots over long paths. None leaves the kernel's default.
    heartbeat: seconds of silence after which the server pings a WebSocket client; a client
        silent for twice that, which has taken none of its queued bytes meanwhile, is closed
        (session.ws).
    connections: caps of the listening socket and the request-head timeout (session.listener).
    keepalive_timeout: seconds an idle HTTP keep-alive connection is kept.
    inline_model_bytes: model bytes sent on the socket to a client that asks for them in its
        hello (``inline_models``), smallest models first, saving it a round trip per model.
    max_volume_bytes: bytes of the sample array of one parsed volume (the volume readers'
        ``max_bytes``: what a file's header claims is checked against it before allocating).
    slice_cache_bytes: slice-image PNG bytes kept in memory (session.slice_images).
    store_url: ``redis://HOST:PORT/DB`` (or ``rediss://``; password in $LATTICE_REDIS_PASSWORD)
        to share sessions, models, recordings and the signing secret with other processes
        (session.cluster); None: the embedded SQLite store of this data dir.
    redis_prefix / redis_lease_ms / redis_retain / redis_wait_replicas: key prefix, how long
        an owner's lease lasts unrenewed, records kept in a stream behind its snapshot, and
        replicas each append waits for (session.store_redis).
    allow_volatile_store: start even when Redis's configuration does not make appends durable
        (acks could then be lost with Redis); the default refuses to start.
    node: this process's name in the cluster (default: host, pid and a random suffix).
    """

    data_dir: Path
    limits: Limits = field(default_factory=Limits)
    room: RoomConfig = field(default_factory=RoomConfig)
    clock: Clock | None = None
    store: OpLog | None = None
    public_url: str | None = None
    max_upload: int = 256 << 20
    max_model_bytes: int = 16 << 20
    max_uploads: int = 4
    max_uploads_per_session: int = 2
    max_jobs: int = 2
    max_jobs_per_session: int = 1
    job_memory: int | None = 4 << 30
    decode_slots: int = 2
    socket_send_buffer: int | None = SOCKET_SEND_BUFFER
    heartbeat: float = 5.0
    connections: ConnectionLimits = field(default_factory=ConnectionLimits)
    keepalive_timeout: float = 15.0
    inline_model_bytes: int = 64 << 10
    max_volume_bytes: int = 1 << 30
    slice_cache_bytes: int = 32 << 20
    store_url: str | None = None
    redis_prefix: str = "lattice"
    redis_lease_ms: int = 2000
    redis_retain: int = 10_000
    redis_wait_replicas: int = 0
    allow_volatile_store: bool = False
    node: str | None = None


@dataclass(frozen=True, slots=True)
class ServerStatistics:
    rooms: int
    connections: int
    jobs_running: int
    uploads_in_flight: int


_MODEL_CACHE_BYTES = 16 << 20  # .lat bytes kept in memory for inline sending


class SessionServer:
    """Rooms, store, models and signer of one server process (the app's shared state)."""

    def __init__(self, config: ServerConfig) -> None:
        self.config = config
        self.clock: Clock = config.clock or MonotonicClock()
        self.data_dir = private_folder(Path(config.data_dir))
        self.uploads_dir = private_folder(self.data_dir / UPLOADS_FOLDER)
        remove_stale_temporaries(self.uploads_dir)
        self.cluster: ClusterNode | None = None
        self.durability: str = "acks follow SQLite commits (WAL, synchronous=FULL)"
        if config.store_url is not None:
            self._open_redis(config)
        else:
            self.signer = TokenSigner(load_secret(self.data_dir), self.clock)
            self.models: ModelStore = ModelStore(
                self.data_dir / "models", max_bytes=config.max_model_bytes
            )
            self.models.recover()
            self.store: OpLog = config.store or open_store(self.data_dir)
        # Volumes stay in this process's data dir, with a Redis store too: only slice images
        # leave it (a cluster serves a volume from the process that parsed it).
        self.volumes = VolumeStore(self.data_dir / "volumes")
        self.volumes.recover()
        self.slices = SliceImages(
            self.volumes, max_bytes=config.slice_cache_bytes, slots=config.decode_slots
        )
        self.rooms: dict[str, Room] = {}
        self._room_locks: dict[str, asyncio.Lock] = {}
        self.connections: weakref.WeakSet[Connection] = weakref.WeakSet()
        self.jobs = JobRunner(
            self.clock,
            max_running=config.max_jobs,
            max_per_session=config.max_jobs_per_session,
            memory_limit=config.job_memory,
        )
        self.decode_slots = asyncio.Semaphore(config.decode_slots)
        self.replay_checks = asyncio.Semaphore(config.decode_slots)
        self._decode_pool: ProcessPoolExecutor | None = None
        self._uploads: dict[str, int] = {}
        self._model_counts: dict[str, dict] = {}
        self._model_bytes: OrderedDict[str, bytes] = OrderedDict()
        self._model_bytes_total = 0
        self.base_url = config.public_url or ""
        self.gate: ConnectionGate | None = None  # the listening socket's, once it listens
        self._closing = False

    def _open_redis(self, config: ServerConfig) -> None:
        import redis

        from session.cluster import ClusterNode
        from session.models import RedisModelStore
        from session.store_redis import RedisOpLog, connect, secret_from_redis, sync_client

        node = config.node or f"{socket.gethostname()}:{os.getpid()}:{secrets.token_hex(3)}"
        self.store = RedisOpLog(
            connect(config.store_url),
            node=node,
            prefix=config.redis_prefix,
            lease_ms=config.redis_lease_ms,
            retain=config.redis_retain,
            wait_replicas=config.redis_wait_replicas,
        )
        self._redis_sync: redis.Redis = sync_client(config.store_url)
        self.signer = TokenSigner(
            secret_from_redis(self._redis_sync, config.redis_prefix), self.clock
        )
        self.models = RedisModelStore(
            self._redis_sync, config.redis_prefix, max_bytes=config.max_model_bytes
        )
        self.cluster = ClusterNode(self.store, self.clock)

    async def start(self) -> None:
        """What needs the event loop: with Redis, check what an ack will mean and join the
        cluster (raises StoreError if Redis's configuration cannot make appends durable and
        ``allow_volatile_store`` is off)."""
        if self.cluster is None:
            return
        from session.store import StoreError
        from session.store_redis import durability

        report = await durability(self.store.client, self.config.redis_wait_replicas)
        self.durability = report.describe()
        if not report.durable and not self.config.allow_volatile_store:
            raise StoreError(
                f"{self.durability}. Configure Redis with appendonly yes and appendfsync always "
                "(or run a replica and pass --redis-wait-replicas 1), or start with "
                "--allow-volatile-store to accept it"
            )
        await self.cluster.start()

    async def put_blob(self, kind: str, sha256: str, data: bytes) -> None:
        """Store content-addressed bytes (recordings) where every process of the server can
        read them: DATA/<kind>/<sha256>, or Redis with a Redis store."""
        if self.cluster is not None:
            await self.store.client.set(f"{self.config.redis_prefix}:blob:{kind}:{sha256}", data)
            return
        folder = private_folder(self.data_dir / kind)
        path = folder / sha256
        if not path.exists():
            await asyncio.to_thread(atomic_write, path, data, mode=FILE_MODE)

    async def get_blob(self, kind: str, sha256: str) -> bytes | None:
        if self.cluster is not None:
            return await self.store.client.get(f"{self.config.redis_prefix}:blob:{kind}:{sha256}")
        try:
            return await asyncio.to_thread((self.data_dir / kind / sha256).read_bytes)
        except FileNotFoundError:
            return None

    # -- models ---------------------------------------------------------------------------------
    async def store_lat(self, data: bytes, session: str | None) -> ModelEntry:
        """Validate and store uploaded .lat bytes: decoded in a worker process (at most
        ``decode_slots`` at once), so that a stream built to be expensive costs neither the
        event loop nor this process's memory. Raises ModelError."""
        entry = await asyncio.to_thread(self.models.entry, hashlib.sha256(data).hexdigest())
        if entry is None:
            async with self.decode_slots:
                entry = await asyncio.get_running_loop().run_in_executor(
                    self._decoders(),
                    inspect_lat,
                    data,
                    self.models.max_bytes,
                    self.models.max_vertices,
                    self.models.max_faces,
                )
        return await asyncio.to_thread(self.models.put_lat, data, session, entry)

    def _decoders(self) -> ProcessPoolExecutor:
        if self._decode_pool is None:
            self._decode_pool = ProcessPoolExecutor(
                max_workers=self.config.decode_slots,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=limit_memory,
                initargs=(self.config.job_memory,),
            )
        return self._decode_pool

    def model_info(self, sha256: str) -> dict | None:
        """Counts of an uploaded model (memoised: models are immutable)."""
        info = self._model_counts.get(sha256)
        if info is None:
            entry = self.models.entry(sha256)
            if entry is None:
                return None
            info = self._model_counts[sha256] = entry.counts()
        return info

    def resource(self, kind: str, key: str) -> dict | None:
        """What an op refers to, for its stamp hook (session.room.Resources): a model's counts
        or a volume's ``volume_info``."""
        if kind == "model":
            return self.model_info(key)
        if kind == "volume":
            return self.volumes.info(key)
        return None

    async def model_bytes(self, sha256: str) -> bytes | None:
        """A stored model's bytes, from a bounded in-memory cache."""
        data = self._model_bytes.get(sha256)
        if data is not None:
            self._model_bytes.move_to_end(sha256)
            return data
        data = await asyncio.to_thread(self.models.read, sha256)
        if data is None or len(data) > _MODEL_CACHE_BYTES // 4:
            return data
        self._model_bytes[sha256] = data
        self._model_bytes_total += len(data)
        while self._model_bytes_total > _MODEL_CACHE_BYTES:
            _, old = self._model_bytes.popitem(last=False)
            self._model_bytes_total -= len(old)
        return data

    async def send_inline_models(self, conn: Connection, room: Room) -> None:
        """After the welcome and snapshot: one ``models`` frame with the scene's smallest
        models, up to ``inline_model_bytes`` in total (docs/protocol.md section 3.2)."""
        budget = self.config.inline_model_bytes
        sized = []
        for sha in sorted(room.committed_scene.models):
            entry = await asyncio.to_thread(self.models.entry, sha)
            if entry is not None:
                sized.append((entry.size, sha))
        models = []
        for size, sha in sorted(sized):
            if size > budget:
                break
            data = await self.model_bytes(sha)
            if data is None:
                continue
            budget -= size
            models.append({"sha256": sha, "data": data})
        conn.send_control(encode_frame({"t": "models", "models": models}))

    # -- who may do what over HTTP ----------------------------------------------------------------
    async def role_in_session(self, claims: Claims, session: str) -> str:
        """The role a token's holder has in ``session`` now: the scene's role once they joined
        (AuthError ``forbidden`` if kicked), the token's before. Raises SessionNotFound,
        AuthError ``wrong_session``."""
        if claims.is_admin:
            return "admin"
        if claims.session != session:
            raise AuthError(
                "wrong_session", f"token is for session {claims.session!r}, not {session!r}"
            )
        scene = (await self.room(session)).scene
        if claims.participant not in scene.participants:
            return claims.role
        role = role_of(scene, claims.participant)
        if role is None:
            raise AuthError("forbidden", "you were removed from this session")
        return role

    async def may_read_model(self, claims: Claims, sha256: str) -> bool:
        """Admins, and participants (not kicked) of a session whose scene uses the model or
        for which it was uploaded."""
        if claims.is_admin:
            return True
        await self.role_in_session(claims, claims.session)  # raises when kicked
        room = await self.room(claims.session)
        if sha256 in room.scene.models:
            return True
        entry = await asyncio.to_thread(self.models.entry, sha256)
        return entry is not None and claims.session in entry.sessions

    async def may_read_volume(self, claims: Claims, sha256: str) -> bool:
        """Admins, and participants (not kicked) of a session whose scene shows the volume or
        for which it was uploaded (as :meth:`may_read_model`)."""
        if claims.is_admin:
            return True
        await self.role_in_session(claims, claims.session)  # raises when kicked
        room = await self.room(claims.session)
        if any(v.data == sha256 for v in scene_volumes(room.scene).values()):
            return True
        entry = await asyncio.to_thread(self.volumes.entry, sha256)
        return entry is not None and claims.session in entry.sessions

    @contextlib.asynccontextmanager
    async def upload_slot(self, session: str) -> AsyncIterator[None]:
        """Hold one of the upload slots (Busy when none is free, in total or for ``session``)."""
        total = sum(self._uploads.values())
        mine = self._uploads.get(session, 0)
        if total >= self.config.max_uploads or mine >= self.config.max_uploads_per_session:
            raise Busy(
                f"{total} uploads are in flight (at most {self.config.max_uploads}, "
                f"{self.config.max_uploads_per_session} per session); try again shortly"
            )
        self._uploads[session] = mine + 1
        try:
            yield
        finally:
            left = self._uploads[session] - 1
            if left:
                self._uploads[session] = left
            else:
                del self._uploads[session]

    # -- rooms ----------------------------------------------------------------------------------
    async def room(self, session: str) -> Room:
        """The live room of a session, loaded on first use. Raises SessionNotFound."""
        room = self.rooms.get(session)
        if room is not None and room.failed is None:
            return room
        lock = self._room_locks.setdefault(session, asyncio.Lock())
        async with lock:
            room = self.rooms.get(session)
            if room is None or room.failed is not None:
                if await self.store.get_session(session) is None:
                    raise SessionNotFound(f"session {session!r} does not exist")
                if self.cluster is not None:
                    from session.cluster import ClusterRoom

                    room = await ClusterRoom.open_in(
                        session, self.store, self.clock, self.resource, self.config.room,
                        self.cluster,
                    )  # fmt: skip
                else:
                    room = await Room.open(
                        session, self.store, self.clock, self.resource, self.config.room
                    )
                self.rooms[session] = room
            return room

    async def create_session(self, session: str | None = None, **meta: Any) -> SessionInfo:
        """Create a session (random id when None). Raises SessionExists."""
        session = (
            read_id(session, "session") if session is not None else "s-" + secrets.token_hex(4)
        )
        return await self.store.create_session(session, created=self.clock.now(), meta=meta)

    def link(self, token: str) -> str:
        return f"{self.base_url}/join#token={token}"

    async def close(self) -> None:
        """Stop jobs, flush and snapshot every room, close every connection (GOING_AWAY)."""
        self._closing = True
        await self.jobs.close()
        if self._decode_pool is not None:
            self._decode_pool.shutdown(wait=False, cancel_futures=True)
        for room in list(self.rooms.values()):
            await room.close()
        for conn in list(self.connections):
            conn.close_soon(CLOSE_GOING_AWAY, "server shutting down")
        if self.cluster is not None:
            await self.cluster.close()
            self._redis_sync.close()

    def statistics(self) -> ServerStatistics:
        return ServerStatistics(
            rooms=len(self.rooms),
            connections=len(self.connections),
            jobs_running=self.jobs.statistics().running,
            uploads_in_flight=sum(self._uploads.values()),
        )


SERVER_KEY = web.AppKey("session_server", SessionServer)

__all__ = ["SERVER_KEY", "Busy", "ServerConfig", "ServerStatistics", "SessionServer"]
