"""The aiohttp application: the WebSocket endpoint and the HTTP API.

Routes (docs/protocol.md has the details):
    GET  /ws                          WebSocket, msgpack frames
    POST /api/models                  upload a .lat, or a dense STL/OBJ/PLY (converted in a thread)
    GET  /api/models/{sha256}         the .lat bytes; immutable, ETag, cacheable
    GET  /api/models/{sha256}/info    counts
    GET  /api/jobs/{id}               progress of a dense-mesh conversion
    POST /api/sessions                create a session (admin token)
    GET  /api/sessions                list sessions (admin token)
    GET  /api/sessions/{id}           head, epoch, scene hash, who is online
    POST /api/sessions/{id}/tokens    mint a join token (host of the session, or admin)
    POST /api/replays                 open a replay session of a .lrec recording (replay/live.py)
    GET  /api/replays/{sha256}        the recording's bytes; immutable, ETag, cacheable
    GET  /api/health
    GET  /api/stats                   pid, CPU time, room and connection statistics (admin token)

Application resources are set up in a ``cleanup_ctx`` generator; on shutdown every room commits
what is queued and writes a snapshot, then sockets are closed with GOING_AWAY, then the store
is closed.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import secrets
import socket
import time
import weakref
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from aiohttp import WSMsgType, web

from session.auth import AuthError, Claims, TokenSigner, load_secret
from session.clock import Clock, MonotonicClock
from session.connection import Connection
from session.models import (
    DENSE_FORMATS,
    ConvertUnavailable,
    ModelError,
    ModelStore,
    convert_dense,
    is_sha256,
)
from session.ops import ROLES, OpRejected, read_float, read_id, read_int
from session.protocol import (
    CLOSE_FORBIDDEN,
    CLOSE_HELLO_TIMEOUT,
    CLOSE_NO_SESSION,
    CLOSE_NORMAL,
    CLOSE_POLICY,
    CLOSE_PROTOCOL,
    CLOSE_UNAUTHORIZED,
    LEGAL_FRAMES,
    PROTOCOL_VERSION,
    ConnState,
    FrameError,
    Limits,
    TokenBucket,
    decode_frame,
    encode_frame,
    error_frame,
)
from session.room import Room, RoomClosed, RoomConfig
from session.scene import scene_hash
from session.store import OpLog, SessionExists, SessionInfo, SessionNotFound, open_store
from session.web import add_web_routes

log = logging.getLogger("lattice.session")

MAX_FRAME_ERRORS = 100  # bad frames tolerated on a live connection before it is closed
RATE_CLOSE_FACTOR = 10  # close after this many bursts' worth of frames over the rate
UPLOAD_ROLES = frozenset({"host", "presenter", "bot"})
# WebSocket ping interval (s); aiohttp closes a connection whose pong is late by half of it, so
# a silently lost client is noticed (and leaves) within about 7.5 s.
HEARTBEAT = 5.0
# Default SO_SNDBUF of a WebSocket connection (ServerConfig.socket_send_buffer): 64 KiB is
# more than a second of drags for a room of 200 and the tail of a snapshot; the kernel
# doubles it.
SOCKET_SEND_BUFFER = 64 << 10


@dataclass
class ServerConfig:
    """Everything a server needs; only ``data_dir`` is required.

    data_dir: holds session.db, secret.key and models/.
    limits: per-connection protocol limits.
    room: snapshot and resume-ring settings.
    clock: server time (default MonotonicClock).
    store: op log override (default: SQLite in data_dir).
    public_url: base of join links (default http://HOST:PORT of the listening socket).
    max_upload: bytes accepted by POST /api/models.
    socket_send_buffer: SO_SNDBUF requested for every WebSocket connection (Linux doubles it
        and stops autotuning it), so that a slow client holds at most its send queue
        (``limits.send_queue_bytes``) plus this much kernel memory; autotuning would grow it
        to ``net.ipv4.tcp_wmem``'s maximum (4 MB by default). It also caps the bytes in flight
        per connection: at 100 ms round trip, 128 KiB moves about 1.3 MB/s, so raise it for
        large snapshots over long paths. None leaves the kernel's default.
    """

    data_dir: Path
    limits: Limits = field(default_factory=Limits)
    room: RoomConfig = field(default_factory=RoomConfig)
    clock: Clock | None = None
    store: OpLog | None = None
    public_url: str | None = None
    max_upload: int = 256 << 20
    socket_send_buffer: int | None = SOCKET_SEND_BUFFER


@dataclass
class _Job:
    state: str = "running"
    stage: str = "queued"
    progress: float = 0.0  # within the stage
    result: dict | None = None
    error: str | None = None

    def to_json(self) -> dict:
        out: dict[str, Any] = {
            "state": self.state,
            "stage": self.stage,
            "progress": round(self.progress, 4),
        }
        if self.result is not None:
            out["model"] = self.result
        if self.error is not None:
            out["error"] = self.error
        return out


@dataclass(frozen=True, slots=True)
class ServerStatistics:
    rooms: int
    connections: int
    jobs_running: int


class SessionServer:
    """Rooms, store, models and signer of one server process (the app's shared state)."""

    def __init__(self, config: ServerConfig) -> None:
        self.config = config
        self.clock: Clock = config.clock or MonotonicClock()
        self.data_dir = Path(config.data_dir)
        self.signer = TokenSigner(load_secret(self.data_dir), self.clock)
        self.models = ModelStore(self.data_dir / "models")
        self.store: OpLog = config.store or open_store(self.data_dir)
        self.rooms: dict[str, Room] = {}
        self._room_locks: dict[str, asyncio.Lock] = {}
        self.connections: weakref.WeakSet[Connection] = weakref.WeakSet()
        self.jobs: dict[str, _Job] = {}
        self._model_cache: dict[str, dict] = {}
        self.base_url = config.public_url or ""
        self._closing = False

    def model_info(self, sha256: str) -> dict | None:
        """Counts of an uploaded model (memoised: models are immutable)."""
        info = self._model_cache.get(sha256)
        if info is None:
            entry = self.models.entry(sha256)
            if entry is None:
                return None
            info = self._model_cache[sha256] = entry.counts()
        return info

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
                room = await Room.open(
                    session, self.store, self.clock, self.model_info, self.config.room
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
        """Flush and snapshot every room, close every connection (GOING_AWAY)."""
        self._closing = True
        for room in list(self.rooms.values()):
            await room.close()
        for conn in list(self.connections):
            conn.close_soon(1001, "server shutting down")

    def statistics(self) -> ServerStatistics:
        return ServerStatistics(
            rooms=len(self.rooms),
            connections=len(self.connections),
            jobs_running=sum(1 for j in self.jobs.values() if j.state == "running"),
        )


SERVER_KEY = web.AppKey("session_server", SessionServer)


# -- WebSocket ----------------------------------------------------------------------------------


async def _ws_handler(request: web.Request) -> web.StreamResponse:
    server = request.app[SERVER_KEY]
    limits = server.config.limits
    # compress=False: permessage-deflate would re-encode the shared frame bytes per client.
    ws = web.WebSocketResponse(max_msg_size=limits.max_frame, heartbeat=HEARTBEAT, compress=False)
    await ws.prepare(request)
    transport = request.transport
    if transport is not None and server.config.socket_send_buffer is not None:
        sock = transport.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(
                    socket.SOL_SOCKET, socket.SO_SNDBUF, server.config.socket_send_buffer
                )
    conn = Connection(ws, limits, transport=transport)
    server.connections.add(conn)
    writer = asyncio.create_task(conn.run_writer(), name="ws-writer")
    room: Room | None = None
    try:
        room = await _read_loop(server, conn)
    finally:
        if room is not None:
            room.detach(conn)
        conn.close_soon(conn.close_code or CLOSE_NORMAL, conn.close_reason or "bye")
        try:
            await asyncio.wait_for(writer, timeout=5.0)
        except TimeoutError:
            writer.cancel()
            await ws.close()
        server.connections.discard(conn)
    return ws


def _fatal(conn: Connection, close: int, code: str, message: str, **context: Any) -> None:
    conn.send_control(error_frame(code, message, **context))
    conn.close_soon(close, code)


async def _read_loop(server: SessionServer, conn: Connection) -> Room | None:
    limits = server.config.limits
    bucket = TokenBucket(limits.rate, limits.burst, server.clock)
    room: Room | None = None
    bad_frames = 0
    while True:
        try:
            if conn.state is ConnState.AWAITING_HELLO:
                async with asyncio.timeout(limits.hello_timeout):
                    msg = await conn.ws.receive()
            else:
                msg = await conn.ws.receive()
        except TimeoutError:
            _fatal(
                conn,
                CLOSE_HELLO_TIMEOUT,
                "hello_timeout",
                f"no hello within {limits.hello_timeout} s",
            )
            return room
        if msg.type in (WSMsgType.CLOSE, WSMsgType.CLOSING, WSMsgType.CLOSED, WSMsgType.ERROR):
            return room
        if conn.state is ConnState.CLOSING:
            continue
        conn.frames_in += 1
        if room is not None and room.failed is not None:
            return room
        if msg.type != WSMsgType.BINARY:
            frame_error = FrameError(
                "bad_frame", "text frames are not accepted; send binary msgpack"
            )
        elif not bucket.allow():
            conn.rate_limited += 1
            if conn.rate_limited > RATE_CLOSE_FACTOR * limits.burst:
                _fatal(conn, CLOSE_POLICY, "rate_limited", "too many frames over the rate limit")
                return room
            _refuse_over_rate(conn, msg.data, limits)
            continue
        else:
            try:
                frame = decode_frame(msg.data, limits)
                frame_error = None
            except FrameError as exc:
                frame_error = exc
        if frame_error is not None:
            bad_frames += 1
            if conn.state is ConnState.AWAITING_HELLO:
                _fatal(conn, CLOSE_PROTOCOL, frame_error.code, frame_error.message)
                return room
            conn.send_control(error_frame(frame_error.code, frame_error.message))
            if bad_frames > MAX_FRAME_ERRORS:
                _fatal(conn, CLOSE_PROTOCOL, "too_many_errors", "too many malformed frames")
                return room
            continue
        kind = frame["t"]
        if kind not in LEGAL_FRAMES[conn.state]:
            legal = " or ".join(sorted(LEGAL_FRAMES[conn.state]))
            message = f"expected {legal}, got {kind} in {conn.state.value}"
            if conn.state is ConnState.AWAITING_HELLO:
                _fatal(conn, CLOSE_PROTOCOL, "illegal_frame", message)
                return room
            conn.send_control(error_frame("illegal_frame", message, frame=kind))
            continue
        if kind == "hello":
            room = await _hello(server, conn, frame)
            if room is None:
                return None
        elif kind == "op":
            assert room is not None
            room.submit(conn, frame.get("cseq"), frame.get("op"))
        elif kind == "eph":
            assert room is not None
            try:
                room.ephemeral(conn, frame)
            except OpRejected as exc:
                conn.send_control(error_frame(exc.code, exc.message, frame="eph"))
        elif kind == "ping":
            conn.send_control(
                encode_frame(
                    {
                        "t": "pong",
                        "id": frame.get("id") if isinstance(frame.get("id"), int) else None,
                        "ct": frame.get("ct") if isinstance(frame.get("ct"), float | int) else None,
                        "st": server.clock.now(),
                    }
                )
            )
        elif kind == "resync":
            conn.send_snapshot()
        else:  # bye
            conn.close_soon(CLOSE_NORMAL, "bye")
            return room


def _refuse_over_rate(conn: Connection, data: bytes, limits: Limits) -> None:
    """Tell the client a frame was dropped. A dropped op is named by its cseq (its sender waits
    for an answer); other frames are reported on the first and every burst-th drop."""
    message = f"more than {limits.rate:g} frames/s; frame dropped"
    try:
        frame = decode_frame(data, limits)
    except FrameError:
        frame = {}
    cseq = frame.get("cseq")
    if frame.get("t") == "op" and isinstance(cseq, int) and not isinstance(cseq, bool):
        conn.send_control(error_frame("rate_limited", message, cseq=cseq))
    elif conn.rate_limited == 1 or conn.rate_limited % limits.burst == 0:
        conn.send_control(error_frame("rate_limited", message))


async def _hello(server: SessionServer, conn: Connection, frame: dict) -> Room | None:
    """Authenticate and attach; on failure queue the error, close, and return None."""
    try:
        if frame.get("v") != PROTOCOL_VERSION:
            raise OpRejected("bad_version", f"v={frame.get('v')!r}; this server speaks v=1")
        client = read_id(frame.get("client"), "client")
        resume = frame.get("resume")
        if resume is not None:
            if not isinstance(resume, list) or len(resume) != 2:
                raise OpRejected("wrong_type", "resume must be [epoch, seq] or nil")
            resume = (read_int(resume[0], "resume[0]", 0), read_int(resume[1], "resume[1]", 0))
    except OpRejected as exc:
        _fatal(conn, CLOSE_PROTOCOL, exc.code, exc.message, frame="hello")
        return None
    try:
        claims = server.signer.verify(frame.get("token"))
        if claims.is_admin:
            raise AuthError("bad_token", "an admin token cannot join a session")
    except AuthError as exc:
        _fatal(conn, CLOSE_UNAUTHORIZED, exc.code, exc.message, frame="hello")
        return None
    try:
        room = await server.room(claims.session)
    except SessionNotFound:
        _fatal(conn, CLOSE_NO_SESSION, "no_session", f"session {claims.session!r} does not exist")
        return None
    conn.session = claims.session
    conn.participant = claims.participant
    conn.client_id = client
    conn.token_role = claims.role
    conn.state = ConnState.LIVE
    try:
        room.attach(conn, claims.name, claims.role, resume)
    except OpRejected as exc:
        conn.state = ConnState.AWAITING_HELLO
        _fatal(conn, CLOSE_FORBIDDEN, exc.code, exc.message, frame="hello")
        return None
    except RoomClosed as exc:
        _fatal(conn, 1001, "unavailable", str(exc), frame="hello")
        return None
    return room


# -- HTTP ---------------------------------------------------------------------------------------


def _json_error(status: int, code: str, message: str) -> web.Response:
    return web.json_response({"error": code, "message": message}, status=status)


def _claims(request: web.Request, session: str | None = None) -> Claims:
    header = request.headers.get("Authorization", "")
    token = header[7:] if header.startswith("Bearer ") else request.query.get("token")
    if not token:
        raise AuthError("bad_token", "send a token: 'Authorization: Bearer TOKEN' or ?token=")
    return request.app[SERVER_KEY].signer.verify(token, session=session)


def _auth_error(exc: AuthError) -> web.Response:
    return _json_error(401 if exc.code != "forbidden" else 403, exc.code, exc.message)


def _refuse_unless_admin(request: web.Request, why: str) -> web.Response | None:
    """The error response for a request without a valid admin token (403 says ``why``), or
    None when it has one."""
    try:
        claims = _claims(request)
    except AuthError as exc:
        return _auth_error(exc)
    if not claims.is_admin:
        return _json_error(403, "forbidden", why)
    return None


async def _read_body(request: web.Request, limit: int) -> bytes:
    if request.content_length is not None and request.content_length > limit:
        raise web.HTTPRequestEntityTooLarge(max_size=limit, actual_size=request.content_length)
    chunks, size = [], 0
    async for chunk in request.content.iter_chunked(1 << 16):
        size += len(chunk)
        if size > limit:
            raise web.HTTPRequestEntityTooLarge(max_size=limit, actual_size=size)
        chunks.append(chunk)
    return b"".join(chunks)


def _query_number(request: web.Request, name: str, kind: type, lo: float):
    """An optional numeric query parameter (None when absent); OpRejected when malformed."""
    text = request.query.get(name)
    if text is None:
        return None
    try:
        value = kind(text)
    except ValueError:
        raise OpRejected("wrong_type", f"{name}={text!r} is not a {kind.__name__}") from None
    if kind is float:
        return read_float(value, name, lo)
    return read_int(value, name, int(lo))


def _model_json(entry) -> dict:
    return {
        "sha256": entry.sha256,
        "n_vertices": entry.n_vertices,
        "n_edges": entry.n_edges,
        "n_faces": entry.n_faces,
        "n_patches": entry.n_patches,
        "size": entry.size,
        "url": f"/api/models/{entry.sha256}",
    }


async def _post_model(request: web.Request) -> web.Response:
    server = request.app[SERVER_KEY]
    try:
        claims = _claims(request)
    except AuthError as exc:
        return _auth_error(exc)
    if not claims.is_admin and claims.role not in UPLOAD_ROLES:
        return _json_error(403, "forbidden", f"role {claims.role} may not upload models")
    fmt = request.query.get("format")
    if fmt is None:
        name = request.query.get("filename", "")
        fmt = name.rsplit(".", 1)[-1].lower() if "." in name else "lat"
    if fmt != "lat" and fmt not in DENSE_FORMATS:
        return _json_error(
            400, "bad_value", f"format={fmt!r} is not lat or one of {', '.join(DENSE_FORMATS)}"
        )
    data = await _read_body(request, server.config.max_upload)
    if fmt == "lat":
        try:
            entry = await asyncio.to_thread(server.models.put_lat, data)
        except ModelError as exc:
            return _json_error(400, "bad_model", str(exc))
        return web.json_response(_model_json(entry), status=201)
    try:
        tolerance = _query_number(request, "tolerance", float, 0.0)
        max_faces = _query_number(request, "max_faces", int, 1)
    except OpRejected as exc:
        return _json_error(400, exc.code, exc.message)
    try:
        import lattice_core.convert  # noqa: F401  (availability check only)
    except ImportError:
        return _json_error(
            501,
            "not_implemented",
            "dense mesh upload needs lattice_core.convert, which this build lacks; "
            "upload a .lat file (format=lat) instead",
        )
    job_id = secrets.token_hex(8)
    job = server.jobs[job_id] = _Job()

    def progress(stage: str, fraction: float) -> None:  # runs in the worker thread
        job.stage, job.progress = str(stage), min(1.0, max(0.0, float(fraction)))

    def work() -> dict:
        lat = convert_dense(data, fmt, tolerance=tolerance, max_faces=max_faces, progress=progress)
        return _model_json(server.models.put_lat(lat))

    async def run() -> None:
        try:
            job.result = await asyncio.to_thread(work)
            job.state, job.stage, job.progress = "done", "done", 1.0
        except (ModelError, ConvertUnavailable) as exc:
            job.state, job.error = "failed", str(exc)
        except Exception as exc:  # a converter bug must still end the job, visibly
            log.exception("conversion job %s failed", job_id)
            job.state, job.error = "failed", f"internal error: {exc!r}"

    task = asyncio.create_task(run())
    if request.query.get("wait") in ("1", "true"):
        await task
        if job.state == "failed":
            return _json_error(400, "bad_model", job.error or "conversion failed")
        return web.json_response(job.result, status=201)
    return web.json_response(
        {"job": job_id, "status": f"/api/jobs/{job_id}", **job.to_json()}, status=202
    )


async def _get_job(request: web.Request) -> web.Response:
    try:
        _claims(request)
    except AuthError as exc:
        return _auth_error(exc)
    job = request.app[SERVER_KEY].jobs.get(request.match_info["job"])
    if job is None:
        return _json_error(404, "not_found", "no such job")
    return web.json_response(job.to_json())


_IMMUTABLE = "private, max-age=31536000, immutable"


async def _get_model(request: web.Request) -> web.StreamResponse:
    server = request.app[SERVER_KEY]
    try:
        _claims(request)
    except AuthError as exc:
        return _auth_error(exc)
    sha = request.match_info["sha"]
    return await _immutable_blob(request, sha, server.models.path(sha), "model")


async def _get_model_info(request: web.Request) -> web.Response:
    server = request.app[SERVER_KEY]
    try:
        _claims(request)
    except AuthError as exc:
        return _auth_error(exc)
    entry = await asyncio.to_thread(server.models.entry, request.match_info["sha"])
    if entry is None:
        return _json_error(404, "not_found", "model is not stored here")
    return web.json_response(_model_json(entry), headers={"Cache-Control": _IMMUTABLE})


async def _json_body(request: web.Request) -> dict | None:
    """The request's JSON object ({} without a body), or None if it is not a JSON object."""
    if not request.can_read_body:
        return {}
    try:
        body = await request.json()
    except ValueError:
        return None
    return body if isinstance(body, dict) else None


def _session_json(info: SessionInfo) -> dict:
    return {
        "session": info.session,
        "epoch": info.epoch,
        "head": info.head,
        "created": info.created,
        "meta": dict(info.meta),
    }


async def _post_session(request: web.Request) -> web.Response:
    server = request.app[SERVER_KEY]
    if (
        refusal := _refuse_unless_admin(request, "creating sessions needs an admin token")
    ) is not None:
        return refusal
    body = await _json_body(request)
    if body is None:
        return _json_error(400, "wrong_type", "body must be a JSON object")
    name = body.get("name", "")
    try:
        info = await server.create_session(body.get("session"), name=str(name)[:200])
    except OpRejected as exc:
        return _json_error(400, exc.code, exc.message)
    except SessionExists as exc:
        return _json_error(409, "exists", str(exc))
    return web.json_response(_session_json(info), status=201)


async def _list_sessions(request: web.Request) -> web.Response:
    server = request.app[SERVER_KEY]
    if (
        refusal := _refuse_unless_admin(request, "listing sessions needs an admin token")
    ) is not None:
        return refusal
    return web.json_response([_session_json(i) for i in await server.store.list_sessions()])


async def _get_session(request: web.Request) -> web.Response:
    server = request.app[SERVER_KEY]
    session = request.match_info["session"]
    try:
        _claims(request, session=session)
    except AuthError as exc:
        return _auth_error(exc)
    try:
        room = await server.room(session)
    except SessionNotFound as exc:
        return _json_error(404, "no_session", str(exc))
    # Read the scene and its seq together: ops may commit while the store lookup awaits.
    scene, seq, epoch = room.committed_scene, room.committed, room.epoch
    info = await server.store.get_session(session)
    return web.json_response(
        {
            "session": session,
            "meta": {} if info is None else dict(info.meta),
            "epoch": epoch,
            "seq": seq,
            "hash": scene_hash(scene),
            "server_time": server.clock.now(),
            "online": sorted(p for p, person in scene.participants.items() if person.online),
            "nodes": sorted(scene.nodes),
        }
    )


async def _post_token(request: web.Request) -> web.Response:
    server = request.app[SERVER_KEY]
    session = request.match_info["session"]
    try:
        claims = _claims(request, session=session)
    except AuthError as exc:
        return _auth_error(exc)
    if not claims.is_admin:
        room = server.rooms.get(session)
        live_role = None if room is None else room.effective_role(claims.participant, claims.role)
        if (live_role or claims.role) != "host":
            return _json_error(403, "forbidden", "minting tokens needs the host role")
    if await server.store.get_session(session) is None:
        return _json_error(404, "no_session", f"session {session!r} does not exist")
    body = await _json_body(request)
    if body is None:
        return _json_error(400, "wrong_type", "body must be a JSON object")
    role = body.get("role", "viewer")
    if role not in ROLES:
        return _json_error(400, "bad_value", f"role={role!r} is not one of {', '.join(ROLES)}")
    try:
        ttl = read_float(body.get("ttl", 8 * 3600.0), "ttl", 1.0, 30 * 86400.0)
        token = server.signer.mint(
            session,
            role,
            name=str(body.get("name", ""))[:200],
            ttl=ttl,
            participant=body.get("participant"),
        )
    except (OpRejected, ValueError) as exc:
        return _json_error(400, "bad_value", str(exc))
    return web.json_response({"token": token, "link": server.link(token)}, status=201)


async def _post_replay(request: web.Request) -> web.Response:
    server = request.app[SERVER_KEY]
    if (
        refusal := _refuse_unless_admin(request, "opening a replay session needs an admin token")
    ) is not None:
        return refusal
    from replay.format import RecordingError
    from replay.live import open_replay

    data = await _read_body(request, server.config.max_upload)
    try:
        info = await open_replay(
            server,
            data,
            session=request.query.get("session"),
            name=request.query.get("name"),
            autoplay=request.query.get("autoplay") in ("1", "true"),
        )
    except RecordingError as exc:
        return _json_error(400, "bad_recording", str(exc))
    except ModelError as exc:
        return _json_error(400, "bad_model", str(exc))
    except OpRejected as exc:
        return _json_error(400, exc.code, exc.message)
    except SessionExists as exc:
        return _json_error(409, "exists", str(exc))
    return web.json_response(info.to_json(), status=201)


async def _get_replay(request: web.Request) -> web.StreamResponse:
    server = request.app[SERVER_KEY]
    try:
        _claims(request)
    except AuthError as exc:
        return _auth_error(exc)
    from replay.live import replay_path

    sha = request.match_info["sha"]
    path = replay_path(server.data_dir, sha) if is_sha256(sha) else None
    return await _immutable_blob(request, sha, path, "recording")


async def _immutable_blob(
    request: web.Request, sha: str, path: Path | None, what: str
) -> web.StreamResponse:
    """Serve content-addressed bytes: immutable, ETag = sha256, 304 when the client has them."""
    if path is None or not path.is_file():
        return _json_error(404, "not_found", f"{what} {sha} is not stored here")
    etag = f'"{sha}"'
    headers = {"ETag": etag, "Cache-Control": _IMMUTABLE}
    if etag in request.headers.get("If-None-Match", ""):
        return web.Response(status=304, headers=headers)
    data = await asyncio.to_thread(path.read_bytes)
    return web.Response(body=data, content_type="application/octet-stream", headers=headers)


async def _health(request: web.Request) -> web.Response:
    stats = request.app[SERVER_KEY].statistics()
    return web.json_response({"ok": True, "rooms": stats.rooms, "connections": stats.connections})


async def _stats(request: web.Request) -> web.Response:
    """Statistics for load tools: the pid (to read the process's CPU from /proc on the same
    host), this process's CPU seconds, and every room's and connection's statistics()."""
    server = request.app[SERVER_KEY]
    if (
        refusal := _refuse_unless_admin(request, "server statistics need an admin token")
    ) is not None:
        return refusal
    return web.json_response(
        {
            "pid": os.getpid(),
            "cpu_s": time.process_time(),
            "limits": asdict(server.config.limits),
            "server": asdict(server.statistics()),
            "rooms": [asdict(room.statistics()) for room in server.rooms.values()],
            "connections": [
                {"client": conn.client_id, **asdict(conn.statistics())}
                for conn in list(server.connections)
            ],
        }
    )


def create_app(config: ServerConfig) -> web.Application:
    """The aiohttp application for ``config`` (the store opens when the app starts)."""
    app = web.Application(client_max_size=config.max_upload)
    holder: dict[str, SessionServer] = {}

    async def lifecycle(app: web.Application):
        server = SessionServer(config)
        app[SERVER_KEY] = server
        holder["server"] = server
        yield
        await server.store.close()

    async def on_shutdown(app: web.Application) -> None:
        server = holder.get("server")
        if server is not None:
            await server.close()

    app.cleanup_ctx.append(lifecycle)
    app.on_shutdown.append(on_shutdown)
    app.router.add_get("/ws", _ws_handler)
    app.router.add_post("/api/models", _post_model)
    app.router.add_get("/api/models/{sha}", _get_model)
    app.router.add_get("/api/models/{sha}/info", _get_model_info)
    app.router.add_get("/api/jobs/{job}", _get_job)
    app.router.add_post("/api/sessions", _post_session)
    app.router.add_get("/api/sessions", _list_sessions)
    app.router.add_get("/api/sessions/{session}", _get_session)
    app.router.add_post("/api/sessions/{session}/tokens", _post_token)
    app.router.add_post("/api/replays", _post_replay)
    app.router.add_get("/api/replays/{sha}", _get_replay)
    app.router.add_get("/api/health", _health)
    app.router.add_get("/api/stats", _stats)
    add_web_routes(app)  # the browser client at / and /join, and the CSP (session/web.py)
    return app


@dataclass
class RunningServer:
    """A started server: its runner, bound port, and shared state."""

    runner: web.AppRunner
    host: str
    port: int
    server: SessionServer

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://{self.host}:{self.port}/ws"

    async def stop(self) -> None:
        with contextlib.suppress(RuntimeError):
            await self.runner.cleanup()


async def start_server(
    config: ServerConfig, host: str = "127.0.0.1", port: int = 0
) -> RunningServer:
    """Start serving ``config`` on host:port (0 = an ephemeral port); returns the bound port."""
    app = create_app(config)
    runner = web.AppRunner(app, handle_signals=False, shutdown_timeout=5.0)
    await runner.setup()
    site = web.TCPSite(runner, host, port)
    await site.start()
    bound = runner.addresses[0][1]
    server = app[SERVER_KEY]
    if not server.base_url:
        server.base_url = f"http://{host}:{bound}"
    return RunningServer(runner, host, bound, server)
