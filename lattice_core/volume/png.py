"""8-bit grey PNG encoding of slice images, fast enough to run per request.

A slice image is smooth along its columns, so every row is stored with PNG's *Up* filter (the
byte minus the one above it, modulo 256) and deflated with zlib's run-length strategy: on a
512 x 512 MR slice this is as small as Pillow's PNG at its default level (adaptive filters,
zlib level 6), in a quarter of the time (bench/slices.py measures both). Any PNG decoder reads
the result (RFC 2083: colour type 0, bit depth 8, no interlace).
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_FILTER_UP = 2
#: zlib level of the run-length strategy; higher levels cost time and gain almost nothing with
#: Z_RLE (matches are runs of one byte, found at once).
_LEVEL = 6


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def encode_grey_png(pixels: np.ndarray) -> bytes:
    """The PNG bytes of an 8-bit grey image.

    Args:
        pixels: (H, W) uint8, row 0 at the top; H and W at least 1 and below 2**31.

    Returns:
        A complete PNG file (IHDR, one IDAT, IEND).
    """
    if pixels.dtype != np.uint8 or pixels.ndim != 2 or min(pixels.shape) < 1:
        raise ValueError(f"pixels must be a non-empty (H, W) uint8 array, got {pixels.dtype} "
                         f"{pixels.shape}")  # fmt: skip
    height, width = pixels.shape
    rows = np.empty((height, width + 1), dtype=np.uint8)
    rows[:, 0] = _FILTER_UP
    rows[0, 1:] = pixels[0]  # the row above the first is zero
    np.subtract(pixels[1:], pixels[:-1], out=rows[1:, 1:], dtype=np.uint8)
    packer = zlib.compressobj(_LEVEL, zlib.DEFLATED, 15, 9, zlib.Z_RLE)
    data = packer.compress(rows.tobytes()) + packer.flush()
    header = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return _SIGNATURE + _chunk(b"IHDR", header) + _chunk(b"IDAT", data) + _chunk(b"IEND", b"")
