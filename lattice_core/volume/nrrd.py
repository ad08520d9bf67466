"""A small NRRD reader and writer (attached ``.nrrd`` and detached ``.nhdr`` headers).

Reads 3D scalar NRRD files with ``space directions``/``space origin`` or plain ``spacings``;
encodings raw, gzip, bzip2 and ascii; ``data file`` as one name, ``LIST`` or the
``FORMAT min max step [subdim]`` form (``quarter.%d 1 93 1``); ``byte skip`` (including -1 for raw)
and ``line skip``. Writes attached or detached raw/gzip files with space directions, so that a
volume round-trips with its geometry. Reference: teem.sourceforge.net/nrrd/format.html (v5).
"""

from __future__ import annotations

import bz2
import gzip
import math
import re
from pathlib import Path

import numpy as np

from lattice_core.atomic import atomic_write
from lattice_core.volume.data import Volume, VolumeError

_TYPES: dict[np.dtype, tuple[str, ...]] = {
    np.dtype(np.int8): ("signed char", "int8", "int8_t", "char"),
    np.dtype(np.uint8): ("uchar", "unsigned char", "uint8", "uint8_t"),
    np.dtype(np.int16): ("short", "short int", "signed short", "signed short int", "int16",
                         "int16_t"),
    np.dtype(np.uint16): ("ushort", "unsigned short", "unsigned short int", "uint16", "uint16_t"),
    np.dtype(np.int32): ("int", "signed int", "int32", "int32_t"),
    np.dtype(np.uint32): ("uint", "unsigned int", "uint32", "uint32_t"),
    np.dtype(np.int64): ("longlong", "long long", "long long int", "signed long long",
                         "signed long long int", "int64", "int64_t"),
    np.dtype(np.uint64): ("ulonglong", "unsigned long long", "unsigned long long int", "uint64",
                          "uint64_t"),
    np.dtype(np.float32): ("float",),
    np.dtype(np.float64): ("double",),
}  # fmt: skip
_TYPE_BY_NAME = {name: dtype for dtype, names in _TYPES.items() for name in names}
_ENCODINGS = {"raw": "raw", "gzip": "gzip", "gz": "gzip", "bzip2": "bzip2", "bz2": "bzip2",
              "ascii": "ascii", "text": "ascii", "txt": "ascii"}  # fmt: skip
# Spaces whose axes are anatomical; others (3D-right-handed, 3D-left-handed, scanner-xyz) are
# recorded by name only.
_SPACE_ALIASES = {"ras": "right-anterior-superior", "las": "left-anterior-superior",
                  "lps": "left-posterior-superior"}  # fmt: skip
_MAX_HEADER_BYTES = 1 << 20


