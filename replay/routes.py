"""The server's replay routes, added through the ``lattice.routes`` entry point (pyproject):

    POST /api/replays                 open a replay session of a .lrec recording (admin token)
    GET  /api/replays/{sha256}        the recording's bytes, for participants of its sessions

The recording is streamed to a file as it arrives (refused past the server's upload cap),
checked in a worker thread within the format's limits, and only then stored.
"""

from __future__ import annotations

import asyncio

from aiohttp import web

from replay.format import RecordingError
from replay.live import REPLAYS_DIR, open_replay, replay_name
from session.models import is_sha256
from session.rest import claims_of, immutable_bytes, json_error, require_admin, spool_upload
from session.service import SERVER_KEY
from session.store import SessionExists


async def _post_replay(request: web.Request) -> web.Response:
    server = request.app[SERVER_KEY]
    require_admin(request, "opening a replay session needs an admin token")
    async with server.upload_slot("*"):
        path = await spool_upload(request, server.config.max_upload, server.uploads_dir)
        try:
            data = await asyncio.to_thread(path.read_bytes)
        finally:
            path.unlink(missing_ok=True)
    try:
        async with server.replay_checks:
            info = await open_replay(
                server,
                data,
                session=request.query.get("session"),
                name=request.query.get("name"),
                autoplay=request.query.get("autoplay") in ("1", "true"),
            )
    except RecordingError as exc:
        return json_error(400, "bad_recording", str(exc))
    except SessionExists as exc:
        return json_error(409, "exists", str(exc))
    return web.json_response(info.to_json(), status=201)


async def _get_replay(request: web.Request) -> web.StreamResponse:
    """The recording, for admins and for participants of a replay session that shows it."""
    server = request.app[SERVER_KEY]
    claims = claims_of(request)
    sha = request.match_info["sha"]
    readable = claims.is_admin
    if not readable and is_sha256(sha):
        await server.role_in_session(claims, claims.session)  # a kick ends it
        info = await server.store.get_session(claims.session)
        readable = info is not None and info.meta.get("replay") == sha
    data = await server.get_blob(REPLAYS_DIR, replay_name(sha)) if readable else None
    return immutable_bytes(request, sha, data, "recording")


def add_replay_routes(app: web.Application) -> None:
    app.router.add_post("/api/replays", _post_replay)
    app.router.add_get("/api/replays/{sha}", _get_replay)
