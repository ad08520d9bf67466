"""The server over real sockets on 127.0.0.1 (ephemeral ports): permissions, hostile frames,
handshake errors, rate limits, exactly-once, kicks, playback timing, slow readers, HTTP, and a
SIGKILL during a burst of ops."""

from __future__ import annotations

import asyncio
import io
import signal
import time

import msgpack
import pytest

from clients.client import SessionClient
from session.auth import ADMIN_SESSION, signer_for
from session.cli import ensure_session
from session.clock import MonotonicClock
from session.ops import IDENTITY, PLAY_LEAD, OpRejected
from session.protocol import Limits, encode_frame
from session.scene import EMPTY_SCENE, apply, scene_from_wire, scene_hash
from session.store import SqliteOpLog
from session.timeline import playback_position
from tests.server_support import Raw, mint, serve, spawn_server, upload

# -- permissions --------------------------------------------------------------------------------

# Written out independently of session.ops.OP_ROLES: what each role may do.
ALLOWED = {
    "host": {
        "node.add",
        "node.remove",
        "node.transform",
        "node.opacity",
        "node.visibility",
        "node.color",
        "lattice.move",
        "lattice.weights",
        "track.add",
        "track.remove",
        "playback.play",
        "playback.pause",
        "playback.seek",
        "playback.rate",
        "annotation.add",
        "annotation.edit",
        "annotation.remove",
        "incision.add",
        "incision.remove",
        "chat.post",
        "role.grant",
        "role.revoke",
        "participant.kick",
    },
    "presenter": {
        "node.add",
        "node.remove",
        "node.transform",
        "node.opacity",
        "node.visibility",
        "node.color",
        "lattice.move",
        "lattice.weights",
        "track.add",
        "track.remove",
        "playback.play",
        "playback.pause",
        "playback.seek",
        "playback.rate",
        "annotation.add",
        "annotation.edit",
        "annotation.remove",
        "incision.add",
        "incision.remove",
        "chat.post",
    },
    "editor": {
        "node.transform",
        "node.opacity",
        "node.visibility",
        "node.color",
        "lattice.move",
        "lattice.weights",
        "annotation.add",
        "annotation.edit",
        "annotation.remove",
        "incision.add",
        "incision.remove",
        "chat.post",
    },
    "viewer": {"chat.post"},
}
ALLOWED["bot"] = ALLOWED["presenter"]
EPH_ALLOWED = {
    "host": {"pointer", "camera", "follow", "drag"},
    "presenter": {"pointer", "camera", "follow", "drag"},
    "editor": {"pointer", "camera", "drag"},
    "viewer": {"pointer", "camera"},
    "bot": {"pointer", "camera", "drag"},
}


def op_catalogue(role: str, sha: str, victim: str) -> list[dict]:
    """One valid op of every type, in an order in which each applies (ids unique per role)."""
    n, a, i, t = f"n-{role}", f"a-{role}", f"i-{role}", f"t-{role}"
    return [
        {"type": "node.add", "node": n, "model": sha},
        {"type": "node.transform", "node": "base", "transform": list(IDENTITY)},
        {"type": "node.opacity", "node": "base", "opacity": 0.5},
        {"type": "node.visibility", "node": "base", "visible": False},
        {"type": "node.color", "node": "base", "color": [0.1, 0.2, 0.3]},
        {"type": "lattice.move", "node": "base", "indices": [0], "positions": [[1, 2, 3]]},
        {
            "type": "lattice.weights",
            "node": "base",
            "target": "edge",
            "indices": [0],
            "weights": [0.5],
        },
        {
            "type": "track.add",
            "track": t,
            "node": "base",
            "times": [0, 1],
            "poses": [[0, 0, 0, 1, 0, 0, 0]] * 2,
        },
        {"type": "track.remove", "track": t if role in ("host", "presenter", "bot") else "t-h"},
        {"type": "playback.play"},
        {"type": "playback.pause"},
        {"type": "playback.seek", "position": 0.5},
        {"type": "playback.rate", "rate": 2.0},
        {"type": "annotation.add", "annotation": a, "anchor": ["base", 1, 0.5, 0.5], "text": "x"},
        {"type": "annotation.edit", "annotation": a, "text": "y"},
        {"type": "annotation.remove", "annotation": a},
        {
            "type": "incision.add",
            "incision": i,
            "node": "base",
            "points": [[0, 0.1, 0.1], [1, 0.9, 0.9]],
        },
        {"type": "incision.remove", "incision": i},
        {"type": "chat.post", "text": f"hello from {role}"},
        {"type": "role.grant", "participant": victim, "role": "editor"},
        {"type": "role.revoke", "participant": victim},
        {"type": "node.remove", "node": n if role in ("host", "presenter", "bot") else "base"},
        {"type": "participant.kick", "participant": victim},
        {"type": "participant.join", "participant": "p-fake", "name": "x", "role": "host"},
        {"type": "participant.leave", "participant": victim},
    ]


