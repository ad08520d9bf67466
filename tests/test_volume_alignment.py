"""Slice planes line up with the models reconstructed from the same volume.

The server's slice image is windowed so that grey 128 is the iso level of the surface, and
its segmentation boundary (midpoints between neighbouring pixels on either side of the level)
is compared with where the reconstructed Lattice surface crosses the plane, placed by the same
rule every client uses (``slice_placement``): every crossing must lie within one voxel of the
boundary (at most one pixel away along each image axis; crossings on the image's outermost
pixels are left out: there the surface is the cap that closes a structure cut by the volume's
border, which the image cannot show). Crossings moved two pixels along the rows, or (on the
real head, which is not symmetric from crown to chin) placed with the rows the wrong way up,
must not, so the check can fail.

Two cases: a model reconstructed by the server's job from the head phantom (no data needed),
and the CT scene's shipped assets (``ct_skin.lat``, ``ct_bone.lat``) against the shipped volume
(``headsq.nrrd``).
"""

from __future__ import annotations

import io
from pathlib import Path

import aiohttp
import numpy as np
import pytest
from PIL import Image
from scipy.spatial import cKDTree

from lattice_core import round_mesh
from lattice_core.codec import decode
from lattice_core.volume import head_phantom, write_nrrd
from lattice_core.volume.phantom import SKIN_LEVEL
from lattice_core.volume.slices import slice_placement
from tests.server_support import mint, serve

pytestmark = pytest.mark.asyncio

ASSETS = Path(__file__).resolve().parents[1] / "scenes" / "assets"
AXES = ("axial", "coronal", "sagittal")


def crossings(vertices: np.ndarray, faces: np.ndarray, placement: np.ndarray) -> np.ndarray:
    """(N, 2) pixel coordinates (column, row) of where the triangles cross the image's plane:
    the ends and midpoints of each triangle's segment in the plane."""
    normal, origin = placement[:3, 2], placement[:3, 3]
    side = (vertices - origin) @ normal
    s = side[faces]
    cut = (s.min(axis=1) < 0) & (s.max(axis=1) > 0)
    points = []
    for a, b in ((0, 1), (1, 2), (2, 0)):
        sa, sb = s[cut, a], s[cut, b]
        crosses = (sa < 0) != (sb < 0)
        t = sa[crosses] / (sa[crosses] - sb[crosses])
        pa, pb = vertices[faces[cut, a][crosses]], vertices[faces[cut, b][crosses]]
        points.append(pa + t[:, None] * (pb - pa))
    world = np.concatenate(points)
    # (column, row) from world: least squares on the plane's two pixel steps.
    steps = placement[:3, :2]
    pixels, *_ = np.linalg.lstsq(steps, (world - origin).T, rcond=None)
    return pixels.T


def boundary(mask: np.ndarray) -> np.ndarray:
    """(M, 2) (column, row) midpoints between 4-neighbouring pixels on either side of the
    level: the segmentation's boundary in the slice image."""
    rows, cols = np.nonzero(mask[:, 1:] != mask[:, :-1])
    across = np.stack([cols + 0.5, rows], axis=1)
    rows, cols = np.nonzero(mask[1:, :] != mask[:-1, :])
    down = np.stack([cols, rows + 0.5], axis=1)
    return np.concatenate([across, down]).astype(float)


async def _mask(http, running, sha: str, axis: str, index: int, level: float) -> np.ndarray:
    token = mint(running, "viewer")
    # A window 2 wide around the level: grey >= 128 exactly where the sample is >= the level.
    url = f"{running.url}/api/volumes/{sha}/slices/{axis}/{index}"
    async with http.get(url, params={"window": 2, "level": level, "token": token}) as r:
        assert r.status == 200, await r.text()
        return np.asarray(Image.open(io.BytesIO(await r.read()))) >= 128


async def _worst(
    http,
    running,
    info: dict,
    surface,
    axis: str,
    index: int,
    level: float,
    wrong: str = "",
    share: float = 1.0,
):
    """The distance (pixels) from the crossings to the boundary that ``share`` of them are
    within (1.0: the largest), and the crossing count; ``wrong``: "shift" moves the crossings
    two pixels along the rows, "flip" turns the rows upside down (what the check must catch)."""
    index_axis = info["index_axes"][AXES.index(axis)]
    affine = np.reshape(info["affine"], (4, 4))
    placement = slice_placement(affine, info["shape"], index_axis, index)
    mask = await _mask(http, running, info["sha256"], axis, index, level)
    points = crossings(surface.vertices, surface.faces, placement)
    if wrong == "shift":
        points[:, 0] += 2.0
    elif wrong == "flip":
        points[:, 1] = mask.shape[0] - 1 - points[:, 1]
    # The caps that close a surface cut by the border lie on the outermost pixels.
    h, w = mask.shape
    inside = (points[:, 0] >= 1) & (points[:, 0] <= w - 2) & (points[:, 1] >= 1)
    points = points[inside & (points[:, 1] <= h - 2)]
    edge = boundary(mask)
    assert len(edge), f"{axis} {index}: no boundary at level {level}"
    distance, _ = cKDTree(edge).query(points, p=np.inf)  # pixels along each axis
    return float(np.quantile(distance, share)), len(points)


