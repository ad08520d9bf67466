"""The shown slice planes of a session's volumes, for Python clients and ``lattice view``.

:func:`shown_slices` lists the planes the scene shows and where each image lies in the world
(:func:`lattice_core.volume.slices.slice_placement`, the rule every client follows);
:class:`SliceFetcher` downloads their images (``GET /api/volumes/{sha}/slices/...``, 8-bit grey
PNG) once per name, as the web client does.
"""

from __future__ import annotations

import asyncio
import io
from dataclasses import dataclass

import numpy as np

from session.optypes.volumes import AXES, volumes
from session.scene import Scene


@dataclass(frozen=True)
class ShownSlice:
    """A slice plane the scene shows.

    volume, axis: which plane. url: its image's path on the server (names the image exactly).
    corners: (4, 3) world mm of the image's outer corners: top-left, top-right, bottom-right,
    bottom-left. pixels: (H, W) uint8 once fetched, else None.
    """

    volume: str
    axis: str
    url: str
    corners: np.ndarray
    pixels: np.ndarray | None = None


def shown_slices(scene: Scene) -> list[ShownSlice]:
    """The planes ``scene`` shows, in volume and axis order, without their pixels."""
    from lattice_core.volume.slices import image_corners, slice_placement

    out = []
    for volume_id, volume in sorted(volumes(scene).items()):
        affine = np.reshape(volume.affine, (4, 4))
        for axis in AXES:
            s = volume.slices[axis]
            if not s.shown:
                continue
            index_axis = volume.index_axis(axis)
            placement = slice_placement(affine, volume.shape, index_axis, s.index)
            u, v = (a for a in range(3) if a != index_axis)
            corners = image_corners(placement, volume.shape[u], volume.shape[v])
            url = (
                f"/api/volumes/{volume.data}/slices/{axis}/{s.index}"
                f"?window={s.window!r}&level={s.level!r}"
            )
            out.append(ShownSlice(volume_id, axis, url, corners))
    return out


def grey_pixels(png: bytes) -> np.ndarray:
    """(H, W) uint8 of an 8-bit grey PNG."""
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("L"))


class SliceFetcher:
    """Downloads slice images with a client's token, keeping the last ``keep`` of them."""

    def __init__(self, client, keep: int = 32) -> None:
        self.client = client
        self.keep = keep
        self._images: dict[str, np.ndarray] = {}

    async def fetch(self, scene: Scene) -> list[ShownSlice]:
        """The planes ``scene`` shows, with their pixels (downloaded when not held yet)."""
        out = []
        for shown in shown_slices(scene):
            pixels = self._images.get(shown.url)
            if pixels is None:
                data = await self.client.download(shown.url)
                pixels = await asyncio.to_thread(grey_pixels, data)
                self._images[shown.url] = pixels
                while len(self._images) > self.keep:
                    self._images.pop(next(iter(self._images)))
            out.append(ShownSlice(shown.volume, shown.axis, shown.url, shown.corners, pixels))
        return out