EPHEMERAL = {
    "pointer": {"anchor": ["base", 0, 0.5, 0.5], "ct": 1.25},  # ct: passed through
    "camera": {"eye": [0, 0, 100], "target": [0, 0, 0], "up": [0, 1, 0], "fov": 30},
    "follow": {"on": True},
    "drag": {"node": "base", "transform": list(IDENTITY)},
}


async def settled_state(client: SessionClient, attempts: int = 50) -> dict:
    """The server's state once it is quiet and the client's mirror is at its committed seq.

    Ops the server makes itself (a participant leaving after a close) can land between asking
    for the state and comparing it, so ask until two answers agree and the mirror caught up.
    """
    previous = None
    for _ in range(attempts):
        state = await client.server_state()
        await client.wait_seq(state["seq"], timeout=5)
        same = previous is not None and (previous["seq"], previous["hash"]) == (
            state["seq"],
            state["hash"],
        )
        if same and client.seq == state["seq"]:
            return state
        previous = state
        await asyncio.sleep(0.05)
    raise AssertionError(f"mirror at seq {client.seq} never settled on the server's {state}")


@pytest.mark.asyncio
async def test_permission_matrix(running, demo_lat):
    sha = await upload(running, demo_lat)
    admin = SessionClient(running.url, mint(running, "host", name="setup"))
    await admin.connect()
    await admin.submit({"type": "node.add", "node": "base", "model": sha})
    await admin.submit(
        {
            "type": "track.add",
            "track": "t-h",
            "node": "base",
            "times": [0],
            "poses": [[0, 0, 0, 1, 0, 0, 0]],
        }
    )
    await admin.submit(
        {
            "type": "annotation.add",
            "annotation": "a-h",
            "anchor": ["base", 0, 0, 0],
            "text": "host's",
        }
    )
    for role in ("host", "presenter", "editor", "viewer", "bot"):
        victim = SessionClient(
            running.url, mint(running, "viewer", participant=f"p-v-{role}"), reconnect=False
        )
        await victim.connect()
        client = SessionClient(running.url, mint(running, role, name=role))
        await client.connect()
        for op in op_catalogue(role, sha, victim.participant):
            kind = op["type"]
            if kind in ALLOWED[role]:
                seq = await client.submit(op)
                assert seq is not None and client.seq >= seq, (role, kind)
            else:
                with pytest.raises(OpRejected) as info:
                    await client.submit(op)
                assert info.value.code == "forbidden", (role, kind, info.value.message)
        # Editors and bots may not touch what others wrote.
        if role in ("editor", "bot"):
            with pytest.raises(OpRejected, match="only change its own"):
                await client.submit({"type": "annotation.edit", "annotation": "a-h", "text": "z"})
        errors: list[tuple] = []
        client.on(
            "error",
            lambda code, message, frame, errors=errors: errors.append((frame.get("frame"), code)),
        )
        for kind, fields in EPHEMERAL.items():
            client.send_ephemeral(kind, **fields)
        await client.submit({"type": "chat.post", "text": "flush"})  # frames are handled in order
        refused = {k for k in EPHEMERAL if k not in EPH_ALLOWED[role]}
        assert sorted(errors) == sorted(("eph", "forbidden") for _ in refused), role
        await admin.wait_seq(client.seq)
        seen = {kind for (by, kind, _) in admin.presence if by == client.participant}
        assert seen == EPH_ALLOWED[role], role
        assert admin.presence[(client.participant, "pointer", None)]["ct"] == 1.25
        await client.close()
        await victim.close()
    state = await settled_state(admin)
    assert state["hash"] == admin.scene_hash()
    await admin.close()


