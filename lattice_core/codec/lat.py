"""The .lat container: header, payload sections and checksum (docs/format.md)."""

from __future__ import annotations

import math
import os
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lattice_core.atomic import atomic_write
from lattice_core.codec import geometry
from lattice_core.codec.budget import check_room, header_floor, remaining_floor
from lattice_core.codec.connectivity import DecoderIO, EncoderIO, traverse
from lattice_core.codec.errors import (
    MAX_CORNERS,
    MAX_FACE_SIZE,
    MAX_FACES,
    MAX_UNITS_BYTES,
    MAX_VERTICES,
    CodecError,
)
from lattice_core.codec.header import (
    MetadataValue,
    Reader,
    check_metadata,
    write_metadata,
    write_varint,
)
from lattice_core.codec.rangecoder import RangeDecoder, RangeEncoder
from lattice_core.mesh import LatticeMesh
from lattice_core.topology import LatticeMeshError, Topology

MAGIC = b"LATM"
VERSION = 1
FLAG_LOSSLESS = 1 << 0
FLAG_VERTEX_WEIGHTS = 1 << 1
FLAG_EDGE_WEIGHTS = 1 << 2
FLAG_METADATA = 1 << 3
FLAG_ORDER = 1 << 4
FLAG_GRID_F64 = 1 << 5
_KNOWN_FLAGS = 0x3F
MIN_POSITION_BITS, MAX_POSITION_BITS = 8, 24
DEFAULT_POSITION_BITS = 12


@dataclass(frozen=True)
class DecodeInfo:
    """What a .lat stream says besides the mesh.

    version: format version (1). units: length unit of the positions, e.g. "mm".
    metadata: the stream's metadata map. lossless: positions are exact float32.
    grid_step: quantisation step in model units (None when lossless); position_bits: bit
    length of the largest grid index (None when lossless). max_position_error: bound on the
    distance between an encoded vertex and its decoded position, in model units (0.0 when
    lossless: the float32 values are exact). bounding_box: (2, 3) grid box (origin and far
    corner), or the float32 min/max when lossless.
    payload_bytes, total_bytes: sizes of the range-coded payload and of the whole stream.
    """

    version: int
    units: str
    metadata: dict[str, MetadataValue]
    lossless: bool
    grid_step: float | None
    position_bits: int | None
    max_position_error: float
    bounding_box: np.ndarray
    payload_bytes: int
    total_bytes: int


# -- encoder ------------------------------------------------------------------------------------


def position_error(
    mesh: LatticeMesh, *, position_bits: int | None = None, tolerance: float | None = None
) -> float:
    """Largest distance between a vertex and its decoded position for these encode options.

    Half the diagonal of a grid cell: 0.5 * sqrt(3) * step, in model units. The grid is
    uniform; with ``position_bits`` the largest extent of the (float32-rounded) bounding box
    spans 2**bits - 1 cells, with ``tolerance`` the step is 2 * tolerance / sqrt(3) (so the
    error equals the tolerance up to float32 rounding of the step).
    """
    return _grid(mesh, position_bits, tolerance).max_error


def _grid(mesh: LatticeMesh, position_bits: int | None, tolerance: float | None) -> geometry.Grid:
    lo, hi = mesh.bounding_box
    if tolerance is not None:
        if isinstance(tolerance, bool) or not isinstance(tolerance, int | float):
            raise ValueError(f"tolerance={tolerance!r} must be a finite number > 0 (model units)")
        if not math.isfinite(tolerance) or tolerance <= 0:
            raise ValueError(f"tolerance={tolerance!r} must be a finite number > 0 (model units)")
        return geometry.make_grid(lo, hi, tolerance=float(tolerance))
    bits = DEFAULT_POSITION_BITS if position_bits is None else _check_bits(position_bits)
    return geometry.make_grid(lo, hi, bits=bits)


