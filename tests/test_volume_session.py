"""Volumes in a live session: upload and parse in a job, the scene's slices, slice images over
HTTP (pixels, ETag, cache, who may read them), bad volumes refused with the reader's message,
durability, and reconstruction into the session with progress."""

from __future__ import annotations

import asyncio
import io
import json
import time

import aiohttp
import msgpack
import numpy as np
import pytest
import pytest_asyncio
from PIL import Image

from clients.client import SessionClient
from lattice_core.volume import head_phantom, read_volume, write_nrrd
from lattice_core.volume.slices import extract_slice
from session.ops import OpRejected
from session.optypes.volumes import volumes
from session.scene import EMPTY_SCENE, apply, scene_hash
from session.store import SqliteOpLog
from tests.server_support import AckProbe, mint, serve, spawn_server
from tests.test_volume_limits import nifti_claiming_2048_cubed, nrrd_gzip_bomb

pytestmark = pytest.mark.asyncio


@pytest.fixture(scope="module")
def phantom(tmp_path_factory):
    """A 40^3 CT phantom written as NRRD (gzip) and the volume the reader makes of it."""
    folder = tmp_path_factory.mktemp("phantom")
    volume, _ = head_phantom((40, 36, 44), seed=2)
    path = folder / "head.nrrd"
    write_nrrd(path, volume)
    return path.read_bytes(), read_volume(path, modality="CT")


@pytest_asyncio.fixture
async def running(tmp_path):
    server = await serve(tmp_path)
    await server.server.create_session("s2")
    yield server
    await server.stop()