# -- hostile frames -----------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_bad_frames_get_clear_errors_and_the_server_stays_up(running, http):
    raw = await Raw.open(http, running, mint(running, "host"))
    nan = [1.0, 0.0, 0.0, float("nan"), *list(IDENTITY[4:])]
    cases = [
        (b"\xc1\x00", {"code": "malformed"}),
        (
            encode_frame(
                {
                    "t": "op",
                    "cseq": 1,
                    "op": {"type": "node.transform", "node": "n", "transform": nan},
                }
            ),
            {"code": "not_finite", "cseq": 1, "message": "transform[3]=nan is not finite"},
        ),
        (encode_frame({"t": "op", "cseq": "x", "op": {}}), {"code": "wrong_type", "frame": "op"}),
        (encode_frame({"t": "op", "cseq": 2}), {"code": "wrong_type", "cseq": 2}),
        (
            encode_frame({"t": "op", "cseq": 3, "op": {"type": "chat.post", "text": 5}}),
            {"code": "wrong_type", "cseq": 3, "message": "text=5 (int) is not a string"},
        ),
        (
            encode_frame({"t": "op", "cseq": 4, "op": {"type": "node.nuke"}}),
            {"code": "unknown_type", "cseq": 4},
        ),
        (encode_frame({"t": "launch"}), {"code": "bad_frame"}),
        (encode_frame({"t": "hello", "v": 1}), {"code": "illegal_frame"}),
        (
            encode_frame(
                {
                    "t": "eph",
                    "kind": "camera",
                    "eye": [0, 0, float("inf")],
                    "target": [0, 0, 0],
                    "up": [0, 1, 0],
                    "fov": 30,
                }
            ),
            {"code": "not_finite", "frame": "eph"},
        ),
        (
            encode_frame({"t": "op", "x": [[[[[[[[[[[[[[[[[[1]]]]]]]]]]]]]]]]]]}),
            {"code": "too_deep"},
        ),
        (msgpack.packb({"t": "op", "x": msgpack.ExtType(1, b"zz")}), {"code": "malformed"}),
    ]
    for data, expected in cases:
        await raw.send(data)
        frame = await raw.recv_type("error")
        for key, value in expected.items():
            if key == "message":
                assert value in frame["message"], frame
            else:
                assert frame.get(key) == value, (expected, frame)
    await raw.ws.send_str("hello as text")
    assert (await raw.recv_type("error"))["code"] == "bad_frame"
    # An oversized frame closes this connection (1009), and only this one.
    await raw.send(encode_frame({"t": "op", "cseq": 9, "op": {"text": "x" * 300_000}}))
    code, _ = await raw.closed()
    assert code == 1009
    async with http.get(running.url + "/api/health") as resp:
        assert (await resp.json())["ok"] is True
    client = SessionClient(running.url, mint(running, "viewer"))
    await client.connect()
    assert await client.submit({"type": "chat.post", "text": "still here"}) > 0
    await client.close()