async def _check(
    running,
    info: dict,
    lat: bytes,
    level: float,
    wrongs=("shift",),
    share: float = 1.0,
    worst_allowed: float = 1.0,
):
    surface = round_mesh(decode(lat)).tessellate(4)
    async with aiohttp.ClientSession() as http:
        for axis in AXES:
            count = info["shape"][info["index_axes"][AXES.index(axis)]]
            for fraction in (0.3, 0.5, 0.7):
                index = round(fraction * (count - 1))
                worst, n = await _worst(
                    http, running, info, surface, axis, index, level, share=share
                )
                assert n > 50, f"{axis} {index}: only {n} crossings"
                assert worst <= 1.0, f"{axis} {index}: crossings {worst:.2f} voxels off"
                if share < 1.0:
                    worst, _ = await _worst(http, running, info, surface, axis, index, level)
                    assert worst <= worst_allowed, f"{axis} {index}: {worst:.2f} voxels off"
            for wrong in wrongs if axis != "axial" else ("shift",):
                worst, _ = await _worst(
                    http, running, info, surface, axis, index, level, wrong, share
                )
                assert worst > 1.0, f"{axis}: crossings with a {wrong} still within a voxel"


async def _upload(running, path: Path, query: str) -> dict:
    token = mint(running, "host")
    async with (
        aiohttp.ClientSession() as http,
        http.post(
            f"{running.url}/api/volumes?{query}&wait=1",
            data=path.read_bytes(),
            headers={"Authorization": f"Bearer {token}"},
        ) as r,
    ):
        assert r.status == 201, await r.text()
        return await r.json()


@pytest.mark.slow
async def test_a_reconstructed_phantom_surface_meets_its_slices_within_a_voxel(tmp_path):
    volume, _ = head_phantom((56, 56, 56), field_of_view=(240.0, 240.0, 240.0), seed=5)
    write_nrrd(tmp_path / "head.nrrd", volume)
    running = await serve(tmp_path)
    try:
        info = await _upload(running, tmp_path / "head.nrrd", "format=nrrd&modality=CT")
        token = mint(running, "host")
        async with aiohttp.ClientSession() as http:
            url = f"{running.url}/api/volumes/{info['sha256']}/reconstruct?wait=1"
            request = {"node": "skin", "threshold": SKIN_LEVEL}
            headers = {"Authorization": f"Bearer {token}"}
            async with http.post(url, json=request, headers=headers) as r:
                assert r.status == 201, await r.text()
                model = await r.json()
            async with http.get(f"{running.url}{model['url']}", headers=headers) as r:
                lat = await r.read()
        await _check(running, info, lat, SKIN_LEVEL)
    finally:
        await running.stop()


@pytest.mark.parametrize(
    ("asset", "level", "share"), [("ct_skin.lat", 500.0, 1.0), ("ct_bone.lat", 1150.0, 0.99)]
)
async def test_the_ct_scenes_models_meet_the_scenes_slices_within_a_voxel(
    tmp_path, asset, level, share
):
    """Every crossing of the skin within a voxel; of the bone's, 99 % within a voxel and all
    within a voxel and a half: its conversion (0.1 % RMS, which bounds the mean distance, not
    the largest) leaves a few crossings on the thin plates near the jaw joints 1.4 voxels off."""
    lat = (ASSETS / asset).read_bytes()
    # The scan's reconstruction (scenes/build_assets.py; `make assets-check` rebuilds it from
    # ../shared/data): a closed lattice of a few KB in the scan's world coordinates (mm).
    mesh = decode(lat)
    assert not mesh.topology.edge_boundary.any() and len(lat) < 20_000
    assert np.linalg.norm(np.ptp(mesh.vertices, axis=0)) > 200
    running = await serve(tmp_path)
    try:
        info = await _upload(running, ASSETS / "headsq.nrrd", "format=nrrd")
        # A head is not symmetric from crown to chin: rows upside down must be caught.
        await _check(running, info, lat, level, ("shift", "flip"), share, worst_allowed=1.5)
    finally:
        await running.stop()