def encode(
    mesh: LatticeMesh,
    *,
    position_bits: int | None = None,
    tolerance: float | None = None,
    lossless: bool = False,
    metadata: Mapping[str, MetadataValue] | None = None,
    units: str = "mm",
    reorder: bool = False,
) -> bytes:
    """Encode a LatticeMesh as a .lat (version 1) stream; deterministic (same input, same bytes).

    Args:
        mesh: the mesh; any valid LatticeMesh (polygons of 3..255 corners, boundaries, genus,
            several components), at most 2,000,000 vertices and 4,000,000 faces.
        position_bits: 8..24: the largest bounding-box extent spans 2**bits - 1 steps of a
            uniform grid. Exclusive with ``tolerance`` and ``lossless``.
        tolerance: absolute bound on every vertex's displacement, in model units (e.g. mm),
            > 0: the grid step is chosen so that the bound is met exactly
            (:func:`position_error`); at most 2**24 - 1 steps per axis.
        lossless: store positions and weights as exact float32.
            With none of the three, 12 bits are used.
        metadata: up to 64 entries str -> str | int | float (keys 1..64 UTF-8 bytes, string
            values <= 1024 bytes, ints signed 64-bit, floats finite).
        units: length unit of the positions, <= 16 UTF-8 bytes.
        reorder: drop the vertex/face order. The stream then decodes to
            :func:`canonical_order` of ``mesh``, which saves about (V log2 V + F log2 F) bits
            when ``mesh`` is not canonical already (a canonical mesh never pays them).

    Lossy weights are rounded to multiples of 1/4096. Raises ValueError for bad arguments.
    """
    if not isinstance(mesh, LatticeMesh):
        raise ValueError(f"mesh must be a LatticeMesh, got {type(mesh).__name__}")
    items = check_metadata(metadata)
    if not isinstance(units, str) or len(units.encode("utf-8")) > MAX_UNITS_BYTES:
        raise ValueError(f"units={units!r} must be a str of at most {MAX_UNITS_BYTES} UTF-8 bytes")
    if mesh.n_vertices > MAX_VERTICES or mesh.n_faces > MAX_FACES:
        raise ValueError(
            f"mesh has {mesh.n_vertices} vertices / {mesh.n_faces} faces; limits are "
            f"{MAX_VERTICES} / {MAX_FACES}"
        )
    if mesh.topology.n_halfedges > MAX_CORNERS:
        raise ValueError(f"mesh has {mesh.topology.n_halfedges} face corners; limit {MAX_CORNERS}")
    largest = int(mesh.topology.face_sizes.max())
    if largest > MAX_FACE_SIZE:
        raise ValueError(f"mesh has a face of {largest} corners; limit {MAX_FACE_SIZE}")
    given = [
        name
        for name, v in (("position_bits", position_bits), ("tolerance", tolerance))
        if v is not None
    ]
    if lossless and given:
        raise ValueError(f"lossless=True excludes {given[0]}")
    if len(given) > 1:
        raise ValueError("give position_bits or tolerance, not both")

    flags = 0
    grid = None
    if lossless:
        flags |= FLAG_LOSSLESS
        positions = _float32_positions(mesh)
    else:
        grid = _grid(mesh, position_bits, tolerance)
        if grid.wide:
            flags |= FLAG_GRID_F64
        positions = geometry.quantise(mesh.vertices, grid)

    enc = RangeEncoder()
    io = EncoderIO(enc, mesh.topology)
    trav = traverse(io, mesh.n_vertices, mesh.n_faces, _encoder_bug)
    vertex_order = np.asarray(io.vertex_order, dtype=np.int64)
    face_order = np.asarray(io.face_order, dtype=np.int64)
    rotation = np.asarray(io.rotation, dtype=np.int64)
    plan = geometry.prediction_plan(trav)
    if lossless:
        geometry.encode_lossless(enc, plan, positions[vertex_order])
    else:
        assert grid is not None  # set with the quantised positions above
        geometry.encode_quantised(enc, plan, positions[vertex_order], grid)

    vertex_weights = _stored_weights(mesh.vertex_weights[vertex_order], lossless)
    if np.any(vertex_weights != _default_weight(lossless)):
        flags |= FLAG_VERTEX_WEIGHTS
        geometry.encode_weights(enc, vertex_weights, lossless)
    canon_edges = canonical_edges(trav.faces, mesh.n_vertices)
    original = _edge_lookup(mesh.topology, vertex_order[canon_edges])
    edge_weights = _stored_weights(mesh.edge_weights[original], lossless)
    if np.any(edge_weights != _default_weight(lossless)):
        flags |= FLAG_EDGE_WEIGHTS
        geometry.encode_weights(enc, edge_weights, lossless)

    identity = (
        np.array_equal(vertex_order, np.arange(mesh.n_vertices))
        and np.array_equal(face_order, np.arange(mesh.n_faces))
        and not rotation.any()
    )
    if not reorder and not identity:
        flags |= FLAG_ORDER
        _encode_order(enc, vertex_order, face_order, rotation, trav.faces)
    payload = enc.finish()

    if items:
        flags |= FLAG_METADATA
    out = bytearray(MAGIC)
    out += bytes([VERSION, flags])
    write_varint(out, mesh.n_vertices)
    write_varint(out, mesh.n_faces)
    raw_units = units.encode("utf-8")
    out.append(len(raw_units))
    out += raw_units
    if grid is not None:
        dtype = "<f8" if grid.wide else "<f4"
        out += np.append(grid.origin, grid.step).astype(dtype).tobytes()
        for count in grid.counts.tolist():
            write_varint(out, count)
    if items:
        write_metadata(out, items)
    write_varint(out, len(payload))
    out += payload
    out += zlib.crc32(out).to_bytes(4, "little")
    return bytes(out)