@pytest.mark.asyncio
async def test_handshake_errors(tmp_path, http):
    running = await serve(tmp_path, limits=Limits(hello_timeout=0.3))
    try:
        expired = running.server.signer.mint("s1", "host", ttl=0.001)
        forged = mint(running, "host")[:-4] + "AAAA"
        cases = [
            (
                {"t": "op", "cseq": 1, "op": {}},
                4002,
                "illegal_frame",
                "expected hello, got op in AWAITING_HELLO",
            ),
            ({"t": "hello", "v": 1, "token": forged, "client": "c"}, 4001, "forged", ""),
            ({"t": "hello", "v": 1, "token": expired, "client": "c"}, 4001, "expired", ""),
            ({"t": "hello", "v": 1, "token": "nonsense", "client": "c"}, 4001, "bad_token", ""),
            ({"t": "hello", "v": 1, "client": "c"}, 4001, "bad_token", ""),
            (
                {
                    "t": "hello",
                    "v": 1,
                    "client": "c",
                    "token": running.server.signer.mint(ADMIN_SESSION, "host"),
                },
                4001,
                "bad_token",
                "admin",
            ),
            (
                {
                    "t": "hello",
                    "v": 1,
                    "client": "c",
                    "token": running.server.signer.mint("nope", "host"),
                },
                4004,
                "no_session",
                "nope",
            ),
            (
                {"t": "hello", "v": 2, "client": "c", "token": mint(running, "host")},
                4002,
                "bad_version",
                "v=2",
            ),
            (
                {"t": "hello", "v": 1, "client": "bad id", "token": mint(running, "host")},
                4002,
                "bad_value",
                "client=",
            ),
            (
                {
                    "t": "hello",
                    "v": 1,
                    "client": "c",
                    "token": mint(running, "host"),
                    "resume": "x",
                },
                4002,
                "wrong_type",
                "resume",
            ),
        ]
        await asyncio.sleep(0.01)
        for frame, close, code, text in cases:
            raw = await Raw.open(http, running, hello=False)
            await raw.send(frame)
            got, frames = await raw.closed()
            assert got == close, (frame, got, frames)
            assert frames[-1]["code"] == code and text in frames[-1]["message"], frames
        raw = await Raw.open(http, running, hello=False)  # says nothing
        got, frames = await raw.closed()
        assert got == 4008 and frames[-1]["code"] == "hello_timeout"
    finally:
        await running.stop()


@pytest.mark.asyncio
async def test_rate_limit(tmp_path, http):
    running = await serve(tmp_path, limits=Limits(rate=20.0, burst=10))
    try:
        raw = await Raw.open(http, running, mint(running, "viewer"))
        for i in range(40):
            await raw.send({"t": "ping", "id": i, "ct": 0.0})
        frames = []
        while len(frames) < 12:
            frames.append(await raw.recv())
        kinds = [f["t"] for f in frames]
        assert kinds.count("error") >= 1 and "rate_limited" in {f.get("code") for f in frames}
        assert kinds.count("pong") <= 12  # the burst, plus refills during the test
        await raw.send({"t": "op", "cseq": 5, "op": {"type": "chat.post", "text": "x"}})
        refused = await raw.recv_type("error")
        while "cseq" not in refused:  # skip reports about the dropped pings
            refused = await raw.recv_type("error")
        assert refused["code"] == "rate_limited" and refused["cseq"] == 5  # named: no hang
        for i in range(200):  # far past the limit: the connection is closed (1008)
            await raw.send({"t": "ping", "id": i})
        code, _ = await raw.closed()
        assert code == 1008
    finally:
        await running.stop()


# -- exactly once, kicks, grants --------------------------------------------------------------


@pytest.mark.asyncio
async def test_resend_is_applied_exactly_once(running, http):
    token = mint(running, "editor", participant="p-once")
    op = {"t": "op", "cseq": 1, "op": {"type": "chat.post", "text": "once"}}
    raw = await Raw.open(http, running, token, client="c-once")
    await raw.send(op)
    first = await raw.recv_type("ack")
    await raw.ws.close()
    raw = await Raw.open(http, running, token, client="c-once")
    await raw.send(op)  # the same client op again after a reconnect
    again = await raw.recv_type("ack")
    assert again["seq"] == first["seq"] and again.get("dup") is True
    await raw.send({"t": "op", "cseq": 2, "op": {"type": "chat.post", "text": "twice?"}})
    assert (await raw.recv_type("ack"))["seq"] > first["seq"]
    room = running.server.rooms["s1"]
    records = [msgpack.unpackb(r.data) for r in await running.server.store.read("s1", 0)]
    assert [r["cseq"] for r in records if r["client"] == "c-once"] == [1, 2]
    assert sum(m.text == "once" for m in room.committed_scene.chat) == 1