def _auth(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


async def upload(http, running, data: bytes, token: str, query: str) -> tuple[int, dict]:
    url = f"{running.url}/api/volumes?{query}"
    async with http.post(url, data=data, headers=_auth(token)) as resp:
        return resp.status, await resp.json()


async def slice_png(http, running, sha: str, token: str, path: str, headers=None):
    async with http.get(
        f"{running.url}/api/volumes/{sha}/slices/{path}",
        headers={**_auth(token), **(headers or {})},
    ) as resp:
        return resp.status, resp.headers, await resp.read()


async def test_an_uploaded_volume_is_parsed_shown_and_sliced(running, phantom):
    data, volume = phantom
    host, viewer_token = mint(running, "host"), mint(running, "viewer")
    viewer = SessionClient(running.url, viewer_token)
    await viewer.connect()
    try:
        async with aiohttp.ClientSession() as http:
            status, body = await upload(
                http, running, data, host, "format=nrrd&modality=CT&volume=ct&name=Head&wait=1"
            )
            assert status == 201, body
            sha = body["sha256"]
            assert body["shape"] == [40, 36, 44] and body["modality"] == "CT"
            assert body["added"] == "ct" and body["index_axes"] == [2, 1, 0]
            assert "samples" not in json.dumps(body) and len(json.dumps(body)) < 2000
            await viewer.wait_seq(body["seq"])
            shown = volumes(viewer.scene)["ct"]
            assert (shown.data, shown.name, shown.shape) == (sha, "Head", (40, 36, 44))

            # Each axis, windowed: the PNG holds what extract_slice makes of the file.
            for axis, index_axis, index in (
                ("axial", 2, 30),
                ("coronal", 1, 5),
                ("sagittal", 0, 20),
            ):
                status, headers, png = await slice_png(
                    http, running, sha, viewer_token, f"{axis}/{index}?window=400&level=40"
                )
                assert status == 200 and headers["Content-Type"] == "image/png"
                pixels = np.asarray(Image.open(io.BytesIO(png)))
                want = extract_slice(volume, axis=index_axis, index=index, window=(40, 400))
                np.testing.assert_array_equal(pixels, want.pixels)
            # Immutable: the same name gives the same ETag, and 304 to a client that has it.
            status, headers, _ = await slice_png(
                http, running, sha, viewer_token, "axial/30?window=400&level=40"
            )
            etag = headers["ETag"]
            assert "immutable" in headers["Cache-Control"]
            hits = running.server.slices.statistics().hits
            status, _, body304 = await slice_png(
                http, running, sha, viewer_token, "axial/30?window=400&level=40",
                {"If-None-Match": etag},
            )  # fmt: skip
            assert status == 304 and body304 == b""
            status, headers, _ = await slice_png(
                http, running, sha, viewer_token, "axial/30?window=401&level=40"
            )
            assert headers["ETag"] != etag
            assert running.server.slices.statistics().hits == hits  # 304 without rendering
    finally:
        await viewer.close()


async def test_fifty_requests_for_a_new_slice_cost_one_render(running, phantom):
    host = mint(running, "host")
    async with aiohttp.ClientSession() as http:
        _, body = await upload(http, running, phantom[0], host, "format=nrrd&wait=1")
        before = running.server.slices.statistics()
        answers = await asyncio.gather(
            *(slice_png(http, running, body["sha256"], host, "coronal/7?window=900&level=100")
              for _ in range(50))
        )  # fmt: skip
    assert {a[0] for a in answers} == {200} and len({a[2] for a in answers}) == 1
    after = running.server.slices.statistics()
    assert after.renders - before.renders == 1
    assert (after.joined - before.joined) + (after.hits - before.hits) == 49


BAD_SLICE_REQUESTS = [
    ("axial/44?window=10&level=0", "out_of_range"),
    ("axial/-1?window=10&level=0", "out_of_range"),
    ("axial/x?window=10&level=0", "wrong_type"),
    ("frontal/3?window=10&level=0", "bad_value"),
    ("axial/3?level=0", "missing_field"),
    ("axial/3?window=0&level=0", "out_of_range"),
    ("axial/3?window=nan&level=0", "not_finite"),
    ("axial/3?window=1&level=abc", "wrong_type"),
]


async def test_bad_slice_requests_are_refused(running, phantom):
    host = mint(running, "host")
    async with aiohttp.ClientSession() as http:
        _, body = await upload(http, running, phantom[0], host, "format=nrrd&wait=1")
        for path, code in BAD_SLICE_REQUESTS:
            status, _, answer = await slice_png(http, running, body["sha256"], host, path)
            assert (status, json.loads(answer)["error"]) == (400, code), path


async def test_only_the_sessions_participants_may_read_a_volume(running, phantom):
    host = mint(running, "host")
    async with aiohttp.ClientSession() as http:
        _, body = await upload(http, running, phantom[0], host, "format=nrrd&wait=1&volume=ct")
        sha = body["sha256"]
        ok = "axial/3?window=10&level=0"
        # A participant of another session, a stranger's guess, no token: as if not stored.
        assert (await slice_png(http, running, sha, mint(running, "host", "s2"), ok))[0] == 404
        async with http.get(
            f"{running.url}/api/volumes/{sha}", headers=_auth(mint(running, "viewer", "s2"))
        ) as r:
            assert r.status == 404
        assert (await slice_png(http, running, "00" * 32, host, ok))[0] == 404
        async with http.get(f"{running.url}/api/volumes/{sha}/slices/{ok}") as r:
            assert r.status == 401
        # A viewer who was kicked: 403 at once.
        token = mint(running, "viewer", participant="p-kicked")
        viewer = SessionClient(running.url, token)
        await viewer.connect()
        assert (await slice_png(http, running, sha, token, ok))[0] == 200
        boss = SessionClient(running.url, host)
        await boss.connect()
        await boss.submit({"type": "participant.kick", "participant": "p-kicked"})
        await boss.close()
        await viewer.close()
        assert (await slice_png(http, running, sha, token, ok))[0] == 403
        # Viewers and editors may not upload.
        for role in ("viewer", "editor"):
            status, answer = await upload(
                http, running, phantom[0], mint(running, role), "format=nrrd"
            )
            assert (status, answer["error"]) == (403, "forbidden")


@pytest.mark.parametrize(
    ("make", "query", "message"),
    [
        (lambda tmp: b"this is no NRRD\n", "format=nrrd", "not a NRRD file"),
        (lambda tmp: nifti_claiming_2048_cubed(tmp)[0].read_bytes(), "format=nii",
         "the limit is"),
        (lambda tmp: nrrd_gzip_bomb(tmp)[0].read_bytes(), "format=nrrd",
         "the uploaded volume: gzip data expand to more than"),
        (lambda tmp: b"PK\x05\x06" + bytes(18), "format=zip", "no DICOM image"),
        (lambda tmp: bytes(100), "format=mha", "MetaImage"),
    ],
    ids=["garbage", "nifti-2048-cubed", "nrrd-gzip-bomb", "empty-zip", "zeros-mha"],
)  # fmt: skip
async def test_bad_volumes_are_refused_with_the_readers_message(
    tmp_path, running, make, query, message
):
    data = make(tmp_path)
    async with aiohttp.ClientSession() as http:
        status, body = await upload(http, running, data, mint(running, "host"), query + "&wait=1")
        assert (status, body["error"]) == (400, "bad_volume"), body
        assert message in body["message"], body["message"]
        async with http.get(f"{running.url}/api/health") as r:
            assert r.status == 200
    assert list(running.server.uploads_dir.iterdir()) == []  # the upload was removed
    assert [p for p in running.server.volumes.root.rglob("*") if p.is_file()] == []


async def test_a_volume_over_the_configured_limit_is_refused(tmp_path, phantom):
    running = await serve(tmp_path, max_volume_bytes=100_000)  # the phantom has 253,440 bytes
    try:
        async with aiohttp.ClientSession() as http:
            status, body = await upload(
                http, running, phantom[0], mint(running, "host"), "format=nrrd&wait=1"
            )
        assert (status, body["error"]) == (400, "bad_volume")
        assert "the limit is 100.0 kB (100000 bytes)" in body["message"], body["message"]
        async with aiohttp.ClientSession() as http:
            status, body = await upload(http, running, b"x", mint(running, "host"), "format=png")
        assert (status, body["error"]) == (400, "bad_value") and "format='png'" in body["message"]
    finally:
        await running.stop()


async def test_bombs_cost_the_server_no_memory_and_a_healthy_client_keeps_its_latency(tmp_path):
    from session.auth import signer_for
    from tests.memory import MB, peak_rss, reset_peak_rss

    data = tmp_path / "data"
    bombs = [nifti_claiming_2048_cubed(tmp_path)[0], nrrd_gzip_bomb(tmp_path)[0]]
    proc, url = await spawn_server(data)
    try:
        from session.cli import ensure_session

        await ensure_session(data, "s1")
        signer = signer_for(data)
        host = signer.mint("s1", "host")
        async with (
            AckProbe(url, signer.mint("s1", "presenter")) as probe,
            aiohttp.ClientSession() as http,
        ):
            await asyncio.sleep(0.5)
            calm = probe.median()
            reset_peak_rss(proc.pid)
            before = peak_rss(proc.pid)
            probe.reset()
            for bomb in bombs:
                fmt = "nii" if bomb.suffix == ".nii" else "nrrd"
                async with http.post(
                    f"{url}/api/volumes?format={fmt}&wait=1",
                    data=bomb.read_bytes(),
                    headers=_auth(host),
                ) as r:
                    assert r.status == 400, await r.text()
            grown = peak_rss(proc.pid) - before
            assert grown < 20 * MB, f"the server grew by {grown / MB:.1f} MB"
            assert probe.median() < max(0.05, 5 * calm), (probe.median(), calm)
    finally:
        proc.terminate()
        await proc.wait()


async def test_volume_ops_are_durable_and_replay_from_the_log(tmp_path, phantom):
    running = await serve(tmp_path)
    host = mint(running, "host")
    async with aiohttp.ClientSession() as http:
        _, body = await upload(http, running, phantom[0], host, "format=nrrd&wait=1&volume=ct")
    client = SessionClient(running.url, host)
    await client.connect()
    await client.submit(
        {"type": "volume.slice", "volume": "ct", "axis": "axial", "index": 40, "shown": True}
    )
    await client.submit({"type": "volume.window", "volume": "ct", "window": 2000, "level": 500})
    with pytest.raises(OpRejected, match=r"index=44 is outside 0\.\.43"):
        await client.submit({"type": "volume.slice", "volume": "ct", "axis": "axial", "index": 44})
    await client.close()
    await running.stop()  # commits everything queued, the last leave included
    live = running.server.rooms["s1"].committed_scene
    store = SqliteOpLog(tmp_path / "data" / "session.db")
    try:
        records = [msgpack.unpackb(r.data, raw=False) for r in await store.read("s1", 0)]
    finally:
        await store.close()
    scene = EMPTY_SCENE
    for record in records:
        scene = apply(scene, record)
    assert scene_hash(scene) == scene_hash(live)
    assert volumes(scene)["ct"].slices["axial"].index == 40
    # A restarted server still has the volume and serves its slices.
    again = await serve_again(tmp_path)
    try:
        async with aiohttp.ClientSession() as http:
            status, _, png = await slice_png(
                http, again, body["sha256"], mint(again, "viewer"), "axial/40?window=2000&level=500"
            )
        assert status == 200 and png.startswith(b"\x89PNG")
    finally:
        await again.stop()


async def serve_again(tmp_path):
    from session.server import ServerConfig, start_server

    return await start_server(ServerConfig(tmp_path / "data"))


@pytest.mark.slow
async def test_a_reconstruction_shows_progress_and_adds_the_model_for_everyone(running, phantom):
    host = mint(running, "host")
    viewer = SessionClient(running.url, mint(running, "viewer"))
    await viewer.connect()
    try:
        async with aiohttp.ClientSession() as http:
            _, body = await upload(
                http, running, phantom[0], host, "format=nrrd&modality=CT&wait=1&volume=ct"
            )
            url = f"{running.url}/api/volumes/{body['sha256']}/reconstruct"
            request = {
                "node": "bone",
                "name": "Bone",
                "preset": "bone",
                "color": [0.9, 0.9, 0.8],
                "tolerance": 0.003,
            }
            async with http.post(url, json=request, headers=_auth(mint(running, "viewer"))) as r:
                assert r.status == 403
            async with http.post(
                url, json={**request, "preset": "teeth"}, headers=_auth(host)
            ) as r:
                assert (r.status, (await r.json())["error"]) == (400, "bad_value")
            async with http.post(url, json=request, headers=_auth(host)) as r:
                assert r.status == 202
                job = await r.json()
            seen = []
            deadline = time.monotonic() + 240
            while job["state"] not in ("done", "failed") and time.monotonic() < deadline:
                await asyncio.sleep(0.2)
                async with http.get(running.url + job["status"], headers=_auth(host)) as r:
                    job = {**job, **(await r.json())}
                seen.append((job["stage"], job["progress"]))
            assert job["state"] == "done", job
            assert len({stage for stage, _ in seen}) >= 3, seen  # the host saw it progress
            assert job["model"]["node"] == "bone"
            await viewer.wait_seq(job["model"]["seq"])
            assert viewer.scene.nodes["bone"].model == job["model"]["sha256"]
            async with http.post(url, json=request, headers=_auth(host)) as r:
                assert (r.status, (await r.json())["error"]) == (400, "exists")
    finally:
        await viewer.close()


async def test_a_reconstruction_the_volume_cannot_give_fails_with_the_reason(running, phantom):
    host = mint(running, "host")
    async with aiohttp.ClientSession() as http:
        _, body = await upload(http, running, phantom[0], host, "format=nrrd&wait=1")  # no modality
        url = f"{running.url}/api/volumes/{body['sha256']}/reconstruct?wait=1"
        async with http.post(
            url, json={"node": "bone", "preset": "bone"}, headers=_auth(host)
        ) as r:
            answer = await r.json()
    assert (r.status, answer["error"]) == (400, "bad_model")
    assert "needs the modality" in answer["message"], answer


async def test_lattice_volume_attaches_a_dicom_folder_and_refuses_a_bad_file(
    tmp_path, running, capsys
):
    from lattice_cli import main
    from tests.test_volume_readers import write_series

    samples = np.random.default_rng(1).normal(0, 200, (12, 10, 6)).astype(np.float32)
    write_series(tmp_path / "series", samples)
    link = running.server.link(mint(running, "presenter"))
    code = await asyncio.to_thread(
        main, ["volume", link, str(tmp_path / "series"), "--volume", "mr", "--name", "Series"]
    )
    assert code == 0, capsys.readouterr().err
    assert "volume 'mr' (12 x 10 x 6 samples, CT) is in the session" in capsys.readouterr().out
    shown = volumes(running.server.rooms["s1"].committed_scene)["mr"]
    assert (shown.shape, shown.name, shown.modality) == ((12, 10, 6), "Series", "CT")
    # A detached NRRD header travels as one NRRD, read here.
    volume, _ = head_phantom((10, 12, 14), seed=1)
    write_nrrd(tmp_path / "head.nhdr", volume)
    args = ["volume", link, str(tmp_path / "head.nhdr"), "--volume", "head"]
    assert await asyncio.to_thread(main, args) == 0
    (tmp_path / "bad.nrrd").write_bytes(b"NRRD0004\ndimension: 3\n\n")
    args = ["volume", link, str(tmp_path / "bad.nrrd"), "--volume", "bad"]
    assert await asyncio.to_thread(main, args) == 2
    assert "lattice: error: the uploaded volume: required field" in capsys.readouterr().err
    viewer = running.server.link(mint(running, "viewer"))
    assert await asyncio.to_thread(main, ["volume", viewer, str(tmp_path / "head.nhdr")]) == 2
    assert "role viewer may not upload" in capsys.readouterr().err