def canonical_order(mesh: LatticeMesh) -> LatticeMesh:
    """The same mesh renumbered the way the codec traverses it (weights carried along).

    Vertices are numbered by first appearance, faces in traversal order, each face rotated to
    start at the corner the traversal entered it by. Encoding a canonical mesh stores no
    permutation; ``canonical_order`` is idempotent. Positions and weights are unchanged.
    """
    io = EncoderIO(RangeEncoder(), mesh.topology)
    trav = traverse(io, mesh.n_vertices, mesh.n_faces, _encoder_bug)
    vertex_order = np.asarray(io.vertex_order, dtype=np.int64)
    offsets, indices = _csr(trav.faces)
    canon = LatticeMesh(
        mesh.vertices[vertex_order], (offsets, indices), mesh.vertex_weights[vertex_order]
    )
    original = _edge_lookup(mesh.topology, vertex_order[canon.edges])
    return canon.with_weights(edge_weights=mesh.edge_weights[original])


def _encoder_bug(reason: str) -> Exception:
    # The encoder walks a validated Topology, so the traversal cannot fail on it.
    raise AssertionError(f"codec traversal failed on a valid mesh: {reason}")


def _check_bits(bits: int) -> int:
    if isinstance(bits, bool) or not isinstance(bits, int | np.integer):
        raise ValueError(f"position_bits={bits!r} must be an int")
    if not MIN_POSITION_BITS <= bits <= MAX_POSITION_BITS:
        raise ValueError(f"position_bits={bits} outside {MIN_POSITION_BITS}..{MAX_POSITION_BITS}")
    return int(bits)


def _float32_positions(mesh: LatticeMesh) -> np.ndarray:
    with np.errstate(over="ignore"):
        x32 = mesh.vertices.astype(np.float32)
    bad = np.flatnonzero(~np.isfinite(x32).all(axis=1))
    if len(bad):
        raise ValueError(
            f"vertex {bad[0]} {mesh.vertices[bad[0]].tolist()} overflows float32 (lossless mode)"
        )
    return x32.astype(np.float64)


def _default_weight(lossless: bool) -> float | int:
    return 1.0 if lossless else geometry.WEIGHT_ONE


def _stored_weights(weights: np.ndarray, lossless: bool) -> np.ndarray:
    if lossless:
        return weights.astype(np.float32).astype(np.float64)
    return geometry.quantise_weights(weights)


def _encode_order(
    enc: RangeEncoder,
    vertex_order: np.ndarray,
    face_order: np.ndarray,
    rotation: np.ndarray,
    faces: list[list[int]],
) -> None:
    for perm in (vertex_order, face_order):
        width = max(1, (len(perm) - 1).bit_length())
        for value in perm.tolist():
            enc.direct(value, width)
    for face, rot in zip(faces, rotation.tolist(), strict=True):
        enc.direct(rot, (len(face) - 1).bit_length())