@pytest.mark.asyncio
async def test_kick_and_grant(running, http, demo_lat):
    sha = await upload(running, demo_lat)
    host = SessionClient(running.url, mint(running, "host"))
    await host.connect()
    await host.submit({"type": "node.add", "node": "n", "model": sha})
    token = mint(running, "viewer", participant="p-guest")
    guest = SessionClient(running.url, token, reconnect=False)
    await guest.connect()
    ann = {
        "type": "annotation.add",
        "annotation": "g1",
        "anchor": ["n", 0, 0.5, 0.5],
        "text": "guest note",
    }
    with pytest.raises(OpRejected, match=r"role viewer may not send annotation\.add"):
        await guest.submit(ann)
    await host.submit({"type": "role.grant", "participant": "p-guest", "role": "editor"})
    await guest.wait_seq(host.seq)
    assert guest.role == "viewer" and guest.scene.participants["p-guest"].role == "editor"
    await guest.submit(ann)  # the grant took effect on the live connection
    raw = await Raw.open(http, running, token, client="c-guest2")  # second tab of the guest
    await host.submit({"type": "participant.kick", "participant": "p-guest"})
    code, frames = await raw.closed()
    assert code == 4003 and frames[-1]["code"] == "kicked"
    raw = await Raw.open(http, running, hello=False)
    await raw.send({"t": "hello", "v": 1, "token": token, "client": "c-guest3"})
    code, frames = await raw.closed()
    assert code == 4003 and "was kicked" in frames[-1]["message"]
    await host.close()
    await guest.close()


# -- playback on the server clock ---------------------------------------------------------------


class OffsetClock(MonotonicClock):
    """Server time far from the clients' clocks, so clock sync has something to find."""

    def now(self) -> float:
        return super().now() + 5000.0


@pytest.mark.asyncio
async def test_playback_is_scheduled_on_server_time(tmp_path, demo_lat):
    running = await serve(tmp_path, clock=OffsetClock())
    try:
        sha = await upload(running, demo_lat)
        presenter = SessionClient(running.url, mint(running, "presenter"))
        viewer = SessionClient(running.url, mint(running, "viewer"))
        await presenter.connect()
        await viewer.connect()
        for client in (presenter, viewer):
            offset = await client.sync_clock(samples=8)
            assert offset == pytest.approx(5000.0, abs=0.05)
        await presenter.submit({"type": "node.add", "node": "jaw", "model": sha})
        await presenter.submit(
            {
                "type": "track.add",
                "track": "t",
                "node": "jaw",
                "times": [0.0, 60.0],
                "poses": [[0, 0, 0, 1, 0, 0, 0]] * 2,
            }
        )
        records = []
        presenter.on("op", lambda record, scene: records.append(record))
        await presenter.submit({"type": "playback.play"})
        play = records[-1]
        assert play["at"] == pytest.approx(play["ts"] + PLAY_LEAD)  # the server-side lead
        await presenter.submit(
            {"type": "playback.seek", "position": 1.0, "at": presenter.server_now() - 30}
        )  # past: clamped to ts
        assert records[-1]["at"] == records[-1]["ts"]
        await viewer.wait_seq(presenter.seq)
        await asyncio.sleep(0.3)
        a = playback_position(presenter.scene, presenter.server_now())
        b = playback_position(viewer.scene, viewer.server_now())
        assert a > 1.2 and abs(a - b) < 0.016  # same frame at 60 fps
        await presenter.close()
        await viewer.close()
    finally:
        await running.stop()