def read_nrrd(path: str | Path) -> Volume:
    """Read a 3D scalar NRRD (``.nrrd`` or ``.nhdr``) as a Volume in its world space (mm).

    Returns a Volume with data in the file's type, indexed with the fastest file axis first, and
    affine from ``space directions``/``space origin`` (else ``spacings`` on the diagonal, origin 0).
    ``metadata["space"]`` is the NRRD space name when given.

    Args:
        path: the header file. Detached data files are resolved relative to it. Accepts untrusted
            input: every malformed field raises VolumeError naming the field and value.

    Raises:
        VolumeError for a missing magic line, unsupported dimension/type/encoding, a non-scalar
        4th axis, missing or short data files, or geometry fields of the wrong size.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise VolumeError(f"{path}: cannot read: {exc}") from exc
    fields, data_start, data_lines = _parse_header(path, raw)
    dimension = int(_field(fields, "dimension", path))
    sizes = _ints(fields, "sizes", path)
    if len(sizes) != dimension:
        raise VolumeError(f"{path}: 'sizes' has {len(sizes)} values for dimension {dimension}")
    if dimension == 4 and sizes[0] == 1:
        sizes = sizes[1:]
        dimension = 3
        _drop_axis(fields)
    if dimension != 3:
        raise VolumeError(
            f"{path}: dimension {dimension} is not supported (3D scalar volumes only)"
        )
    if min(sizes) < 1:
        raise VolumeError(f"{path}: 'sizes' must be positive, got {sizes}")
    type_name = _field(fields, "type", path).strip().lower()
    if type_name not in _TYPE_BY_NAME:
        raise VolumeError(f"{path}: 'type: {type_name}' is not a supported sample type")
    dtype = _TYPE_BY_NAME[type_name]
    encoding_name = _field(fields, "encoding", path).strip().lower()
    if encoding_name not in _ENCODINGS:
        raise VolumeError(f"{path}: 'encoding: {encoding_name}' is not supported")
    encoding = _ENCODINGS[encoding_name]
    endian = fields.get("endian", "little").strip().lower()
    if endian not in ("little", "big"):
        raise VolumeError(f"{path}: 'endian: {endian}' must be little or big")
    if dtype.itemsize > 1:
        dtype = dtype.newbyteorder("<" if endian == "little" else ">")

    count = int(np.prod(sizes))
    blobs = _data_blobs(path, fields, raw, data_start, data_lines)
    if count % len(blobs):
        raise VolumeError(f"{path}: {count} samples cannot be split over {len(blobs)} data files")
    per_file = count // len(blobs)
    chunks = []
    for name, blob in blobs:
        chunk = _decode(blob, encoding, dtype, name, fields, per_file)
        if chunk.size < per_file:
            raise VolumeError(
                f"{name}: holds {chunk.size} samples where 'sizes' needs {per_file} per data file"
            )
        chunks.append(chunk)
    values = np.concatenate(chunks) if len(chunks) > 1 else chunks[0]
    data = values.reshape(sizes[::-1]).transpose(2, 1, 0)
    data = data.astype(dtype.newbyteorder("="), copy=False)
    affine, space = _geometry(path, fields)
    metadata = {"format": "NRRD", "space": space}
    return Volume(data, affine, "unknown", metadata)


def write_nrrd(
    path: str | Path, volume: Volume, *, encoding: str = "gzip", detached: bool = False
) -> list[Path]:
    """Write ``volume`` as NRRD with space directions/origin; returns the files written.

    Args:
        path: ``.nrrd`` (attached) or ``.nhdr``; with ``detached=True`` (or a ``.nhdr`` name) the
            data go to a sibling ``.raw`` / ``.raw.gz`` file.
        volume: any Volume; world space is written as ``3D-right-handed`` unless
            ``volume.metadata["space"]`` names an NRRD space.
        encoding: ``"raw"`` or ``"gzip"``.
    """
    path = Path(path)
    if encoding not in ("raw", "gzip"):
        raise VolumeError(f"encoding={encoding!r} must be 'raw' or 'gzip'")
    detached = detached or path.suffix == ".nhdr"
    data = np.asarray(volume.data)
    dtype = data.dtype.newbyteorder("<") if data.dtype.itemsize > 1 else data.dtype
    native = np.dtype(dtype.newbyteorder("="))
    if native not in _TYPES:
        raise VolumeError(f"dtype {data.dtype} has no NRRD type")
    payload = np.ascontiguousarray(data.transpose(2, 1, 0)).astype(dtype, copy=False).tobytes()
    if encoding == "gzip":
        payload = gzip.compress(payload, compresslevel=6, mtime=0)
    space = str(volume.metadata.get("space") or "3D-right-handed")
    if space.lower() in _SPACE_ALIASES:
        space = _SPACE_ALIASES[space.lower()]
    directions = " ".join(
        "(" + ",".join(_num(v) for v in volume.affine[:3, axis]) + ")" for axis in range(3)
    )
    lines = [
        "NRRD0004",
        f"type: {_TYPES[native][0]}",
        "dimension: 3",
        f"space: {space}",
        "sizes: " + " ".join(str(n) for n in data.shape),
        f"space directions: {directions}",
        "kinds: domain domain domain",
        "endian: little",
        f"encoding: {encoding}",
        "space origin: (" + ",".join(_num(v) for v in volume.affine[:3, 3]) + ")",
    ]
    written = [path]
    if detached:
        data_path = path.with_suffix(".raw.gz" if encoding == "gzip" else ".raw")
        lines.append(f"data file: {data_path.name}")
        # The data first, so that a header on disk never names a missing or partial data file.
        atomic_write(data_path, payload)
        atomic_write(path, ("\n".join(lines) + "\n").encode("ascii"))
        written.append(data_path)
    else:
        atomic_write(path, ("\n".join(lines) + "\n\n").encode("ascii") + payload)
    return written


def _num(value: float) -> str:
    return repr(float(value))


def _parse_header(path: Path, raw: bytes) -> tuple[dict[str, str], int, list[str]]:
    """Header fields, byte offset of attached data, and lines following a ``data file: LIST``."""
    if not raw.startswith(b"NRRD000"):
        raise VolumeError(f"{path}: not a NRRD file (no NRRD000x magic line)")
    fields: dict[str, str] = {}
    offset = 0
    list_lines: list[str] = []
    in_list = False
    while offset < len(raw):
        end = raw.find(b"\n", offset)
        if end < 0:
            end = len(raw)
        if end - offset > _MAX_HEADER_BYTES:
            raise VolumeError(f"{path}: header line longer than {_MAX_HEADER_BYTES} bytes")
        line = raw[offset:end].decode("latin-1").rstrip("\r")
        offset = end + 1
        if in_list:
            if line:
                list_lines.append(line)
            continue
        if not line:
            break
        if line.startswith("#") or line.startswith("NRRD000"):
            continue
        if ":=" in line:  # key/value pairs carry free text; never read into metadata
            continue
        key, sep, value = line.partition(": ")
        if not sep:
            raise VolumeError(f"{path}: malformed header line {line[:80]!r}")
        fields[key.strip().lower()] = value.strip()
        if key.strip().lower() in ("data file", "datafile") and value.strip().startswith("LIST"):
            in_list = True
    return fields, offset, list_lines


def _field(fields: dict[str, str], name: str, path: Path) -> str:
    if name not in fields:
        raise VolumeError(f"{path}: required field '{name}' is missing")
    return fields[name]


def _ints(fields: dict[str, str], name: str, path: Path) -> list[int]:
    text = _field(fields, name, path)
    try:
        return [int(v) for v in text.split()]
    except ValueError as exc:
        raise VolumeError(f"{path}: '{name}: {text}' is not a list of integers") from exc


def _drop_axis(fields: dict[str, str]) -> None:
    """Remove the first (size-1, non-spatial) axis from per-axis fields."""
    for key in ("kinds", "spacings", "centers", "centerings"):
        if key in fields:
            fields[key] = " ".join(fields[key].split()[1:])
    if "space directions" in fields:
        fields["space directions"] = fields["space directions"].split(None, 1)[-1]


def _data_blobs(path: Path, fields, raw: bytes, data_start: int, list_lines: list[str]):
    """(name, bytes) for each data file in order; attached data when no 'data file' field."""
    spec = fields.get("data file", fields.get("datafile"))
    if spec is None:
        return [(str(path), raw[data_start:])]
    parts = spec.split()
    if parts[0] == "LIST":
        names = list_lines
    elif len(parts) >= 4 and "%" in parts[0]:
        try:
            start, stop, step = int(parts[1]), int(parts[2]), int(parts[3])
        except ValueError as exc:
            raise VolumeError(f"{path}: 'data file: {spec}' has non-integer bounds") from exc
        if step == 0 or (stop - start) * step < 0:
            raise VolumeError(f"{path}: 'data file: {spec}' has an empty or endless range")
        if not re.fullmatch(r"[^%]*%0?\d*d[^%]*", parts[0]):
            raise VolumeError(f"{path}: 'data file: {spec}' needs exactly one %d conversion")
        names = [parts[0] % n for n in range(start, stop + (1 if step > 0 else -1), step)]
    else:
        names = [spec]
    blobs = []
    for name in names:
        file = path.parent / name
        try:
            blobs.append((str(file), file.read_bytes()))
        except OSError as exc:
            raise VolumeError(f"{path}: data file {file} cannot be read: {exc}") from exc
    return blobs


def _decode(
    blob: bytes, encoding: str, dtype: np.dtype, name: str, fields, count: int
) -> np.ndarray:
    """The first ``count`` samples of one data file (fewer when the file is short)."""
    try:
        line_skip = int(fields.get("line skip", fields.get("lineskip", "0")))
        byte_skip = int(fields.get("byte skip", fields.get("byteskip", "0")))
    except ValueError as exc:
        raise VolumeError(f"{name}: 'line skip' / 'byte skip' must be integers") from exc
    for _ in range(line_skip):
        end = blob.find(b"\n")
        if end < 0:
            raise VolumeError(f"{name}: fewer lines than 'line skip: {line_skip}'")
        blob = blob[end + 1 :]
    try:
        if encoding == "gzip":
            blob = gzip.decompress(blob)
        elif encoding == "bzip2":
            blob = bz2.decompress(blob)
    except (OSError, EOFError, ValueError) as exc:
        raise VolumeError(f"{name}: {encoding} data cannot be decompressed: {exc}") from exc
    if encoding == "ascii":
        try:
            values = np.array(blob.decode("ascii").split()[:count], dtype=np.float64)
            return values.astype(dtype)
        except (UnicodeDecodeError, ValueError) as exc:
            raise VolumeError(f"{name}: ascii data is not a list of numbers") from exc
    if byte_skip == -1:
        if encoding != "raw":
            raise VolumeError(f"{name}: 'byte skip: -1' is only allowed with raw encoding")
        return np.frombuffer(blob[max(0, len(blob) - count * dtype.itemsize) :], dtype=dtype)
    if byte_skip < 0:
        raise VolumeError(f"{name}: 'byte skip: {byte_skip}' must be -1 or >= 0")
    blob = blob[byte_skip : byte_skip + count * dtype.itemsize]
    return np.frombuffer(blob[: len(blob) - len(blob) % dtype.itemsize], dtype=dtype)


def _vectors(text: str, path: Path, name: str) -> list[np.ndarray | None]:
    out: list[np.ndarray | None] = []
    for token in re.findall(r"\([^)]*\)|none", text):
        if token == "none":
            out.append(None)
            continue
        try:
            vector = np.array([float(v) for v in token.strip("()").split(",")])
        except ValueError as exc:
            raise VolumeError(f"{path}: '{name}' has a non-numeric vector {token}") from exc
        if not np.isfinite(vector).all():
            raise VolumeError(f"{path}: '{name}' has a non-finite vector {token}")
        out.append(vector)
    return out


def _geometry(path: Path, fields: dict[str, str]) -> tuple[np.ndarray, str | None]:
    affine = np.eye(4)
    space = fields.get("space")
    if "space directions" in fields:
        vectors = _vectors(fields["space directions"], path, "space directions")
        if len(vectors) != 3 or any(v is None or v.shape != (3,) for v in vectors):
            raise VolumeError(
                f"{path}: 'space directions' needs three 3-vectors, "
                f"got {fields['space directions']!r}"
            )
        for axis, vector in enumerate(vectors):
            affine[:3, axis] = vector
        if "space origin" in fields:
            origin = _vectors(fields["space origin"], path, "space origin")
            if len(origin) != 1 or origin[0] is None or origin[0].shape != (3,):
                raise VolumeError(f"{path}: 'space origin' must be one 3-vector")
            affine[:3, 3] = origin[0]
    elif "spacings" in fields:
        try:
            spacings = [float(v) for v in fields["spacings"].split()]
        except ValueError as exc:
            raise VolumeError(f"{path}: 'spacings: {fields['spacings']}' is not numeric") from exc
        if len(spacings) != 3 or not all(math.isfinite(s) and s != 0 for s in spacings):
            raise VolumeError(f"{path}: 'spacings' must be 3 non-zero numbers, got {spacings}")
        affine[:3, :3] = np.diag(spacings)
    units = fields.get("space units")
    if units:
        scale = {"mm": 1.0, "m": 1000.0, "cm": 10.0, "um": 1e-3}
        names = [u.strip('"') for u in units.split()]
        if any(u not in scale for u in names):
            raise VolumeError(f"{path}: 'space units: {units}' must be mm, cm, m or um")
        affine[:3, :] *= np.array([scale[u] for u in names])[:, None]
    return affine, space
