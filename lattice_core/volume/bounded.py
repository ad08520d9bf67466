"""Reading untrusted volume files within a byte budget.

Every reader checks what a header claims (dimensions x bytes per sample, slice counts, file
lists) against ``max_bytes`` with :func:`check_claim` *before* it allocates or decompresses
anything, reads samples straight into one preallocated array (:func:`read_into`,
:func:`inflate_into`, which stop at the size the header gave), and opens detached data files only
inside the header's folder (:func:`data_file`). A file that breaks a rule raises VolumeError
naming the file, the claim and the limit.
"""

from __future__ import annotations

import bz2
import io
import math
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import numpy as np

from lattice_core.volume.data import VolumeError

#: Default largest voxel array (bytes) a reader allocates: 2 GiB, e.g. 1024 x 1024 x 512 float32.
MAX_VOLUME_BYTES = 2 << 30

_CHUNK = 1 << 20  # bytes read or inflated per step


def format_bytes(n: int) -> str:
    """``n`` bytes for a message, e.g. ``17.2 GB (17179869184 bytes)`` (decimal units)."""
    for unit, size in (("TB", 10**12), ("GB", 10**9), ("MB", 10**6), ("kB", 10**3)):
        if n >= size:
            return f"{n / size:.1f} {unit} ({n} bytes)"
    return f"{n} bytes"


def check_max_bytes(max_bytes: int) -> int:
    """``max_bytes`` as an int >= 1; VolumeError naming the value otherwise."""
    if isinstance(max_bytes, bool) or not isinstance(max_bytes, int | np.integer) or max_bytes < 1:
        raise VolumeError(f"max_bytes={max_bytes!r} must be a positive number of bytes")
    return int(max_bytes)


def check_claim(where: object, what: str, shape, itemsize: int, max_bytes: int) -> int:
    """Bytes of a ``shape`` array of ``itemsize``-byte samples; refused above ``max_bytes``.

    Takes sizes straight from a header: the product is exact (Python integers) and sizes below 1
    are refused too. Returns the byte count.

    Raises VolumeError, e.g. ``"a.nii: the header claims 2048 x 2048 x 2048 samples of 2 bytes =
    17.2 GB (17179869184 bytes); the limit is 2.1 GB (2147483648 bytes) (max_bytes)"``.
    """
    sizes = [int(n) for n in shape]
    if any(n < 1 for n in sizes):
        raise VolumeError(f"{where}: {what} has sizes {sizes}; every size must be >= 1")
    total = math.prod(sizes) * int(itemsize)
    if total > max_bytes:
        dims = " x ".join(str(n) for n in sizes)
        raise VolumeError(
            f"{where}: {what} claims {dims} samples of {itemsize} bytes = {format_bytes(total)}; "
            f"the limit is {format_bytes(max_bytes)} (max_bytes)"
        )
    return total


def data_file(header: Path, name: str) -> Path:
    """The detached data file ``name`` of ``header``, which must lie inside the header's folder.

    ``name`` is relative to the folder of ``header``; after resolving ``..`` and symbolic links
    it must still be inside that (resolved) folder, so a header cannot make a reader pull in
    ``/etc/passwd`` or ``../../secret`` as samples. Raises VolumeError otherwise.
    """
    try:
        folder = header.parent.resolve()
        target = (header.parent / name).resolve()
    except (OSError, ValueError) as exc:  # a NUL byte, a symlink loop
        raise VolumeError(f"{header}: data file {name!r} cannot be resolved: {exc}") from exc
    if Path(name).is_absolute() or not target.is_relative_to(folder) or target == folder:
        raise VolumeError(
            f"{header}: data file {name!r} is outside the header's folder {folder} "
            "(data files must be given relative to it, without leaving it)"
        )
    return target


def read_into(handle: io.BufferedIOBase, out: memoryview) -> int:
    """Fill ``out`` (a byte view) from ``handle``; returns the bytes read (fewer at end of file)."""
    filled = 0
    while filled < len(out):
        n = handle.readinto(out[filled : filled + _CHUNK])
        if not n:
            break
        filled += n
    return filled


def inflate_into(
    handle: BinaryIO, encoding: str, out: memoryview, *, skip: int = 0, name: object = ""
) -> int:
    """Decompress the rest of ``handle`` into ``out`` after discarding ``skip`` bytes.

    Args:
        handle: positioned at the compressed data (one stream, or several concatenated).
        encoding: ``"gzip"`` (gzip or zlib, detected from the stream's header) or ``"bzip2"``.
        out: byte view of the destination; its length is what the header says the data are.
        skip: decompressed bytes to drop first (NRRD ``byte skip``).
        name: the file, for messages.

    Returns the bytes written (less than ``len(out)`` when the data are short). Memory stays
    at ``out`` plus about a megabyte whatever the stream expands to: decompression runs in
    bounded steps, and a stream that expands beyond ``skip + len(out)`` bytes is refused as soon
    as the first extra byte appears. Raises VolumeError for corrupt, cut-short or oversized data.
    """
    filled = 0
    try:
        for chunk in _inflated_chunks(handle, encoding, name):
            if skip:
                dropped = min(skip, len(chunk))
                chunk, skip = chunk[dropped:], skip - dropped
            if len(chunk) > len(out) - filled:
                raise VolumeError(
                    f"{name}: {encoding} data expand to more than the "
                    f"{format_bytes(len(out))} the header's sizes call for"
                )
            out[filled : filled + len(chunk)] = chunk
            filled += len(chunk)
    except (zlib.error, OSError, EOFError, ValueError) as exc:
        if isinstance(exc, VolumeError):
            raise
        raise VolumeError(f"{name}: {encoding} data cannot be decompressed: {exc}") from exc
    return filled


def _new_inflater(encoding: str):
    if encoding == "gzip":
        return zlib.decompressobj(32 + zlib.MAX_WBITS)  # gzip or zlib header, detected
    if encoding == "bzip2":
        return bz2.BZ2Decompressor()
    raise AssertionError(f"unknown compressed encoding {encoding!r}")


def _inflated_chunks(handle: BinaryIO, encoding: str, name: object) -> Iterator[bytes]:
    """Decompressed pieces of at most ``_CHUNK`` bytes, stream after concatenated stream."""
    inflater = _new_inflater(encoding)
    data = handle.read(_CHUNK)
    at_end = not data
    if at_end:
        raise VolumeError(f"{name}: the {encoding} data are empty")
    while True:
        out = inflater.decompress(data, _CHUNK)
        # zlib hands back the input it did not use; bz2 keeps it and says whether it wants more.
        data = inflater.unconsumed_tail if encoding == "gzip" else b""
        if out:
            yield out
        if inflater.eof:
            data = inflater.unused_data + data
            if not data and not at_end:
                data = handle.read(_CHUNK)
                at_end = not data
            if not data:
                return
            inflater = _new_inflater(encoding)  # another stream (concatenated gzip members)
            continue
        wants_input = not data if encoding == "gzip" else inflater.needs_input
        if wants_input:
            if at_end and not out:
                raise VolumeError(f"{name}: the {encoding} data are cut short")
            if not at_end:
                data = handle.read(_CHUNK)
                at_end = not data
