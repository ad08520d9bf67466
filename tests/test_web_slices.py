"""Slice planes in Chromium: two pages of one session (presenter and viewer) follow the
presenter's slice and window changes, pixel for pixel, and a plane shows the server's slice
image at its world position. Needs a built client (clients/web/dist)."""

from __future__ import annotations

import io

import aiohttp
import numpy as np
import pytest
import pytest_asyncio
from PIL import Image

from lattice_core.volume import head_phantom, write_nrrd
from lattice_testkit.web import WEB
from session.server import ServerConfig, start_server
from tests.test_web_app import until
from tests.web_support import canvas_pixels

pytestmark = [pytest.mark.browser, pytest.mark.asyncio(loop_scope="session")]

SHAPE = (48, 48, 40)
# Looking down at the axial plane from above (the up vector is +z, so not exactly along it).
EYE, TARGET = [0.0, -1.0, 420.0], [0.0, 0.0, 0.0]


async def _loaded(page, axis: str, index: int, window: float) -> None:
    """Until the page shows the image of the ``axis`` plane at ``index`` with ``window``."""
    await until(
        page,
        "(() => { const v = window.latticeApp.state().volumes[0]; const s = v && v.slices"
        f"['{axis}']; return s && s.index === {index} && s.window === {window} && s.loaded; }})()",
        20,
    )


@pytest_asyncio.fixture(scope="module", loop_scope="session")
async def pages(browser, tmp_path_factory):
    if not (WEB / "dist" / "index.html").exists():
        pytest.skip("clients/web/dist is not built: run `npm ci && npm run build` in clients/web")
    folder = tmp_path_factory.mktemp("web_slices")
    volume, _ = head_phantom(SHAPE, field_of_view=(240.0, 240.0, 200.0), seed=4)
    write_nrrd(folder / "head.nrrd", volume)
    running = await start_server(ServerConfig(folder / "data"))
    await running.server.create_session("s1")
    signer = running.server.signer
    host = signer.mint("s1", "host", name="Host")
    async with aiohttp.ClientSession() as http:
        url = f"{running.url}/api/volumes?format=nrrd&modality=CT&volume=ct&wait=1"
        data = (folder / "head.nrrd").read_bytes()
        async with http.post(url, data=data, headers={"Authorization": f"Bearer {host}"}) as r:
            assert r.status == 201, await r.text()
            sha = (await r.json())["sha256"]
    errors: list[str] = []
    opened = []
    for role in ("presenter", "viewer"):
        page = await browser.new_page(viewport={"width": 640, "height": 480})
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        await page.goto(running.server.link(signer.mint("s1", role, name=role)))
        await until(page, "window.latticeApp && window.latticeApp.state().volumes.length === 1", 20)
        opened.append(page)
    try:
        yield running, sha, opened[0], opened[1], errors
    finally:
        for page in opened:
            await page.close()
        await running.stop()


async def _png(running, sha: str, path: str) -> np.ndarray:
    token = running.server.signer.mint("s1", "viewer")
    async with (
        aiohttp.ClientSession() as http,
        http.get(f"{running.url}/api/volumes/{sha}/slices/{path}", params={"token": token}) as r,
    ):
        assert r.status == 200
        return np.asarray(Image.open(io.BytesIO(await r.read())))


async def test_both_pages_show_the_presenters_plane_pixel_for_pixel(pages):
    running, sha, presenter, viewer, errors = pages
    shots = []
    for index, window, level in ((20, 400, 40), (31, 2000, 500)):
        await presenter.evaluate(
            "(async () => { const a = window.latticeApp;"
            f" await a.showSlice('ct', 'axial', {index});"
            f" return a.setWindow('ct', {window}, {level}); }})()"
        )
        for page in (presenter, viewer):
            await _loaded(page, "axial", index, window)
            await page.evaluate(f"window.latticeApp.lookAt({EYE}, {TARGET})")
        await until(presenter, "window.latticeApp.sceneHash() !== null")
        hashes = [await p.evaluate("window.latticeApp.sceneHash()") for p in (presenter, viewer)]
        assert hashes[0] == hashes[1]
        a, b = await canvas_pixels(presenter), await canvas_pixels(viewer)
        diff = np.abs(a.astype(int) - b.astype(int))
        assert (diff > 2).mean() < 1e-3, f"{(diff > 2).mean():.2%} of the pixels differ"
        shots.append(a)
        # The canvas centre looks at the volume's centre: its grey is the image's there.
        image = await _png(running, sha, f"axial/{index}?window={window}&level={level}")
        h, w = image.shape
        centre = a[
            a.shape[0] // 2 - 2 : a.shape[0] // 2 + 3, a.shape[1] // 2 - 2 : a.shape[1] // 2 + 3
        ]
        want = image[h // 2 - 1 : h // 2 + 1, w // 2 - 1 : w // 2 + 1].astype(float)
        assert abs(centre.mean() - want.mean()) <= 6, (centre.mean(), want.mean())
    moved = np.abs(shots[0].astype(int) - shots[1].astype(int)).max(axis=2) > 16
    assert moved.mean() > 0.05, "moving the plane and its window changed nothing on screen"
    assert errors == []


async def test_a_hidden_plane_leaves_the_view_and_a_viewer_may_not_move_one(pages):
    _, _, presenter, viewer, errors = pages
    await presenter.evaluate("window.latticeApp.showSlice('ct', 'sagittal', 10)")
    await _loaded(viewer, "sagittal", 10, 2000)
    before = await viewer.evaluate("window.latticeApp.rendererInfo().textures")
    await presenter.evaluate("window.latticeApp.hideSlice('ct', 'sagittal')")
    await until(viewer, "!window.latticeApp.state().volumes[0].slices.sagittal.shown")
    await until(viewer, f"window.latticeApp.rendererInfo().textures < {before}")
    code = await viewer.evaluate(
        "window.latticeApp.showSlice('ct', 'coronal', 3).then(() => 'sent', (e) => e.code)"
    )
    assert code == "forbidden"
    assert errors == []
