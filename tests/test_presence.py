"""Who joins as whom, and what a joining page learns at once: reusable links make a participant
per page, a nameless link takes the hello's name, and the presenter's newest camera, follow and
following frames reach a late joiner before anyone moves (docs/protocol.md sections 5, 11)."""

from __future__ import annotations

import asyncio
import contextlib

import aiohttp
import pytest

from session.protocol import encode_frame
from tests.server_support import Raw, mint, serve

pytestmark = pytest.mark.asyncio

CAMERA = {"kind": "camera", "eye": [1.0, -250.0, 9.0], "target": [0.0, 0.0, 0.0],
          "up": [0.0, 0.0, 1.0], "fov": 40.0}  # fmt: skip


async def hello(http, running, token, client, **extra) -> tuple[Raw, dict]:
    raw = Raw(await http.ws_connect(running.ws_url, max_msg_size=0))
    await raw.send({"t": "hello", "v": 1, "token": token, "client": client, **extra})
    return raw, await raw.recv_type("welcome")


async def test_a_reusable_link_makes_one_participant_per_page(tmp_path):
    running = await serve(tmp_path)
    try:
        link = mint(running, "viewer", participant="aud", reusable=True)
        async with aiohttp.ClientSession() as http:
            a, wa = await hello(http, running, link, "c-a", guest="k" * 20, name=" Dr. A ")
            b, wb = await hello(http, running, link, "c-b", guest="q" * 20, name="Dr. B")
            # The same guest key is the same person (a second tab, a reconnect).
            a2, wa2 = await hello(http, running, link, "c-a2", guest="k" * 20, name="Dr. A")
            # Without a key, the client id names the page; without a name, the role does.
            c, wc = await hello(http, running, link, "c-c")
            ids = [w["participant"] for w in (wa, wb, wa2, wc)]
            assert ids[0] == ids[2] and len(set(ids)) == 3
            assert all(p.startswith("aud.") and len(p) == 16 for p in ids)
            room = await running.server.room("s1")
            await room.wait_committed(room.head)
            people = room.scene.participants
            assert people[ids[0]].name == "Dr. A" and people[ids[1]].name == "Dr. B"
            assert people[ids[3]].name == f"viewer-{ids[3][-4:]}"
            assert {people[p].role for p in ids} == {"viewer"}
            # A link for one person is one participant, whatever page opens it.
            single = mint(running, "viewer", participant="solo", name="Solo")
            d, wd = await hello(http, running, single, "c-d", guest="z" * 20, name="ignored")
            e, we = await hello(http, running, single, "c-e")
            assert wd["participant"] == we["participant"] == "solo"
            await room.wait_committed(room.head)
            assert room.scene.participants["solo"].name == "Solo"
            for raw in (a, b, a2, c, d, e):
                await raw.ws.close()
    finally:
        await running.stop()


@pytest.mark.parametrize(
    ("extra", "code"),
    [
        ({"name": 5}, "wrong_type"),
        ({"name": "x" * 201}, "too_long"),
        ({"guest": "@k"}, "bad_value"),
    ],
    ids=["name-type", "name-long", "guest-reserved"],
)
async def test_bad_hello_identity_is_refused_with_4002(tmp_path, extra, code):
    running = await serve(tmp_path)
    try:
        async with aiohttp.ClientSession() as http:
            raw = Raw(await http.ws_connect(running.ws_url, max_msg_size=0))
            token = mint(running, "viewer", reusable=True)
            await raw.send({"t": "hello", "v": 1, "token": token, "client": "c1", **extra})
            close, frames = await raw.closed()
            assert close == 4002
            assert frames[-1]["code"] == code and frames[-1]["frame"] == "hello"
    finally:
        await running.stop()


async def test_a_late_joiner_gets_the_presenters_camera_at_once(tmp_path):
    running = await serve(tmp_path)
    try:
        async with aiohttp.ClientSession() as http:
            presenter = await Raw.open(http, running, mint(running, "presenter"), "c-p")
            await presenter.send({"t": "eph", "kind": "follow", "on": True})
            await presenter.send({"t": "eph", **CAMERA, "eye": [5.0, 5.0, 5.0]})
            await presenter.send({"t": "eph", **CAMERA})  # the newest one counts
            watcher = await Raw.open(http, running, mint(running, "viewer"), "c-w")
            await watcher.send({"t": "eph", "kind": "following", "on": True})
            await asyncio.sleep(0.2)  # the room has taken every frame
            late = Raw(await http.ws_connect(running.ws_url, max_msg_size=0))
            token = mint(running, "viewer")
            await late.send({"t": "hello", "v": 1, "token": token, "client": "c-l"})
            order = []
            got = {}
            while len(got) < 3:
                frame = await late.recv(2.0)
                assert frame is not None
                order.append(frame["t"])
                if frame["t"] == "eph":
                    got[(frame["by"], frame["kind"])] = frame
            # After the welcome and the snapshot, before anything else happened.
            assert order[:2] == ["welcome", "snapshot"]
            pid = (await running.server.room("s1")).scene.participants
            camera = next(f for (by, k), f in got.items() if k == "camera")
            assert camera["eye"] == CAMERA["eye"] and pid[camera["by"]].role == "presenter"
            assert {k for _, k in got} == {"camera", "follow", "following"}
            # Who left takes their frames along: a page joining now gets none of the presenter's.
            await presenter.ws.close()
            await asyncio.sleep(0.2)
            again, _ = await hello(http, running, mint(running, "viewer"), "c-l2")
            await again.recv_type("snapshot")
            kinds = []
            with contextlib.suppress(asyncio.TimeoutError):
                while True:
                    frame = await again.recv(0.4)
                    if frame is not None and frame["t"] == "eph":
                        kinds.append(frame["kind"])
            assert kinds == ["following"]
            for raw in (watcher, late, again):
                await raw.ws.close()
    finally:
        await running.stop()


async def test_rest_mints_reusable_links_for_hosts(tmp_path):
    running = await serve(tmp_path)
    try:
        host = mint(running, "host", name="Host")
        url = f"{running.url}/api/sessions/s1/tokens"
        auth = {"Authorization": f"Bearer {host}"}
        async with aiohttp.ClientSession() as http, http.ws_connect(running.ws_url) as ws:
            # The host joins first: minting needs the host role in the scene.
            await ws.send_bytes(encode_frame({"t": "hello", "v": 1, "token": host, "client": "h"}))
            await ws.receive()
            body = {"role": "viewer", "reusable": True}
            async with http.post(url, json=body, headers=auth) as r:
                assert r.status == 201
                token = (await r.json())["token"]
            async with http.post(url, json={"reusable": "yes"}, headers=auth) as r:
                assert r.status == 400 and "reusable" in (await r.json())["message"]
        claims = running.server.signer.verify(token)
        assert claims.reusable and claims.name == "" and claims.role == "viewer"
        assert not running.server.signer.verify(host).reusable
    finally:
        await running.stop()