# -- slow reader --------------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_slow_client_does_not_delay_others(tmp_path, http):
    limits = Limits(rate=100_000.0, burst=100_000, send_queue_bytes=64 * 1024)
    running = await serve(tmp_path, limits=limits)
    try:
        slow = await Raw.open(http, running, mint(running, "viewer"), client="c-slow")
        writer = SessionClient(running.url, mint(running, "editor"))
        reader = SessionClient(running.url, mint(running, "viewer"))
        await writer.connect()
        await reader.connect()
        text = "x" * 1800
        started = time.monotonic()
        latencies = []
        for batch in range(30):
            sent = time.monotonic()
            cseqs = [
                writer.send({"type": "chat.post", "text": f"{batch} {text}"}) for _ in range(100)
            ]
            for cseq in cseqs:
                await writer.wait_acked(cseq)
            latencies.append(time.monotonic() - sent)
        await reader.wait_seq(writer.seq, timeout=10)
        elapsed = time.monotonic() - started
        conn = next(c for c in running.server.connections if c.client_id == "c-slow")
        stats = conn.statistics()
        assert stats.resyncs >= 1, stats  # moved to resync instead of buffering without bound
        assert stats.peak_queued_bytes <= limits.send_queue_bytes
        assert elapsed < 10 and max(latencies) < 2.0, (elapsed, latencies)
        # Now the slow client reads everything and ends up with the server's scene.
        scene, seq = EMPTY_SCENE, 0
        target = running.server.rooms["s1"].committed
        while seq < target:
            frame = await slow.recv(timeout=10)
            if frame["t"] == "snapshot":
                scene, seq = scene_from_wire(frame["scene"]), frame["seq"]
            elif frame["t"] == "ops":
                for record in frame["ops"]:
                    if record["seq"] > seq:
                        assert record["seq"] == seq + 1, "gap after resync"
                        scene, seq = apply(scene, record), record["seq"]
        assert scene_hash(scene) == scene_hash(running.server.rooms["s1"].committed_scene)
        await writer.close()
        await reader.close()
    finally:
        await running.stop()


# -- HTTP ---------------------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_models_over_http(running, http, demo_lat):
    url = running.url + "/api/models"
    host = {"Authorization": "Bearer " + mint(running, "host")}
    viewer = {"Authorization": "Bearer " + mint(running, "viewer")}
    async with http.post(url, data=demo_lat, headers=host) as resp:
        assert resp.status == 201
        entry = await resp.json()
    assert entry["n_vertices"] == 184 and entry["n_patches"] > 0
    sha = entry["sha256"]
    async with http.post(url, data=demo_lat, headers=host) as resp:
        assert resp.status == 201 and (await resp.json())["sha256"] == sha
    async with http.get(f"{url}/{sha}", headers=viewer) as resp:
        assert resp.status == 200 and await resp.read() == demo_lat
        assert resp.headers["ETag"] == f'"{sha}"'
        assert "immutable" in resp.headers["Cache-Control"]
    async with http.get(f"{url}/{sha}", headers={**viewer, "If-None-Match": f'"{sha}"'}) as resp:
        assert resp.status == 304
    async with http.get(f"{url}/{sha}/info", headers=viewer) as resp:
        assert (await resp.json())["n_edges"] == entry["n_edges"]
    async with http.get(f"{url}/{'0' * 64}", headers=viewer) as resp:
        assert resp.status == 404
    async with http.get(f"{url}/{sha}") as resp:
        assert resp.status == 401 and (await resp.json())["error"] == "bad_token"
    async with http.post(url, data=demo_lat, headers=viewer) as resp:
        assert resp.status == 403
    async with http.post(url, data=b"LAT?garbage", headers=host) as resp:
        body = await resp.json()
        assert resp.status == 400 and "not a valid .lat" in body["message"]
    async with http.post(url + "?format=gltf", data=b"x", headers=host) as resp:
        assert resp.status == 400
    # node.add is stamped with the model's counts from the store
    client = SessionClient(running.url, mint(running, "presenter"))
    await client.connect()
    with pytest.raises(OpRejected, match="has not been uploaded"):
        await client.submit({"type": "node.add", "node": "n", "model": "1" * 64})
    await client.submit({"type": "node.add", "node": "n", "model": sha})
    assert client.scene.models[sha].n_patches == entry["n_patches"]
    tri = await client.tessellation("n", 2)
    assert len(tri.faces) > 0
    await client.close()


