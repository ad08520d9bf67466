"""The HTTP API (docs/protocol.md section 10) and the middleware that turns errors into answers.

Handlers raise; :func:`error_middleware` answers: AuthError -> 401 (403 for ``forbidden``),
SessionNotFound -> 404, OpRejected and ModelError -> 400, Busy -> 429 with ``Retry-After``.
Every answer is JSON ``{"error": code, "message": text}``, so no handler repeats a preamble.

Uploads are streamed to a file in ``DATA/uploads/`` as they arrive, refused as soon as they pass
their cap, and hold one of a bounded number of upload slots; decoding runs in worker threads
(at most ``decode_slots`` at once) and conversion in a job process (session.jobs).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import secrets
import time
from collections.abc import Awaitable, Callable
from dataclasses import asdict
from pathlib import Path
from urllib.parse import parse_qsl, urlencode

from aiohttp import web
from aiohttp.abc import AbstractAccessLogger

from lattice_core.atomic import TEMP_PREFIX
from session.auth import AuthError, Claims
from session.fields import read_bool
from session.jobs import Busy
from session.models import DENSE_FORMATS, FILE_MODE, ModelEntry, ModelError, is_sha256
from session.ops import ROLES, OpRejected, read_float, read_id, read_int
from session.scene import scene_hash
from session.service import SERVER_KEY, SessionServer
from session.store import SessionExists, SessionInfo, SessionNotFound

IMMUTABLE = "private, max-age=31536000, immutable"
UPLOAD_ROLES = frozenset({"host", "presenter", "bot", "admin"})
JSON_BODY_LIMIT = 1 << 20  # bytes of a JSON request body (the app's client_max_size)


def json_error(status: int, code: str, message: str, **headers: str) -> web.Response:
    return web.json_response({"error": code, "message": message}, status=status, headers=headers)


@web.middleware
async def error_middleware(
    request: web.Request, handler: Callable[[web.Request], Awaitable[web.StreamResponse]]
) -> web.StreamResponse:
    try:
        return await handler(request)
    except AuthError as exc:
        return json_error(403 if exc.code == "forbidden" else 401, exc.code, exc.message)
    except SessionNotFound as exc:
        return json_error(404, "no_session", str(exc))
    except OpRejected as exc:
        return json_error(400, exc.code, exc.message)
    except ModelError as exc:
        return json_error(400, "bad_model", str(exc))
    except Busy as exc:
        return json_error(429, "busy", str(exc), **{"Retry-After": "5"})


def claims_of(request: web.Request, session: str | None = None) -> Claims:
    """The request's verified token (``Authorization: Bearer`` or ``?token=``). Raises AuthError."""
    header = request.headers.get("Authorization", "")
    token = header[7:] if header.startswith("Bearer ") else request.query.get("token")
    if not token:
        raise AuthError("bad_token", "send a token: 'Authorization: Bearer TOKEN' or ?token=")
    return request.app[SERVER_KEY].signer.verify(token, session=session)


def require_admin(request: web.Request, why: str) -> Claims:
    claims = claims_of(request)
    if not claims.is_admin:
        raise AuthError("forbidden", why)
    return claims


async def spool_upload(request: web.Request, limit: int, folder: Path) -> Path:
    """Stream the request body into a new 0600 file in ``folder``; returns its path (the
    caller deletes it). 413 as soon as the body passes ``limit`` bytes (or claims to)."""
    if request.content_length is not None and request.content_length > limit:
        raise web.HTTPRequestEntityTooLarge(max_size=limit, actual_size=request.content_length)
    path = folder / f"{TEMP_PREFIX}upload-{secrets.token_hex(8)}"
    size = 0
    try:
        with open(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, FILE_MODE), "wb") as fh:
            async for chunk in request.content.iter_chunked(1 << 16):
                size += len(chunk)
                if size > limit:
                    raise web.HTTPRequestEntityTooLarge(max_size=limit, actual_size=size)
                fh.write(chunk)
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return path


def query_number(request: web.Request, name: str, kind: type, lo: float) -> float | int | None:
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


def model_json(entry: ModelEntry) -> dict:
    return {
        "sha256": entry.sha256,
        "n_vertices": entry.n_vertices,
        "n_edges": entry.n_edges,
        "n_faces": entry.n_faces,
        "n_patches": entry.n_patches,
        "size": entry.size,
        "url": f"/api/models/{entry.sha256}",
    }


def immutable_bytes(request: web.Request, sha: str, data: bytes | None, what: str) -> web.Response:
    """Serve content-addressed bytes: immutable, ETag = sha256, 304 when the client has them."""
    if data is None:
        return json_error(404, "not_found", f"{what} {sha} is not stored here")
    etag = f'"{sha}"'
    headers = {"ETag": etag, "Cache-Control": IMMUTABLE}
    if etag in request.headers.get("If-None-Match", ""):
        return web.Response(status=304, headers=headers)
    return web.Response(body=data, content_type="application/octet-stream", headers=headers)


