"""MetaImage reader (``.mhd`` with a detached data file, ``.mha`` with the data attached).

The header is ``Key = Value`` lines ending at ``ElementDataFile``; the samples follow it
(``LOCAL``) or sit in one file beside the header, raw or zlib-compressed (``CompressedData``).
This module parses the header itself and reads the samples into one array whose size it has
checked first, so a header claiming ``DimSize = 100000 100000 100000`` is refused instead of
reaching an allocator. Reference: ITK's MetaIO documentation (MetaImage file format).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from lattice_core.volume.bounded import (
    MAX_VOLUME_BYTES,
    check_claim,
    check_max_bytes,
    data_file,
    format_bytes,
    inflate_into,
    read_into,
)
from lattice_core.volume.data import Volume, VolumeError

_TYPES = {
    "MET_CHAR": np.int8, "MET_UCHAR": np.uint8, "MET_SHORT": np.int16, "MET_USHORT": np.uint16,
    "MET_INT": np.int32, "MET_UINT": np.uint32, "MET_LONG": np.int32, "MET_ULONG": np.uint32,
    "MET_LONG_LONG": np.int64, "MET_ULONG_LONG": np.uint64, "MET_FLOAT": np.float32,
    "MET_DOUBLE": np.float64,
}  # fmt: skip
_MAX_HEADER_BYTES = 1 << 20
_TRUE = ("true", "1")


def read_metaimage(path: str | Path, *, max_bytes: int = MAX_VOLUME_BYTES) -> Volume:
    """Read a 3D scalar MetaImage ``.mhd``/``.mha``; geometry from its header.

    The header's TransformMatrix is read as ITK writes it: row ``r`` holds the world direction of
    index axis ``r``. Offset (or Position) is the world position of sample 0; ElementSpacing
    scales each axis. ``ElementByteOrderMSB``/``BinaryDataByteOrderMSB`` select big endian.

    Args:
        path: the header. Accepts untrusted input: ``DimSize`` x the element size is checked
            against ``max_bytes`` before anything is allocated; ``CompressedDataSize`` must not
            exceed the bytes present; the data file must lie in the header's folder.
        max_bytes: largest sample array to allocate (default :data:`MAX_VOLUME_BYTES`).

    Raises:
        VolumeError for a malformed or repeated header field, NDims other than 3, several
        channels, an unknown ElementType, data over ``max_bytes``, short, oversized or corrupt
        data, a data file outside the folder, or the multi-file forms (``LIST``, ``%d``
        patterns), which are not supported.
    """
    path = Path(path)
    max_bytes = check_max_bytes(max_bytes)
    try:
        with path.open("rb") as handle:
            fields, header_end = _header(path, handle)
    except OSError as exc:
        raise VolumeError(f"{path}: cannot read: {exc}") from exc
    ndims = _number(path, fields, "NDims", int, "0")
    if ndims != 3:
        raise VolumeError(f"{path}: NDims={ndims}; 3D volumes only")
    if _number(path, fields, "ElementNumberOfChannels", int, "1") != 1:
        raise VolumeError(f"{path}: multi-channel images are not scalar volumes")
    if fields.get("ElementType") not in _TYPES:
        raise VolumeError(f"{path}: ElementType={fields.get('ElementType')} is not supported")
    big = fields.get("ElementByteOrderMSB", fields.get("BinaryDataByteOrderMSB", "False"))
    dtype = np.dtype(_TYPES[fields["ElementType"]]).newbyteorder(
        ">" if big.lower() in _TRUE else "<"
    )
    dims = [int(n) for n in _numbers(path, fields, "DimSize", 3, int)]
    nbytes = check_claim(path, "DimSize", dims, dtype.itemsize, max_bytes)
    spacing = _numbers(path, fields, "ElementSpacing", 3, float, default=[1.0] * 3)
    offset = _numbers(path, fields, "Offset", 3, float,
                      default=_numbers(path, fields, "Position", 3, float,
                                       default=[0.0] * 3))  # fmt: skip
    matrix = _numbers(path, fields, "TransformMatrix", 9, float,
                      default=_numbers(path, fields, "Rotation", 9, float,
                                       default=[1, 0, 0, 0, 1, 0, 0, 0, 1]))  # fmt: skip

    flat = np.empty(nbytes // dtype.itemsize, dtype=dtype)
    _read_data(path, fields, header_end, flat.data.cast("B"))
    data = flat.reshape(dims[::-1]).transpose(2, 1, 0)
    data = data.astype(dtype.newbyteorder("="), copy=False)
    affine = np.eye(4)
    directions = np.array(matrix, dtype=np.float64).reshape(3, 3)
    affine[:3, :3] = directions.T * np.array(spacing)
    affine[:3, 3] = offset
    orientation = fields.get("AnatomicalOrientation")
    space = orientation if orientation and re.fullmatch(r"[RLAPSI]{3}", orientation) else None
    return Volume(data, affine, "unknown", {"format": "MetaImage", "space": space})


def _header(path: Path, handle) -> tuple[dict[str, str], int]:
    """Header fields and the byte offset where the header ends (after ElementDataFile)."""
    fields: dict[str, str] = {}
    budget = _MAX_HEADER_BYTES
    while True:
        raw = handle.readline(budget + 1)
        budget -= len(raw)
        if budget < 0:
            raise VolumeError(f"{path}: MetaImage header longer than {_MAX_HEADER_BYTES} bytes")
        if not raw:
            raise VolumeError(f"{path}: the MetaImage header has no ElementDataFile line")
        line = raw.decode("latin-1").strip()
        if not line:
            continue
        key, sep, value = line.partition("=")
        key = key.strip()
        if not sep or not key:
            raise VolumeError(f"{path}: malformed MetaImage header line {line[:80]!r}")
        if key in fields:  # readers disagree on which copy wins: refuse the ambiguity
            raise VolumeError(f"{path}: MetaImage header field {key} is given twice")
        fields[key] = value.strip()
        if key == "ElementDataFile":
            return fields, handle.tell()


def _read_data(path: Path, fields: dict[str, str], header_end: int, out: memoryview) -> None:
    """Fill ``out`` from the data the header points at; VolumeError if they do not fit exactly."""
    name = fields["ElementDataFile"]
    if name == "LIST" or name.startswith("LIST ") or "%" in name:
        raise VolumeError(
            f"{path}: ElementDataFile = {name[:80]!r}: multi-file MetaImage data are not "
            "supported (write one data file)"
        )
    local = name == "LOCAL"
    file = path if local else data_file(path, name)
    compressed = fields.get("CompressedData", "False").lower() in _TRUE
    skip = _number(path, fields, "HeaderSize", int, "0")
    if skip < -1 or (compressed and skip == -1):
        raise VolumeError(f"{path}: HeaderSize = {skip} is not a byte count")
    try:
        with file.open("rb") as handle:
            start = header_end if local else 0
            size = handle.seek(0, 2)
            if skip == -1:  # the samples are the last bytes of the file
                start = max(start, size - len(out))
            else:
                start += skip
            handle.seek(start)
            present = max(size - start, 0)
            if compressed:
                claimed = _number(path, fields, "CompressedDataSize", int, str(present))
                if not 0 < claimed <= present:
                    raise VolumeError(
                        f"{path}: CompressedDataSize = {claimed} but {file.name} holds "
                        f"{present} bytes of data"
                    )
                got = inflate_into(handle, "gzip", out, name=file)
            else:
                got = read_into(handle, out)
    except OSError as exc:
        raise VolumeError(f"{path}: data file {file} cannot be read: {exc}") from exc
    if got < len(out):
        raise VolumeError(
            f"{file}: holds {format_bytes(got)} of samples where DimSize needs "
            f"{format_bytes(len(out))}"
        )


def _number(path: Path, fields, key: str, kind, default: str):
    text = fields.get(key, default)
    try:
        return kind(text)
    except ValueError as exc:
        raise VolumeError(f"{path}: {key} = {text!r} is not a number") from exc


def _numbers(path: Path, fields, key: str, size: int, kind, default=None) -> list:
    if key not in fields:
        if default is None:
            raise VolumeError(f"{path}: MetaImage field {key} is missing")
        return list(default)
    try:
        values = [float(v) for v in fields[key].split()]
    except ValueError as exc:
        raise VolumeError(f"{path}: {key} = {fields[key]!r} is not numeric") from exc
    if len(values) != size or not np.isfinite(values).all():
        raise VolumeError(f"{path}: {key} needs {size} finite values, got {fields[key]!r}")
    return [int(v) for v in values] if kind is int else values