def _stl_sphere() -> bytes:
    import trimesh

    buffer = io.BytesIO()
    trimesh.creation.icosphere(subdivisions=3, radius=20).export(buffer, file_type="stl")
    return buffer.getvalue()


@pytest.mark.slow
@pytest.mark.asyncio
async def test_dense_upload(running, http):
    headers = {"Authorization": "Bearer " + mint(running, "host")}
    async with http.post(
        running.url + "/api/models?format=stl&max_faces=24", data=_stl_sphere(), headers=headers
    ) as resp:
        assert resp.status == 202
        job = await resp.json()
    for _ in range(600):
        async with http.get(running.url + job["status"], headers=headers) as resp:
            state = await resp.json()
        if state["state"] != "running":
            break
        await asyncio.sleep(0.1)
    assert state["state"] == "done", state
    assert state["progress"] == 1.0 and state["model"]["n_vertices"] > 0
    async with http.get(
        running.url + "/api/models/" + state["model"]["sha256"], headers=headers
    ) as resp:
        assert resp.status == 200
    async with http.post(
        running.url + "/api/models?format=stl&wait=1", data=b"solid junk", headers=headers
    ) as resp:
        assert resp.status == 400


@pytest.mark.asyncio
async def test_sessions_over_http(running, http):
    admin = {"Authorization": "Bearer " + running.server.signer.mint(ADMIN_SESSION, "host")}
    async with http.post(
        running.url + "/api/sessions", json={"session": "s2", "name": "Case 2"}, headers=admin
    ) as resp:
        assert resp.status == 201 and (await resp.json())["session"] == "s2"
    async with http.post(
        running.url + "/api/sessions", json={"session": "s2"}, headers=admin
    ) as resp:
        assert resp.status == 409
    async with http.post(
        running.url + "/api/sessions",
        json={"session": "s3"},
        headers={"Authorization": "Bearer " + mint(running, "host")},
    ) as resp:
        assert resp.status == 403
    async with http.post(running.url + "/api/sessions", data=b"{not json", headers=admin) as resp:
        assert resp.status == 400 and (await resp.json())["error"] == "wrong_type"
    async with http.get(running.url + "/api/sessions", headers=admin) as resp:
        assert [s["session"] for s in await resp.json()] == ["s1", "s2"]
    host = {"Authorization": "Bearer " + running.server.signer.mint("s2", "host")}
    async with http.post(
        running.url + "/api/sessions/s2/tokens",
        json={"role": "editor", "name": "Dr E"},
        headers=host,
    ) as resp:
        assert resp.status == 201
        minted = await resp.json()
    assert minted["link"].startswith(running.url + "/join#token=")
    async with http.post(
        running.url + "/api/sessions/s2/tokens",
        json={"role": "editor"},
        headers={"Authorization": "Bearer " + minted["token"]},
    ) as resp:
        assert resp.status == 403
    async with http.post(
        running.url + "/api/sessions/s1/tokens", json={"role": "editor"}, headers=host
    ) as resp:
        assert resp.status == 401  # a token for s2 is not valid for s1
    client = SessionClient(minted["link"])
    await client.connect()
    assert client.role == "editor" and client.session == "s2"
    state = await settled_state(client)
    assert state["hash"] == client.scene_hash() and client.participant in state["online"]
    await client.close()


