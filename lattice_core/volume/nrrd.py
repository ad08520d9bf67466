"""A small NRRD reader and writer (attached ``.nrrd`` and detached ``.nhdr`` headers).

Reads 3D scalar NRRD files with ``space directions``/``space origin`` or plain ``spacings``;
encodings raw, gzip, bzip2 and ascii; ``data file`` as one name, ``LIST`` or the
``FORMAT min max step [subdim]`` form (``quarter.%d 1 93 1``), each inside the header's folder;
``byte skip`` (including -1 for raw) and ``line skip``. Sizes are checked before anything is
allocated and compressed data inflate in bounded steps (:mod:`lattice_core.volume.bounded`).
Writes attached or detached raw/gzip files with space directions, so that a volume round-trips
with its geometry. Reference: teem.sourceforge.net/nrrd/format.html (v5).
"""

from __future__ import annotations

import bz2
import gzip
import math
import re
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from lattice_core.atomic import atomic_write
from lattice_core.volume.bounded import (
    MAX_VOLUME_BYTES,
    check_claim,
    check_max_bytes,
    data_file,
    inflate_into,
    read_into,
)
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
_MAX_HEADER_BYTES = 1 << 20  # the whole header, a data file LIST included
#: Most detached data files one header may name (one per slice is the usual layout).
MAX_DATA_FILES = 1 << 16


