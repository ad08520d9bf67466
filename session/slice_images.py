"""Slice images of stored volumes, rendered on demand and kept in a bounded cache.

A slice image is fully named by (volume sha256, anatomical axis, index, window, level): the
volume is content-addressed, so the image of a name never changes and HTTP can cache it as
immutable. :class:`SliceImages` renders a name once (window applied, 8-bit grey PNG,
:mod:`lattice_core.volume.png`) in a worker thread, at most ``slots`` at a time; requests for a
name being rendered wait for that render instead of starting their own (fifty clients asking
for the slice a presenter just moved cost one render), and the newest images are kept up to
``max_bytes`` in total, so the next client's request costs a dictionary lookup.
"""

from __future__ import annotations

import asyncio
import hashlib
from collections import OrderedDict
from dataclasses import dataclass

from lattice_core.volume.data import VolumeError
from session.optypes.volumes import AXES
from session.volumes import VolumeStore

#: Changes when the rendering or the encoding changes, so that cached copies are not reused.
IMAGE_VERSION = 1

Key = tuple[str, str, int, float, float]


@dataclass(frozen=True, slots=True)
class SliceImageStatistics:
    cached: int
    cached_bytes: int
    hits: int
    renders: int
    joined: int  # requests that waited for a render already under way


class SliceImages:
    """Renders and caches slice images of the volumes in ``store``.

    Args:
        store: the server's volume store.
        max_bytes: PNG bytes kept in memory at most (the oldest go first).
        slots: renders at once (each in a worker thread).
    """

    def __init__(self, store: VolumeStore, *, max_bytes: int, slots: int) -> None:
        self.store = store
        self.max_bytes = max_bytes
        self._slots = asyncio.Semaphore(slots)
        self._cache: OrderedDict[Key, bytes] = OrderedDict()
        self._cached_bytes = 0
        self._rendering: dict[Key, asyncio.Task[bytes]] = {}
        self._hits = self._renders = self._joined = 0

    @staticmethod
    def etag(key: Key) -> str:
        """The HTTP entity tag of a slice image (quoted)."""
        text = "/".join(map(repr, key)) + f"/v{IMAGE_VERSION}"
        return '"' + hashlib.sha256(text.encode()).hexdigest()[:40] + '"'

    async def png(self, sha256: str, axis: str, index: int, window: float, level: float) -> bytes:
        """The PNG of a slice of a stored volume.

        Args:
            sha256: a stored volume (the caller checks that it exists and may be read).
            axis: one of AXES; index: the slice index along it.
            window: width (> 0) and level: centre of the grey window, in volume units.

        Raises:
            VolumeError when the index is outside the volume along that axis.
        """
        key: Key = (sha256, axis, int(index), float(window), float(level))
        data = self._cache.get(key)
        if data is not None:
            self._cache.move_to_end(key)
            self._hits += 1
            return data
        task = self._rendering.get(key)
        if task is None:
            task = asyncio.get_running_loop().create_task(self._render_once(key))
            # Retrieved here too, so a failure nobody waits for any more is not logged.
            task.add_done_callback(lambda t: t.cancelled() or t.exception())
            self._rendering[key] = task
        else:
            self._joined += 1
        # Shielded: a client that goes away does not cancel the render the others wait for.
        return await asyncio.shield(task)

    async def _render_once(self, key: Key) -> bytes:
        try:
            async with self._slots:
                data = await asyncio.to_thread(self._render, key)
            self._renders += 1
            self._keep(key, data)
            return data
        finally:
            del self._rendering[key]

    def _render(self, key: Key) -> bytes:
        from lattice_core.volume.png import encode_grey_png
        from lattice_core.volume.slices import extract_slice

        sha256, axis, index, window, level = key
        volume = self.store.open(sha256)
        entry = self.store.entry(sha256)
        if volume is None or entry is None:
            raise VolumeError(f"volume {sha256} is not stored here")
        index_axis = entry.index_axes[AXES.index(axis)]
        count = entry.shape[index_axis]
        if not 0 <= index < count:
            raise VolumeError(f"index={index} is outside 0..{count - 1} ({axis} slices)")
        image = extract_slice(volume, axis=index_axis, index=index, window=(level, window))
        return encode_grey_png(image.pixels)

    def _keep(self, key: Key, data: bytes) -> None:
        if len(data) > self.max_bytes:
            return
        self._cache[key] = data
        self._cached_bytes += len(data)
        while self._cached_bytes > self.max_bytes:
            _, old = self._cache.popitem(last=False)
            self._cached_bytes -= len(old)

    def statistics(self) -> SliceImageStatistics:
        return SliceImageStatistics(
            cached=len(self._cache),
            cached_bytes=self._cached_bytes,
            hits=self._hits,
            renders=self._renders,
            joined=self._joined,
        )