async def json_body(request: web.Request) -> dict:
    """The request's JSON object ({} without a body); OpRejected when it is not one."""
    if not request.can_read_body:
        return {}
    try:
        body = await request.json()
    except ValueError:
        body = None
    if not isinstance(body, dict):
        raise OpRejected("wrong_type", "body must be a JSON object")
    return body


# -- models and jobs ----------------------------------------------------------------------------


async def _post_model(request: web.Request) -> web.Response:
    server = request.app[SERVER_KEY]
    claims = claims_of(request)
    session = claims.session
    role = "admin" if claims.is_admin else await server.role_in_session(claims, session)
    if role not in UPLOAD_ROLES:
        raise AuthError("forbidden", f"role {role} may not upload models")
    fmt = request.query.get("format")
    if fmt is None:
        name = request.query.get("filename", "")
        fmt = name.rsplit(".", 1)[-1].lower() if "." in name else "lat"
    if fmt != "lat" and fmt not in DENSE_FORMATS:
        raise OpRejected(
            "bad_value", f"format={fmt!r} is not lat or one of {', '.join(DENSE_FORMATS)}"
        )
    tolerance = query_number(request, "tolerance", float, 0.0)
    max_faces = query_number(request, "max_faces", int, 1)
    owner = None if claims.is_admin else session
    async with server.upload_slot(session):
        limit = server.config.max_model_bytes if fmt == "lat" else server.config.max_upload
        path = await spool_upload(request, limit, server.uploads_dir)
        if fmt == "lat":
            try:
                data = await asyncio.to_thread(path.read_bytes)
                entry = await server.store_lat(data, owner)
            finally:
                path.unlink(missing_ok=True)
            return web.json_response(model_json(entry), status=201)

    async def store(lat: bytes) -> dict:
        return model_json(await server.store_lat(lat, owner))

    job = server.jobs.submit(
        session,
        "convert",
        "session.models:convert_dense",
        (str(path), fmt, tolerance, max_faces, request.query.get("best_effort") in ("1", "true")),
        store,
        cleanup=lambda: path.unlink(missing_ok=True),
    )
    if request.query.get("wait") in ("1", "true"):
        await server.jobs.wait(job)
        if job.state == "failed":
            raise ModelError(job.error or "conversion failed")
        return web.json_response(job.result, status=201)
    return web.json_response({"status": f"/api/jobs/{job.id}", **job.to_json()}, status=202)


async def _get_job(request: web.Request) -> web.Response:
    server = request.app[SERVER_KEY]
    claims = claims_of(request)
    job = server.jobs.get(request.match_info["job"])
    if job is None or not (claims.is_admin or claims.session == job.session):
        return json_error(404, "not_found", "no such job")
    await server.role_in_session(claims, job.session)  # a kick ends it
    return web.json_response(job.to_json())


async def _readable_model(request: web.Request) -> tuple[SessionServer, str]:
    server = request.app[SERVER_KEY]
    claims = claims_of(request)
    sha = request.match_info["sha"]
    if not is_sha256(sha) or not await server.may_read_model(claims, sha):
        # The same answer for "not stored" and "not yours": no probing of other sessions.
        raise _NotReadable(sha)
    return server, sha


class _NotReadable(Exception):
    def __init__(self, sha: str) -> None:
        self.sha = sha


async def _get_model(request: web.Request) -> web.StreamResponse:
    try:
        server, sha = await _readable_model(request)
    except _NotReadable as exc:
        return json_error(404, "not_found", f"model {exc.sha} is not stored here")
    return immutable_bytes(request, sha, await server.model_bytes(sha), "model")


async def _get_model_info(request: web.Request) -> web.Response:
    try:
        server, sha = await _readable_model(request)
    except _NotReadable as exc:
        return json_error(404, "not_found", f"model {exc.sha} is not stored here")
    entry = await asyncio.to_thread(server.models.entry, sha)
    if entry is None:
        return json_error(404, "not_found", "model is not stored here")
    return web.json_response(model_json(entry), headers={"Cache-Control": IMMUTABLE})


# -- sessions and tokens ------------------------------------------------------------------------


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
    require_admin(request, "creating sessions needs an admin token")
    body = await json_body(request)
    name = body.get("name", "")
    try:
        info = await server.create_session(body.get("session"), name=str(name)[:200])
    except SessionExists as exc:
        return json_error(409, "exists", str(exc))
    return web.json_response(_session_json(info), status=201)