# -- SIGKILL during a burst ---------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.asyncio
async def test_sigkill_during_burst_keeps_every_acked_op(tmp_path):
    data = tmp_path / "data"
    await ensure_session(data, "s1")
    signer = signer_for(data)
    proc, url = await spawn_server(data)
    acked: list[tuple[str, int, int]] = []
    clients = [SessionClient(url, signer.mint("s1", "editor"), reconnect=False) for _ in range(3)]
    try:
        for client in clients:
            await client.connect()

        async def burst(client: SessionClient) -> None:
            window = asyncio.Semaphore(100)

            async def one(i: int) -> None:
                try:
                    cseq = client.send({"type": "chat.post", "text": f"{i}"})
                    acked.append((client.client_id, cseq, await client.wait_acked(cseq)))
                except OpRejected:
                    pass  # in flight when the server died: never acked
                finally:
                    window.release()

            for i in range(100_000):
                await window.acquire()
                asyncio.get_running_loop().create_task(one(i))

        tasks = [asyncio.create_task(burst(c)) for c in clients]
        while len(acked) < 500:
            await asyncio.sleep(0.002)
        proc.send_signal(signal.SIGKILL)
        await proc.wait()
        await asyncio.sleep(0.2)
        for task in tasks:
            task.cancel()
        snapshot_of_acks = list(acked)
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
        for client in clients:
            await client.close()
    assert len(snapshot_of_acks) >= 500
    proc, url = await spawn_server(data)
    try:
        store = SqliteOpLog(data / "session.db")
        logged = {}
        for record in await store.read("s1", 0):
            op = msgpack.unpackb(record.data, raw=False)
            if op["client"] is not None:
                logged[(op["client"], op["cseq"])] = op["seq"]
        await store.close()
        missing = [a for a in snapshot_of_acks if logged.get(a[:2]) != a[2]]
        assert not missing, f"{len(missing)} acked ops lost, e.g. {missing[:3]}"
        viewer = SessionClient(url, signer.mint("s1", "viewer"))
        await viewer.connect()
        assert viewer.scene.chat_total >= len(snapshot_of_acks)
        state = await settled_state(viewer)
        assert state["hash"] == viewer.scene_hash()
        await viewer.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        await asyncio.wait_for(proc.wait(), 20)


@pytest.mark.asyncio
async def test_limits_are_announced(running, http):
    raw = await Raw.open(http, running, hello=False)
    await raw.send({"t": "hello", "v": 1, "token": mint(running, "viewer"), "client": "c"})
    welcome = await raw.recv_type("welcome")
    assert welcome["limits"] == Limits().to_wire()
    assert welcome["mode"] == "snapshot" and welcome["epoch"] >= 1


# -- the send queue's policies (no socket needed: nothing is written until the writer runs) --


def test_send_queue_coalesces_ephemera_and_resyncs_on_overflow():
    from session.connection import Connection
    from session.protocol import ConnState

    conn = Connection(None, Limits(send_queue_bytes=1000, eph_queue=3))  # type: ignore[arg-type]
    conn.state = ConnState.LIVE
    for i in range(10):
        conn.send_ephemeral(("p", "drag", "n1"), b"drag%d" % i)  # latest wins
    assert conn.statistics().queued_frames == 1
    for k in range(5):
        conn.send_ephemeral(("p", "pointer", f"k{k}"), b"ptr")
    stats = conn.statistics()
    assert stats.queued_frames == 3 and stats.eph_dropped == 3  # oldest dropped past 3
    conn.send_ops(b"o" * 400)
    conn.send_control(b"ack-1")
    conn.send_ops(b"o" * 400)
    conn.send_ops(b"o" * 400)  # would pass 1000 bytes: move to resync
    conn.send_ops(b"o" * 10)  # dropped: the snapshot will contain it
    conn.send_control(b"ack-2")
    conn.snapshot = lambda: b"SNAPSHOT"
    order = []
    while (frame := conn._next_frame()) is not None:
        order.append(frame)
    assert order == [b"SNAPSHOT", b"ack-1", b"ack-2"]  # acks follow the state they confirm
    assert conn.statistics().resyncs == 1
    assert conn.statistics().peak_queued_bytes <= 1000


def test_model_store_refuses_streams_over_its_element_limits(tmp_path, demo_lat):
    from session.models import ModelError, ModelStore

    store = ModelStore(tmp_path / "models", max_vertices=10)
    with pytest.raises(ModelError, match=r"vertex_count.*exceeds limit 10"):
        store.put_lat(demo_lat)
    assert not any((tmp_path / "models").rglob("*.lat"))