# -- decoder ------------------------------------------------------------------------------------


def decode(
    data: bytes, *, max_vertices: int = MAX_VERTICES, max_faces: int = MAX_FACES
) -> LatticeMesh:
    """Decode a .lat stream into a LatticeMesh.

    Args:
        data: the stream (bytes, bytearray or memoryview).
        max_vertices, max_faces: reject streams with more elements (at most the format limits
            2,000,000 / 4,000,000). Decoding costs roughly 25 us and 1.5 kB per vertex in
            Python, and a regular mesh can take under a bit per vertex, so a server taking
            uploads should pass its own, lower limits.

    Accepts untrusted input: any malformed, truncated, corrupted or oversized stream raises
    :class:`CodecError` (offset, field, reason) before anything large is allocated, and the
    decoded mesh is validated by LatticeMesh (its errors become CodecError too). Counts that the
    payload cannot hold are refused before decoding starts, and again after the connectivity
    (:mod:`lattice_core.codec.budget`), so the work done is bounded by the bytes present: at
    most about 300 faces and 500 vertices per payload byte, which a forged stream of zeros
    reaches. Valid meshes take far more (a flat grid, the extreme, 0.3 bit per vertex).
    """
    return decode_with_info(data, max_vertices=max_vertices, max_faces=max_faces)[0]


