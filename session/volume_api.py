"""The HTTP API of volumes (docs/protocol.md, section 14): upload, describe, slice, reconstruct.

- ``POST /api/volumes``: a volume file (DICOM zip or file, NIfTI, NRRD, MetaImage ``.mha``) is
  streamed to ``uploads/`` and parsed in a job process (:func:`session.volumes.parse_volume`,
  with the readers' ``max_bytes`` limit); with ``?volume=ID`` the uploader's ``volume.add``
  follows once it is stored. Hosts, presenters and bots.
- ``GET /api/volumes/{sha256}``: its geometry (never its samples).
- ``GET /api/volumes/{sha256}/slices/{axis}/{index}?window=W&level=L``: one slice as an 8-bit
  grey PNG, rendered on demand and cached (session.slice_images); immutable, with an ETag.
- ``POST /api/volumes/{sha256}/reconstruct``: a structure of the volume as a Lattice model, in
  a job process with progress (``GET /api/jobs/{id}``); the model is added to the session as
  the requester's ``node.add`` when it is ready, so it appears for everyone.

A volume is readable by the participants of a session that shows it or for which it was
uploaded (``SessionServer.may_read_volume``); to anyone else it does not exist (404).
:func:`attach_volume` is the same parse for a file on the server's own disk (the demo scenes).
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Awaitable, Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from aiohttp import web

from lattice_core.volume.data import VolumeError
from session.auth import AuthError, Claims
from session.fields import MAX_NAME_LEN, read_float, read_floats, read_point, read_text
from session.jobs import Job
from session.models import ModelError
from session.ops import OpRejected, read_id, read_int
from session.optype import OP_TYPES
from session.optypes.volumes import AXES, read_axis, read_level, read_window
from session.rest import (
    IMMUTABLE,
    UPLOAD_ROLES,
    claims_of,
    json_body,
    json_error,
    model_json,
    spool_upload,
)
from session.service import SERVER_KEY, SessionServer
from session.volumes import VolumeEntry

#: Upload formats and the file suffix the readers recognise them by.
FORMATS = {
    "zip": ".zip",  # a DICOM series
    "dcm": ".dcm",
    "nii": ".nii",
    "nii.gz": ".nii.gz",
    "nrrd": ".nrrd",
    "mha": ".mha",
}
VOLUME_JOB = "volume"
RECONSTRUCT_JOB = "reconstruct"


def _format_of(request: web.Request) -> str:
    fmt = request.query.get("format")
    if fmt is None:
        name = request.query.get("filename", "").lower()
        fmt = next((f for f, suffix in FORMATS.items() if name.endswith(suffix)), "")
    if fmt not in FORMATS:
        raise OpRejected(
            "bad_value",
            f"format={fmt!r} is not one of {', '.join(FORMATS)} (or give ?filename= with one "
            "of those suffixes; a DICOM folder travels as a .zip)",
        )
    return fmt


async def _uploader(request: web.Request) -> tuple[SessionServer, Claims]:
    server = request.app[SERVER_KEY]
    claims = claims_of(request)
    role = "admin" if claims.is_admin else await server.role_in_session(claims, claims.session)
    if role not in UPLOAD_ROLES:
        raise AuthError("forbidden", f"role {role} may not upload volumes or reconstruct models")
    return server, claims


def attach_volume(
    server: SessionServer,
    session: str,
    source: Path,
    *,
    owner: str | None = None,
    modality: str | None = None,
    shown_as: str | None = None,
    then: Callable[[VolumeEntry], Awaitable[dict]] | None = None,
    cleanup: Callable[[], None] | None = None,
) -> Job:
    """Parse a volume file (on the server's own disk, or a spooled upload) in a job of
    ``session`` and store it for ``owner`` (who may read it from then on; None: the server's
    own); ``then(entry)`` runs once it is stored and gives more keys of the job's result.
    ``cleanup`` runs when the job ends either way; ``shown_as`` names the file in messages.
    Raises Busy when too many jobs run."""
    store = server.volumes
    parsed = store.temp_path()

    async def finish(result: bytes) -> dict:
        entry = VolumeEntry.from_json(json.loads(result))
        stored = await asyncio.to_thread(store.commit, parsed, entry, owner)
        extra = {} if then is None else await then(stored)
        return {**stored.to_json(), **extra}

    def done() -> None:
        parsed.unlink(missing_ok=True)
        if cleanup is not None:
            cleanup()

    return server.jobs.submit(
        session,
        VOLUME_JOB,
        "session.volumes:parse_volume",
        (str(source), str(parsed), server.config.max_volume_bytes, modality, shown_as),
        finish,
        cleanup=done,
        result_key="volume",
    )


async def _add_to_scene(server: SessionServer, claims: Claims, op: dict) -> int:
    """Sequence ``op`` as the claims' participant; returns its seq once durable.

    The participant may not have joined over the WebSocket (a host scripting over HTTP), so
    the op is authorised by their role over HTTP now (the scene's once they joined, else the
    token's; a kick counts at once) against the op type's roles.
    """
    role = await server.role_in_session(claims, claims.session)
    if role not in OP_TYPES[op["type"]].roles:
        raise AuthError("forbidden", f"role {role} may not send {op['type']}")
    room = await server.room(claims.session)
    seq = room.sequence(op, claims.participant, system=True)
    await room.wait_committed(seq)
    return seq


async def _finish_job(request: web.Request, job: Job, failure: type[Exception]) -> web.Response:
    server = request.app[SERVER_KEY]
    if request.query.get("wait") in ("1", "true"):
        await server.jobs.wait(job)
        if job.state == "failed":
            raise failure(job.error or f"{job.kind} failed")
        return web.json_response(job.to_json()[job.result_key], status=201)
    return web.json_response({"status": f"/api/jobs/{job.id}", **job.to_json()}, status=202)


async def _post_volume(request: web.Request) -> web.Response:
    server, claims = await _uploader(request)
    session = claims.session
    fmt = _format_of(request)
    modality = request.query.get("modality")
    if modality not in (None, "CT", "MR"):
        raise OpRejected("bad_value", f"modality={modality!r} is not CT or MR")
    add = None
    if "volume" in request.query:
        if claims.is_admin:
            raise OpRejected("bad_value", "an admin token has no session to add the volume to")
        add = {
            "type": "volume.add",
            "volume": read_id(request.query["volume"], "volume"),
            "name": read_text(request.query.get("name", ""), "name", MAX_NAME_LEN),
        }
    owner = None if claims.is_admin else session
    async with server.upload_slot(session):
        spooled = await spool_upload(request, server.config.max_upload, server.uploads_dir)
    source = spooled.with_name(spooled.name + FORMATS[fmt])  # the readers go by the suffix
    spooled.rename(source)

    async def then(entry: VolumeEntry) -> dict:
        if add is None:
            return {}
        seq = await _add_to_scene(server, claims, {**add, "data": entry.sha256})
        return {"added": add["volume"], "seq": seq}

    job = attach_volume(
        server,
        session,
        source,
        owner=owner,
        modality=modality,
        shown_as="the uploaded volume",
        then=then,
        cleanup=lambda: source.unlink(missing_ok=True),
    )
    return await _finish_job(request, job, VolumeError)


async def _readable(request: web.Request) -> tuple[SessionServer, VolumeEntry | None]:
    server = request.app[SERVER_KEY]
    claims = claims_of(request)
    sha = request.match_info["sha"]
    entry = await asyncio.to_thread(server.volumes.entry, sha)
    if entry is None or not await server.may_read_volume(claims, sha):
        return server, None  # the same answer for "not stored" and "not yours"
    return server, entry


def _not_found(request: web.Request) -> web.Response:
    return json_error(404, "not_found", f"volume {request.match_info['sha']} is not stored here")


async def _get_volume(request: web.Request) -> web.Response:
    _, entry = await _readable(request)
    if entry is None:
        return _not_found(request)
    return web.json_response(entry.to_json(), headers={"Cache-Control": IMMUTABLE})


def _query_float(request: web.Request, name: str) -> float:
    text = request.query.get(name)
    if text is None:
        raise OpRejected("missing_field", f"the slice needs ?{name}=")
    try:
        return float(text)
    except ValueError:
        raise OpRejected("wrong_type", f"{name}={text!r} is not a number") from None


async def _get_slice(request: web.Request) -> web.StreamResponse:
    server, entry = await _readable(request)
    if entry is None:
        return _not_found(request)
    axis = read_axis(request.match_info["axis"])
    try:
        index = int(request.match_info["index"])
    except ValueError:
        text = request.match_info["index"]
        raise OpRejected("wrong_type", f"index={text!r} is not an integer") from None
    count = entry.shape[entry.index_axes[AXES.index(axis)]]
    read_int(index, "index", 0, count - 1)
    window = read_window(_query_float(request, "window"))
    level = read_level(_query_float(request, "level"))
    key = (entry.sha256, axis, index, window, level)
    etag = server.slices.etag(key)
    headers = {"ETag": etag, "Cache-Control": IMMUTABLE}
    if etag in request.headers.get("If-None-Match", ""):
        return web.Response(status=304, headers=headers)
    data = await server.slices.png(*key)
    return web.Response(body=data, content_type="image/png", headers=headers)


async def _post_reconstruct(request: web.Request) -> web.Response:
    server, claims = await _uploader(request)
    if claims.is_admin:
        raise OpRejected("bad_value", "an admin token has no session to add the model to")
    _, entry = await _readable(request)
    if entry is None:
        return _not_found(request)
    body = await json_body(request)
    options = _reconstruct_options(body)
    node: dict[str, Any] = {
        "type": "node.add",
        "node": read_id(body.get("node"), "node"),
        "name": read_text(body.get("name", ""), "name", MAX_NAME_LEN),
    }
    if "color" in body:
        node["color"] = list(read_floats(body["color"], "color", 3, 0.0, 1.0))
    if "opacity" in body:
        node["opacity"] = read_float(body["opacity"], "opacity", 0.0, 1.0)
    room = await server.room(claims.session)
    if node["node"] in room.scene.nodes:
        raise OpRejected("exists", f"node={node['node']!r} already exists")

    async def finish(lat: bytes) -> dict:
        async with server.decode_slots:
            model = await asyncio.to_thread(server.models.put_lat, lat, claims.session)
        seq = await _add_to_scene(server, claims, {**node, "model": model.sha256})
        return {**model_json(model), "node": node["node"], "seq": seq}

    path = server.volumes.path(entry.sha256)
    job = server.jobs.submit(
        claims.session,
        RECONSTRUCT_JOB,
        "session.volumes:reconstruct_volume",
        (str(path), json.dumps(asdict(entry)), options),
        finish,
    )
    return await _finish_job(request, job, ModelError)


def _reconstruct_options(body: dict) -> dict:
    """The reconstruction options of a request body, checked (exactly one of preset and
    threshold; seed a world point; tolerance and max_faces as the converter takes them)."""
    given = [k for k in ("preset", "threshold") if k in body]
    if len(given) != 1:
        raise OpRejected("bad_value", "give exactly one of 'preset' and 'threshold'")
    out: dict = {}
    if "preset" in body:
        if body["preset"] not in ("bone", "skin"):
            raise OpRejected("bad_value", f"preset={body['preset']!r} is not bone or skin")
        out["preset"] = body["preset"]
    else:
        out["threshold"] = read_float(body["threshold"], "threshold", -1e9, 1e9)
    if "seed" in body:
        out["seed"] = read_point(body["seed"], "seed")
    if "tolerance" in body:
        out["tolerance"] = read_float(body["tolerance"], "tolerance", 1e-5, 0.1)
    if "max_faces" in body:
        out["max_faces"] = read_int(body["max_faces"], "max_faces", 4, 200_000)
    return out


@web.middleware
async def _volume_errors(request: web.Request, handler) -> web.StreamResponse:
    try:
        return await handler(request)
    except VolumeError as exc:
        return json_error(400, "bad_volume", str(exc))


def add_volume_routes(app: web.Application) -> None:
    """Add the routes of this module (and the answer 400 ``bad_volume`` for a volume that does
    not parse)."""
    app.middlewares.append(_volume_errors)
    app.router.add_post("/api/volumes", _post_volume)
    app.router.add_get("/api/volumes/{sha}", _get_volume)
    app.router.add_get("/api/volumes/{sha}/slices/{axis}/{index}", _get_slice)
    app.router.add_post("/api/volumes/{sha}/reconstruct", _post_reconstruct)