async def _list_sessions(request: web.Request) -> web.Response:
    server = request.app[SERVER_KEY]
    require_admin(request, "listing sessions needs an admin token")
    return web.json_response([_session_json(i) for i in await server.store.list_sessions()])


async def _get_session(request: web.Request) -> web.Response:
    server = request.app[SERVER_KEY]
    session = request.match_info["session"]
    await server.role_in_session(claims_of(request, session=session), session)
    room = await server.room(session)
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
    """Mint a join token. A host may mint tokens for new participants only: its role is the
    scene's (a kicked or revoked host mints nothing, whatever its token says), and a
    participant id the session already knows (someone else's) is refused."""
    server = request.app[SERVER_KEY]
    session = request.match_info["session"]
    claims = claims_of(request, session=session)
    if await server.store.get_session(session) is None:
        raise SessionNotFound(f"session {session!r} does not exist")
    role_now = await server.role_in_session(claims, session)
    if role_now not in ("host", "admin"):
        raise AuthError("forbidden", "minting tokens needs the host role")
    body = await json_body(request)
    role = body.get("role", "viewer")
    if role not in ROLES:
        raise OpRejected("bad_value", f"role={role!r} is not one of {', '.join(ROLES)}")
    participant = body.get("participant")
    if participant is not None:
        read_id(participant, "participant")
        known = (await server.room(session)).scene.participants
        if not claims.is_admin and participant in known:
            raise AuthError(
                "forbidden",
                f"participant={participant!r} already belongs to this session; "
                "a host mints tokens for new participants only",
            )
    ttl = read_float(body.get("ttl", 8 * 3600.0), "ttl", 1.0, 30 * 86400.0)
    reusable = read_bool(body.get("reusable", False), "reusable")
    try:
        token = server.signer.mint(
            session,
            role,
            name=str(body.get("name", ""))[:200],
            ttl=ttl,
            participant=participant,
            reusable=reusable,
        )
    except ValueError as exc:
        raise OpRejected("bad_value", str(exc)) from exc
    return web.json_response({"token": token, "link": server.link(token)}, status=201)


# -- operations ---------------------------------------------------------------------------------


async def _health(request: web.Request) -> web.Response:
    stats = request.app[SERVER_KEY].statistics()
    return web.json_response({"ok": True, "rooms": stats.rooms, "connections": stats.connections})


async def _stats(request: web.Request) -> web.Response:
    """Statistics for load tools: the pid (to read the process's CPU from /proc on the same
    host), this process's CPU seconds, and every room's and connection's statistics()."""
    server = request.app[SERVER_KEY]
    require_admin(request, "server statistics need an admin token")
    gate = server.gate
    return web.json_response(
        {
            "pid": os.getpid(),
            "cpu_s": time.process_time(),
            "limits": asdict(server.config.limits),
            "server": asdict(server.statistics()),
            "listener": None if gate is None else asdict(gate.statistics()),
            "jobs": asdict(server.jobs.statistics()),
            "rooms": [asdict(room.statistics()) for room in server.rooms.values()],
            "connections": [
                {"client": conn.client_id, **asdict(conn.statistics())}
                for conn in list(server.connections)
            ],
        }
    )


def add_api_routes(app: web.Application) -> None:
    app.middlewares.append(error_middleware)
    app.router.add_post("/api/models", _post_model)
    app.router.add_get("/api/models/{sha}", _get_model)
    app.router.add_get("/api/models/{sha}/info", _get_model_info)
    app.router.add_get("/api/jobs/{job}", _get_job)
    app.router.add_post("/api/sessions", _post_session)
    app.router.add_get("/api/sessions", _list_sessions)
    app.router.add_get("/api/sessions/{session}", _get_session)
    app.router.add_post("/api/sessions/{session}/tokens", _post_token)
    app.router.add_get("/api/health", _health)
    app.router.add_get("/api/stats", _stats)


class RedactingAccessLogger(AbstractAccessLogger):
    """The access log, with the value of every ``token`` query parameter replaced by
    ``REDACTED``: a join token in a log is a credential anyone who reads the log can use."""

    def log(self, request: web.BaseRequest, response: web.StreamResponse, time: float) -> None:
        if not self.logger.isEnabledFor(20):  # INFO
            return
        path = request.path
        if request.query_string:
            pairs = parse_qsl(request.query_string, keep_blank_values=True)
            path += "?" + urlencode(
                [(k, "REDACTED" if k == "token" else v) for k, v in pairs], safe="/:,"
            )
        with contextlib.suppress(Exception):
            self.logger.info(
                '%s "%s %s HTTP/%d.%d" %d %d %.6f',
                request.remote,
                request.method,
                path,
                request.version.major,
                request.version.minor,
                response.status,
                response.body_length,
                time,
            )