def decode_with_info(
    data: bytes, *, max_vertices: int = MAX_VERTICES, max_faces: int = MAX_FACES
) -> tuple[LatticeMesh, DecodeInfo]:
    """Like :func:`decode`, also returning the stream's :class:`DecodeInfo`."""
    if not 1 <= max_vertices <= MAX_VERTICES or not 1 <= max_faces <= MAX_FACES:
        raise ValueError(
            f"max_vertices={max_vertices} / max_faces={max_faces} outside "
            f"1..{MAX_VERTICES} / 1..{MAX_FACES}"
        )
    if not isinstance(data, bytes | bytearray | memoryview):
        raise CodecError(0, "stream", f"expected bytes, got {type(data).__name__}")
    data = bytes(data)
    r = Reader(data, len(data))
    magic = r.take(4, "magic")
    if magic != MAGIC:
        raise CodecError(0, "magic", f"{magic!r} is not {MAGIC!r} (not a .lat stream)")
    version = r.u8("version")
    if version != VERSION:
        raise CodecError(
            4, "version", f"unsupported version {version}; this decoder reads {VERSION}"
        )
    flags = r.u8("flags")
    if flags & ~_KNOWN_FLAGS:
        raise CodecError(5, "flags", f"reserved bits set in 0x{flags:02x}")
    lossless = bool(flags & FLAG_LOSSLESS)
    wide = bool(flags & FLAG_GRID_F64)
    if lossless and wide:
        raise CodecError(5, "flags", "lossless streams have no grid (GRID_F64 set)")
    n_vertices = r.varint("vertex_count", max_vertices, 1)
    n_faces = r.varint("face_count", max_faces, 1)
    units_at = r.pos
    n_units = r.u8("units_length")
    if n_units > MAX_UNITS_BYTES:
        raise CodecError(units_at, "units_length", f"{n_units} exceeds limit {MAX_UNITS_BYTES}")
    units = r.utf8(n_units, "units")
    grid = None
    if not lossless:
        grid_at = r.pos
        *origin, step = r.floats(4, wide, "grid")
        if not (all(math.isfinite(x) for x in origin) and math.isfinite(step) and step > 0):
            raise CodecError(grid_at, "grid", f"origin {origin} / step {step} not finite and > 0")
        counts = np.array([r.varint("grid_size", geometry.MAX_GRID) for _ in range(3)])
        grid = geometry.Grid(np.array(origin), step, counts, wide)
        with np.errstate(over="ignore"):
            far = grid.origin + counts * step
        if not np.isfinite(far).all():
            raise CodecError(grid_at, "grid", "the grid's far corner overflows")
    metadata = r.metadata() if flags & FLAG_METADATA else {}
    payload_length = r.varint("payload_length", len(data))
    start = r.pos
    end = start + payload_length
    if len(data) < end + 4:
        raise CodecError(
            len(data), "payload", f"stream has {len(data)} bytes, header says {end + 4} (truncated)"
        )
    if len(data) > end + 4:
        raise CodecError(end + 4, "checksum", f"{len(data) - end - 4} unexpected bytes after it")
    stored = int.from_bytes(data[end:], "little")
    computed = zlib.crc32(memoryview(data)[:end])
    if stored != computed:
        raise CodecError(
            end, "checksum", f"crc32 is 0x{computed:08x}, stream says 0x{stored:08x} (corrupted)"
        )
    sections = {
        "vertex_weights": bool(flags & FLAG_VERTEX_WEIGHTS),
        "edge_weights": bool(flags & FLAG_EDGE_WEIGHTS),
        "order": bool(flags & FLAG_ORDER),
    }
    check_room(
        *header_floor(n_vertices, n_faces, **sections),
        payload_length,
        offset=start,
        field="payload_length",
        what=f"{n_vertices} vertices and {n_faces} faces",
    )

    section = ["connectivity"]

    def fail_at(offset: int, reason: str) -> CodecError:
        return CodecError(offset, section[0], reason)

    dec = RangeDecoder(data, start, end, fail_at)

    def fail(reason: str) -> CodecError:
        return CodecError(dec.pos, section[0], reason)

    trav = traverse(DecoderIO(dec, fail), n_vertices, n_faces, fail)
    canon_edges = canonical_edges(trav.faces, n_vertices)
    face_sizes = [len(face) for face in trav.faces]
    check_room(
        *remaining_floor(n_vertices, face_sizes, len(canon_edges), **sections),
        dec.available(),
        offset=dec.pos,
        field="positions",
        what=" + ".join(["positions"] + [name for name, on in sections.items() if on])
        + f" of {n_vertices} vertices and {n_faces} faces",
    )
    plan = geometry.prediction_plan(trav)
    section[0] = "positions"
    if grid is None:
        positions = geometry.decode_lossless(dec, plan, fail)
    else:
        positions = geometry.dequantise(geometry.decode_quantised(dec, plan, grid, fail), grid)
    vertex_weights = np.ones(n_vertices)
    if flags & FLAG_VERTEX_WEIGHTS:
        section[0] = "vertex_weights"
        vertex_weights = geometry.decode_weights(dec, n_vertices, lossless)
    edge_weights = None
    if flags & FLAG_EDGE_WEIGHTS:
        section[0] = "edge_weights"
        edge_weights = geometry.decode_weights(dec, len(canon_edges), lossless)
    offsets, indices = _csr(trav.faces)
    if flags & FLAG_ORDER:
        section[0] = "order"
        vertex_order, face_order, rotation = _decode_order(dec, trav.faces, n_vertices, fail)
        positions, vertex_weights, offsets, indices, canon_edges = _apply_order(
            positions,
            vertex_weights,
            offsets,
            indices,
            canon_edges,
            vertex_order,
            face_order,
            rotation,
        )
    section[0] = "payload"
    dec.check_end()
    try:
        mesh = LatticeMesh(positions, (offsets, indices), vertex_weights)
        if edge_weights is not None:
            weights = np.ones(mesh.n_edges)
            weights[_edge_lookup(mesh.topology, canon_edges)] = edge_weights
            mesh = mesh.with_weights(edge_weights=weights)
    except LatticeMeshError as exc:
        raise CodecError(start, "mesh", f"decoded mesh is invalid: {exc}") from exc
    if grid is None:
        box = np.stack([mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)])
    else:
        box = np.stack([grid.origin, grid.origin + grid.counts * grid.step])
    info = DecodeInfo(
        version=version,
        units=units,
        metadata=metadata,
        lossless=lossless,
        grid_step=None if grid is None else grid.step,
        position_bits=None if grid is None else grid.bits,
        max_position_error=0.0 if grid is None else grid.max_error,
        bounding_box=box,
        payload_bytes=payload_length,
        total_bytes=len(data),
    )
    return mesh, info


