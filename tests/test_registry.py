"""The op registry: a new op type is one record, and the whole server follows it.

The dummy type ``bookmark.set`` (a named camera bookmark, kept in a scene part of its own) is
registered in one place, :func:`_register_dummy`; the test then shows it validated, authorised,
applied, logged, replayed from the log, and announced in ``welcome.permissions``.
"""

from __future__ import annotations

from collections.abc import Mapping

import aiohttp
import msgpack
import pytest
import pytest_asyncio

from clients.client import SessionClient
from session.fields import field_of, read_id, read_point
from session.ops import OpRejected, validate
from session.optype import STAGE_ROLES, OpType, permissions, register, unregister
from session.scene import EMPTY_SCENE, apply, scene_hash
from session.state import ScenePart, register_part, unregister_part, with_part
from session.store import SqliteOpLog
from tests.server_support import Raw, mint, serve


def _schema(op: Mapping, stamped: bool) -> dict:
    return {
        "bookmark": read_id(field_of(op, "bookmark"), "bookmark"),
        "eye": read_point(field_of(op, "eye"), "eye"),
    }


def _apply(scene, op):
    marks = dict(scene.part("bookmarks"))
    marks[op["bookmark"]] = (op["eye"], op["by"])
    return with_part(scene, "bookmarks", marks)


def _register_dummy() -> None:
    register_part(
        ScenePart(
            "bookmarks",
            {},
            lambda marks: {
                k: {"by": by, "eye": list(eye)} for k, (eye, by) in sorted(marks.items())
            },
            lambda wire: {k: (tuple(map(float, v["eye"])), v["by"]) for k, v in wire.items()},
        )
    )
    register(OpType("bookmark.set", ("bookmark", "eye"), _schema, _apply, STAGE_ROLES))


@pytest.fixture
def dummy_op_type():
    _register_dummy()
    yield
    unregister("bookmark.set")
    unregister_part("bookmarks")


@pytest_asyncio.fixture
async def running(tmp_path, dummy_op_type):
    server = await serve(tmp_path)
    yield server
    await server.stop()


def test_a_registered_type_is_validated_and_its_part_encoded(dummy_op_type):
    with pytest.raises(OpRejected, match=r"bookmark\.set has no field 'colour'"):
        validate(
            {"type": "bookmark.set", "bookmark": "b", "eye": [0, 0, 1], "colour": 1}, stamped=False
        )
    with pytest.raises(OpRejected, match=r"eye\[2\]=inf is not finite"):
        validate(
            {"type": "bookmark.set", "bookmark": "b", "eye": [0, 0, float("inf")]}, stamped=False
        )
    before = scene_hash(EMPTY_SCENE)  # an empty part leaves the encoding as it was
    record = {
        "type": "bookmark.set",
        "bookmark": "b",
        "eye": [1, 2, 3],
        **{"seq": 1, "ts": 1.0, "by": "p-1", "client": None, "cseq": None},
    }
    scene = apply(EMPTY_SCENE, record)
    assert scene.part("bookmarks") == {"b": ((1.0, 2.0, 3.0), "p-1")}
    assert scene_hash(scene) != before
    assert "bookmark.set" in permissions()["ops"]


@pytest.mark.asyncio
async def test_a_registered_type_is_authorised_applied_logged_and_replayed(tmp_path, running):
    presenter = SessionClient(running.url, mint(running, "presenter"))
    viewer = SessionClient(running.url, mint(running, "viewer"))
    try:
        await presenter.connect()
        await viewer.connect()
        with pytest.raises(OpRejected, match=r"role viewer may not send bookmark\.set"):
            await viewer.submit({"type": "bookmark.set", "bookmark": "b", "eye": [0, 0, 1]})
        seq = await presenter.submit({"type": "bookmark.set", "bookmark": "b", "eye": [0, 0, 9]})
        await viewer.wait_seq(max(seq, running.server.rooms["s1"].committed))
        assert viewer.scene.part("bookmarks")["b"][0] == (0.0, 0.0, 9.0)
        assert viewer.scene_hash() == scene_hash(running.server.rooms["s1"].committed_scene)
    finally:
        await presenter.close()
        await viewer.close()
    async with aiohttp.ClientSession() as http:
        raw = await Raw.open(http, running, hello=False)
        await raw.send({"t": "hello", "v": 1, "token": mint(running, "viewer"), "client": "c"})
        welcome = await raw.recv_type("welcome")
        await raw.ws.close()
    assert welcome["permissions"]["ops"]["bookmark.set"] == sorted(STAGE_ROLES)
    await running.stop()  # commits everything queued, the last leaves included
    live = running.server.rooms["s1"].committed_scene
    store = SqliteOpLog(tmp_path / "data" / "session.db")
    try:
        records = [msgpack.unpackb(r.data, raw=False) for r in await store.read("s1", 0)]
    finally:
        await store.close()
    assert any(r["type"] == "bookmark.set" for r in records)  # logged
    scene = EMPTY_SCENE
    for record in records:
        scene = apply(scene, record)
    assert scene_hash(scene) == scene_hash(live)  # replayed from the log
