"""Slice planes in the Python client and ``lattice view``: the shown planes, their images and
their corners are the server's, and the viewer's screenshot draws them."""

from __future__ import annotations

import os

import aiohttp
import numpy as np
import pytest
from PIL import Image

from clients.client import SessionClient
from clients.slices import SliceFetcher, shown_slices
from lattice_core.volume import head_phantom, read_volume, write_nrrd
from lattice_core.volume.slices import extract_slice
from tests.server_support import mint, serve

pytestmark = pytest.mark.asyncio


async def test_the_client_fetches_the_shown_planes_and_the_viewer_draws_them(tmp_path):
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    from clients.viewer import screenshot

    volume, _ = head_phantom((40, 40, 32), seed=3)
    write_nrrd(tmp_path / "head.nrrd", volume)
    expected = read_volume(tmp_path / "head.nrrd", modality="CT")
    running = await serve(tmp_path)
    token = mint(running, "host")
    host = SessionClient(running.url, token)
    try:
        async with aiohttp.ClientSession() as http:
            url = f"{running.url}/api/volumes?format=nrrd&modality=CT&volume=ct&wait=1"
            data = (tmp_path / "head.nrrd").read_bytes()
            async with http.post(url, data=data, headers={"Authorization": f"Bearer {token}"}) as r:
                assert r.status == 201
        link = running.server.link(mint(running, "viewer"))
        plain = np.asarray(
            Image.open(await screenshot(link, tmp_path / "none.png", size=(320, 240)))
        )
        await host.connect()
        assert shown_slices(host.scene) == []
        for axis, index in (("axial", 5), ("coronal", 30), ("sagittal", 12)):
            await host.submit({"type": "volume.slice", "volume": "ct", "axis": axis, "index": index,
                               "shown": True})  # fmt: skip
        await host.submit({"type": "volume.window", "volume": "ct", "window": 400, "level": 40})
        planes = await SliceFetcher(host).fetch(host.scene)
        assert [(p.volume, p.axis) for p in planes] == [
            ("ct", "axial"), ("ct", "coronal"), ("ct", "sagittal")
        ]  # fmt: skip
        for plane, (index_axis, index) in zip(planes, ((2, 5), (1, 30), (0, 12)), strict=True):
            want = extract_slice(expected, axis=index_axis, index=index, window=(40, 400))
            np.testing.assert_array_equal(plane.pixels, want.pixels)
            np.testing.assert_allclose(plane.corners, want.corners, atol=1e-9)
        shot = np.asarray(
            Image.open(await screenshot(link, tmp_path / "planes.png", size=(320, 240)))
        )
        changed = np.abs(shot[..., :3].astype(int) - plain[..., :3].astype(int)).max(axis=2) > 20
        assert changed.mean() > 0.05, "the planes did not show in the screenshot"
    finally:
        await host.close()
        await running.stop()