def _decode_order(dec: RangeDecoder, faces: list[list[int]], n_vertices: int, fail):
    perms = []
    for name, n in (("vertex", n_vertices), ("face", len(faces))):
        width = max(1, (n - 1).bit_length())
        perm = np.fromiter((dec.direct(width) for _ in range(n)), dtype=np.int64, count=n)
        seen = np.bincount(np.minimum(perm, n), minlength=n + 1)
        if seen[n] or np.any(seen[:n] != 1):
            raise fail(f"{name} order is not a permutation of 0..{n - 1}")
        perms.append(perm)
    rotation = np.zeros(len(faces), dtype=np.int64)
    for d, face in enumerate(faces):
        rot = dec.direct((len(face) - 1).bit_length())
        if rot >= len(face):
            raise fail(f"face {d}: rotation {rot} >= face size {len(face)}")
        rotation[d] = rot
    return perms[0], perms[1], rotation


def _apply_order(
    positions, vertex_weights, offsets, indices, edges, vertex_order, face_order, rotation
):
    """Move canonical arrays into the order the encoder was given."""
    out_positions = np.empty_like(positions)
    out_positions[vertex_order] = positions
    out_weights = np.empty_like(vertex_weights)
    out_weights[vertex_order] = vertex_weights
    sizes = np.diff(offsets)
    out_sizes = np.empty_like(sizes)
    out_sizes[face_order] = sizes
    out_offsets = np.zeros_like(offsets)
    np.cumsum(out_sizes, out=out_offsets[1:])
    face_of = np.repeat(np.arange(len(sizes)), sizes)
    corner = np.arange(len(indices)) - offsets[face_of]
    target = out_offsets[face_order[face_of]] + (corner + rotation[face_of]) % sizes[face_of]
    out_indices = np.empty_like(indices)
    out_indices[target] = vertex_order[indices]
    return out_positions, out_weights, out_offsets, out_indices, vertex_order[edges]


# -- shared helpers -----------------------------------------------------------------------------


def _csr(faces: list[list[int]]) -> tuple[np.ndarray, np.ndarray]:
    sizes = np.fromiter((len(f) for f in faces), dtype=np.int64, count=len(faces))
    offsets = np.zeros(len(faces) + 1, dtype=np.int64)
    np.cumsum(sizes, out=offsets[1:])
    indices = np.fromiter((v for f in faces for v in f), dtype=np.int64, count=int(offsets[-1]))
    return offsets, indices


def canonical_edges(faces: list[list[int]], n_vertices: int) -> np.ndarray:
    """(E, 2) undirected edges (a < b) of ``faces``, sorted: the order of LatticeMesh.edges."""
    offsets, indices = _csr(faces)
    nxt = np.arange(1, len(indices) + 1)
    nxt[offsets[1:] - 1] = offsets[:-1]
    src, dst = indices, indices[nxt]
    keys = np.unique(np.minimum(src, dst) * n_vertices + np.maximum(src, dst))
    return np.stack([keys // n_vertices, keys % n_vertices], axis=1)


def _edge_lookup(topology: Topology, pairs: np.ndarray) -> np.ndarray:
    """Indices into topology.edges of the undirected vertex pairs (all must exist)."""
    n = topology.n_vertices
    keys = topology.edges[:, 0] * n + topology.edges[:, 1]
    wanted = np.minimum(pairs[:, 0], pairs[:, 1]) * n + np.maximum(pairs[:, 0], pairs[:, 1])
    pos = np.minimum(np.searchsorted(keys, wanted), len(keys) - 1)
    if np.any(keys[pos] != wanted):
        raise LatticeMeshError("edge weights refer to pairs that are not edges of the mesh")
    return pos


# -- files --------------------------------------------------------------------------------------


def save(mesh: LatticeMesh, path: str | os.PathLike, **options) -> Path:
    """Encode ``mesh`` (options as :func:`encode`) and write it to ``path`` atomically."""
    return atomic_write(path, encode(mesh, **options))


def load_lat(path: str | os.PathLike) -> LatticeMesh:
    """Read and decode a .lat file; CodecError for bad content, OSError for file errors."""
    return decode(Path(path).read_bytes())