def read_nrrd(path: str | Path, *, max_bytes: int = MAX_VOLUME_BYTES) -> Volume:
    """Read a 3D scalar NRRD (``.nrrd`` or ``.nhdr``) as a Volume in its world space (mm).

    Returns a Volume with data in the file's type, indexed with the fastest file axis first, and
    affine from ``space directions``/``space origin`` (else ``spacings`` on the diagonal, origin 0).
    ``metadata["space"]`` is the NRRD space name when given.

    Args:
        path: the header file. Detached data files are resolved relative to it and must lie in
            its folder. Accepts untrusted input: every malformed field raises VolumeError naming
            the field and value.
        max_bytes: largest sample array to allocate; ``sizes`` x the type's size is checked
            against it before anything is read, and compressed data are inflated in bounded
            steps straight into that array (default :data:`MAX_VOLUME_BYTES`).

    Raises:
        VolumeError for a missing magic line, unsupported dimension/type/encoding, a non-scalar
        4th axis, data over ``max_bytes``, compressed data that expand beyond ``sizes``, missing,
        short or out-of-folder data files, more than :data:`MAX_DATA_FILES` data files, or
        geometry fields of the wrong size.
    """
    path = Path(path)
    max_bytes = check_max_bytes(max_bytes)
    try:
        with path.open("rb") as handle:
            fields, data_start, list_lines = _parse_header(path, handle)
    except OSError as exc:
        raise VolumeError(f"{path}: cannot read: {exc}") from exc
    dimensions = _ints(fields, "dimension", path)
    if len(dimensions) != 1:
        raise VolumeError(f"{path}: 'dimension: {fields['dimension']}' is not one integer")
    dimension = dimensions[0]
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
    check_claim(path, "'sizes'", sizes, dtype.itemsize, max_bytes)
    skips = _skips(path, fields, encoding, max_bytes)
    affine, space = _geometry(path, fields)

    count = math.prod(sizes)
    names, n_files = _data_files(path, fields, list_lines)
    if count % n_files:
        raise VolumeError(f"{path}: {count} samples cannot be split over {n_files} data files")
    per_file = count // n_files
    values = np.empty(count, dtype=dtype)
    samples = values.data.cast("B")
    step = per_file * dtype.itemsize
    for index, name in enumerate(names):
        file = path if name is None else data_file(path, name)
        target = values[index * per_file : (index + 1) * per_file]
        out = samples[index * step : (index + 1) * step]
        try:
            with file.open("rb") as handle:
                handle.seek(data_start if name is None else 0)
                got = _read_samples(handle, encoding, skips, target, out, file)
        except OSError as exc:
            raise VolumeError(f"{path}: data file {file} cannot be read: {exc}") from exc
        if got < per_file:
            raise VolumeError(
                f"{file}: holds {got} samples where 'sizes' needs {per_file} per data file"
            )
    data = values.reshape(sizes[::-1]).transpose(2, 1, 0)
    data = data.astype(dtype.newbyteorder("="), copy=False)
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
        encoding: ``"raw"``, ``"gzip"`` or ``"bzip2"`` (smaller for CT samples, slower).
    """
    path = Path(path)
    if encoding not in ("raw", "gzip", "bzip2"):
        raise VolumeError(f"encoding={encoding!r} must be 'raw', 'gzip' or 'bzip2'")
    detached = detached or path.suffix == ".nhdr"
    data = np.asarray(volume.data)
    dtype = data.dtype.newbyteorder("<") if data.dtype.itemsize > 1 else data.dtype
    native = np.dtype(dtype.newbyteorder("="))
    if native not in _TYPES:
        raise VolumeError(f"dtype {data.dtype} has no NRRD type")
    payload = np.ascontiguousarray(data.transpose(2, 1, 0)).astype(dtype, copy=False).tobytes()
    if encoding == "gzip":
        payload = gzip.compress(payload, compresslevel=6, mtime=0)
    elif encoding == "bzip2":
        payload = bz2.compress(payload, compresslevel=9)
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
        data_path = path.with_suffix(
            {"raw": ".raw", "gzip": ".raw.gz", "bzip2": ".raw.bz2"}[encoding]
        )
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


def _parse_header(path: Path, handle) -> tuple[dict[str, str], int, list[str]]:
    """Header fields, byte offset of attached data, and lines following a ``data file: LIST``.

    Reads at most :data:`_MAX_HEADER_BYTES` from ``handle`` (the whole header, list included).
    """
    if not handle.read(7) == b"NRRD000":
        raise VolumeError(f"{path}: not a NRRD file (no NRRD000x magic line)")
    handle.seek(0)
    fields: dict[str, str] = {}
    list_lines: list[str] = []
    in_list = False
    budget = _MAX_HEADER_BYTES
    while True:
        raw = handle.readline(budget + 1)
        if not raw:
            break
        budget -= len(raw)
        if budget < 0:
            raise VolumeError(f"{path}: header longer than {_MAX_HEADER_BYTES} bytes")
        line = raw.decode("latin-1").rstrip("\n").rstrip("\r")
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
    return fields, handle.tell(), list_lines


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


def _data_files(path: Path, fields, list_lines: list[str]) -> tuple[Iterable[str | None], int]:
    """The data file names in order (None: the data follow the header) and how many there are.

    A ``FORMAT min max step`` range is counted arithmetically and expanded lazily, so a header
    claiming ten million files costs nothing before it is refused.
    """
    spec = fields.get("data file", fields.get("datafile"))
    if spec is None:
        return [None], 1
    parts = spec.split()
    if parts[0] == "LIST":
        names: Iterable[str] = list_lines
        n_files = len(list_lines)
    elif len(parts) >= 4 and "%" in parts[0]:
        try:
            start, stop, step = int(parts[1]), int(parts[2]), int(parts[3])
        except ValueError as exc:
            raise VolumeError(f"{path}: 'data file: {spec}' has non-integer bounds") from exc
        if step == 0 or (stop - start) * step < 0:
            raise VolumeError(f"{path}: 'data file: {spec}' has an empty or endless range")
        if not re.fullmatch(r"[^%]*%0?\d*d[^%]*", parts[0]):
            raise VolumeError(f"{path}: 'data file: {spec}' needs exactly one %d conversion")
        n_files = (stop - start) // step + 1
        pattern = parts[0]
        names = (pattern % (start + i * step) for i in range(min(n_files, MAX_DATA_FILES)))
    else:
        names, n_files = [spec], 1
    if not 1 <= n_files <= MAX_DATA_FILES:
        raise VolumeError(
            f"{path}: 'data file' lists {n_files} files; 1..{MAX_DATA_FILES} are accepted"
        )
    return names, n_files


def _skips(path: Path, fields, encoding: str, max_bytes: int) -> tuple[int, int]:
    """(line skip, byte skip), checked: byte skip -1 only for raw data, both within budget."""
    try:
        line_skip = int(fields.get("line skip", fields.get("lineskip", "0")))
        byte_skip = int(fields.get("byte skip", fields.get("byteskip", "0")))
    except ValueError as exc:
        raise VolumeError(f"{path}: 'line skip' / 'byte skip' must be integers") from exc
    if line_skip < 0 or line_skip > _MAX_HEADER_BYTES:
        raise VolumeError(f"{path}: 'line skip: {line_skip}' must be in 0..{_MAX_HEADER_BYTES}")
    if byte_skip == -1 and encoding != "raw":
        raise VolumeError(f"{path}: 'byte skip: -1' is only allowed with raw encoding")
    if byte_skip < -1 or byte_skip > max_bytes:
        raise VolumeError(f"{path}: 'byte skip: {byte_skip}' must be -1 or in 0..max_bytes")
    return line_skip, byte_skip


def _read_samples(
    handle, encoding: str, skips: tuple[int, int], target: np.ndarray, out: memoryview, name
) -> int:
    """Fill ``target`` (and its byte view ``out``) from one data file; returns samples read."""
    line_skip, byte_skip = skips
    for _ in range(line_skip):
        line = handle.readline(_MAX_HEADER_BYTES)
        if not line.endswith(b"\n"):
            raise VolumeError(f"{name}: fewer lines than 'line skip: {line_skip}'")
    itemsize = target.dtype.itemsize
    if encoding == "ascii":
        return _read_ascii(handle, target, name)
    if encoding != "raw":
        return inflate_into(handle, encoding, out, skip=byte_skip, name=name) // itemsize
    if byte_skip == -1:  # the samples are the last bytes of the file
        start = handle.tell()
        handle.seek(max(start, handle.seek(0, 2) - len(out)))
    else:
        handle.seek(byte_skip, 1)
    return read_into(handle, out) // itemsize


def _read_ascii(handle, target: np.ndarray, name) -> int:
    """Parse whitespace-separated numbers into ``target``, a megabyte of text at a time; returns
    how many were read (text after ``len(target)`` numbers is ignored)."""
    filled, carry = 0, b""
    while filled < len(target):
        block = handle.read(1 << 20)
        text = carry + block
        if block:  # keep a number cut by the block boundary for the next round
            cut = max(text.rfind(b" "), text.rfind(b"\n"), text.rfind(b"\t"), text.rfind(b"\r"))
            text, carry = (text[: cut + 1], text[cut + 1 :]) if cut >= 0 else (b"", text)
            if len(carry) > 4096:
                raise VolumeError(f"{name}: ascii data is not a list of numbers")
        try:
            numbers = np.array(text.decode("ascii").split(), dtype=np.float64)
        except (UnicodeDecodeError, ValueError) as exc:
            raise VolumeError(f"{name}: ascii data is not a list of numbers") from exc
        take = min(len(numbers), len(target) - filled)
        target[filled : filled + take] = numbers[:take]
        filled += take
        if not block:
            break
    return filled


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
