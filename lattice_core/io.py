"""Mesh files: polygon meshes in as :class:`LatticeMesh` (faces kept, never triangulated), and
tessellated triangle meshes out.

Readers keep the file's vertices and faces exactly as written: nothing is merged, reordered or
split, so a quad control mesh stays a quad control mesh. Formats, by extension:

- ``.obj``: ``v`` and ``f`` statements (``f 1/2/3 ...``, negative relative indices); texture
  coordinates, normals, groups and materials are ignored.
- ``.off``: ASCII OFF (also COFF/NOFF/STOFF variants; extra per-vertex or per-face values ignored).
- ``.ply``: ASCII and binary (little/big endian) with a ``vertex_indices`` list property.
- ``.vtk`` (legacy), ``.vtp``, ``.vtu``, ``.stl``: through VTK; polygon cells are kept as
  polygons, volumetric grids give their boundary surface. STL has no shared vertices, so VTK's
  STL reader merges coincident points (the only way to get connectivity from that format).

Every failure is a :class:`MeshFileError` naming the file, the line (or byte offset) and what is
wrong; connectivity problems found by :class:`LatticeMesh` are re-raised with the file name.
"""

from __future__ import annotations

import os
import re
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from lattice_core.atomic import atomic_write
from lattice_core.errors import LatticeMeshError, MeshFileError
from lattice_core.mesh import LatticeMesh

__all__ = [
    "MESH_EXTENSIONS",
    "TRIANGLE_EXTENSIONS",
    "MeshFileError",
    "read_mesh",
    "write_triangles",
]


class TriangleMeshLike(Protocol):
    """Anything with (N, 3) ``vertices`` and (T, 3) ``faces``; ``normals`` (N, 3) is optional."""

    @property
    def vertices(self) -> np.ndarray: ...

    @property
    def faces(self) -> np.ndarray: ...


Csr = tuple[np.ndarray, np.ndarray]


# -- public API ---------------------------------------------------------------------------------


def read_mesh(path: str | os.PathLike, *, fix_orientation: bool = False) -> LatticeMesh:
    """Read a polygon mesh file as a LatticeMesh with default weights (all 1).

    Args:
        path: file whose extension picks the format (see :data:`MESH_EXTENSIONS`).
        fix_orientation: re-orient inconsistently oriented faces instead of rejecting the file.

    Raises:
        MeshFileError (a LatticeMeshError) for an unknown extension, a truncated or garbled
        file, or connectivity LatticeMesh rejects; OSError if the file cannot be opened.
        Accepts untrusted input.
    """
    path = Path(path)
    reader = _READERS.get(path.suffix.lower())
    if reader is None:
        known = ", ".join(sorted(_READERS))
        raise MeshFileError(path, f"unknown mesh file extension {path.suffix!r}; expected {known}")
    vertices, csr = reader(path)
    try:
        return LatticeMesh(vertices, csr, fix_orientation=fix_orientation)
    except MeshFileError:
        raise
    except LatticeMeshError as exc:
        raise MeshFileError(path, str(exc)) from exc


def write_triangles(tri_mesh: TriangleMeshLike, path: str | os.PathLike) -> Path:
    """Write a triangle mesh (e.g. ``surface.tessellate(n)``) to ``path``; returns the path.

    Format by extension (:data:`TRIANGLE_EXTENSIONS`): ``.ply`` binary little endian (float32
    positions and normals), ``.obj`` (with ``vn`` when normals are given), ``.stl`` binary
    (facet normals from the geometry), ``.off``. Written with
    :func:`~lattice_core.atomic.atomic_write`, so a failure never leaves a partial file behind.

    Raises:
        MeshFileError for an unknown extension or invalid arrays (shape, NaN, index range);
        OSError if the file cannot be written.
    """
    path = Path(path)
    writer = _WRITERS.get(path.suffix.lower())
    if writer is None:
        known = ", ".join(sorted(_WRITERS))
        raise MeshFileError(path, f"cannot write {path.suffix!r} files; expected {known}")
    vertices, faces, normals = _check_triangles(tri_mesh, path)
    return atomic_write(path, lambda fh: writer(fh, vertices, faces, normals))


# -- helpers shared by the text readers ---------------------------------------------------------


def _read_text(path: Path) -> str:
    return path.read_bytes().decode("utf-8", errors="replace")


def _strip_comment(line: str) -> str:
    cut = line.find("#")
    return line if cut < 0 else line[:cut]


def _floats(path: Path, rows: list[list[str]], lines: list[int], what: str) -> np.ndarray:
    """(len(rows), 3) float64 from the first three tokens of each row (rows have >= 3)."""
    try:
        values = np.array([row[:3] for row in rows], dtype=np.float64)
    except ValueError:
        values = None
    if values is None:
        for row, line in zip(rows, lines, strict=True):
            try:
                [float(t) for t in row[:3]]
            except ValueError:
                raise MeshFileError(
                    path, f"{what} has a non-numeric coordinate {row[:3]}", line
                ) from None
        raise MeshFileError(path, f"{what} coordinates are not numeric")
    bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
    if len(bad):
        raise MeshFileError(
            path, f"{what} has a non-finite coordinate {values[bad[0]].tolist()}", lines[bad[0]]
        )
    return values


def _ints(path: Path, tokens: list[str], token_lines: np.ndarray, what: str) -> np.ndarray:
    """int64 array from integer tokens; ``token_lines`` gives each token's line for errors."""
    try:
        return np.array(tokens, dtype=np.int64) if tokens else np.zeros(0, np.int64)
    except (ValueError, OverflowError):
        pass
    for tok, line in zip(tokens, token_lines.tolist(), strict=True):
        try:
            int(tok)
        except ValueError:
            raise MeshFileError(path, f"{what} {tok!r} is not an integer", line) from None
    raise MeshFileError(path, f"{what}s do not fit in 64 bits")


def _check_face_indices(
    path: Path, indices: np.ndarray, token_lines: np.ndarray, n_vertices: int
) -> None:
    bad = np.flatnonzero((indices < 0) | (indices >= n_vertices))
    if len(bad):
        raise MeshFileError(
            path,
            f"face refers to vertex {indices[bad[0]]}, outside 0..{n_vertices - 1} (0-based)",
            int(token_lines[bad[0]]),
        )


def _csr(sizes: list[int], indices: np.ndarray) -> Csr:
    offsets = np.zeros(len(sizes) + 1, dtype=np.int64)
    np.cumsum(sizes, out=offsets[1:])
    return offsets, indices


# -- OBJ ----------------------------------------------------------------------------------------

# Statements that carry nothing a polygon control mesh needs.
_OBJ_IGNORED = frozenset(
    {"vt", "vn", "vp", "g", "o", "s", "l", "p", "mtllib", "usemtl", "usemap", "maplib", "mg"}
    | {"lod", "bevel", "c_interp", "d_interp", "shadow_obj", "trace_obj"}
)


def _read_obj(path: Path) -> tuple[np.ndarray, Csr]:
    vert_rows: list[list[str]] = []
    vert_lines: list[int] = []
    face_tokens: list[str] = []
    face_sizes: list[int] = []
    face_lines: list[int] = []
    face_base: list[int] = []  # vertices defined before the face, for negative indices
    for lineno, line in enumerate(_read_text(path).splitlines(), 1):
        parts = _strip_comment(line).split()
        if not parts:
            continue
        key = parts[0]
        if key == "v":
            if len(parts) < 4:
                raise MeshFileError(
                    path, f"vertex needs 3 coordinates, got {len(parts) - 1}", lineno
                )
            vert_rows.append(parts[1:4])
            vert_lines.append(lineno)
        elif key == "f":
            if len(parts) < 4:
                raise MeshFileError(
                    path, f"face has {len(parts) - 1} vertices; faces need >= 3", lineno
                )
            face_tokens.extend(p.split("/", 1)[0] for p in parts[1:])
            face_sizes.append(len(parts) - 1)
            face_lines.append(lineno)
            face_base.append(len(vert_rows))
        elif key not in _OBJ_IGNORED:
            raise MeshFileError(path, f"unknown or unsupported OBJ statement {key[:20]!r}", lineno)
    if not vert_rows:
        raise MeshFileError(path, "no vertices ('v' lines)")
    if not face_sizes:
        raise MeshFileError(path, "no faces ('f' lines)")
    vertices = _floats(path, vert_rows, vert_lines, "vertex")
    token_lines = np.repeat(np.asarray(face_lines), face_sizes)
    raw = _ints(path, face_tokens, token_lines, "face index")
    zero = np.flatnonzero(raw == 0)
    if len(zero):
        raise MeshFileError(
            path, "face index 0 is invalid (OBJ indices start at 1)", int(token_lines[zero[0]])
        )
    base = np.repeat(np.asarray(face_base, dtype=np.int64), face_sizes)
    indices = np.where(raw > 0, raw - 1, base + raw)
    _check_face_indices(path, indices, token_lines, len(vertices))
    return vertices, _csr(face_sizes, indices)


# -- OFF ----------------------------------------------------------------------------------------

_OFF_KEYWORD = re.compile(r"(ST)?C?N?(4)?(n)?OFF")


def _read_off(path: Path) -> tuple[np.ndarray, Csr]:
    lines = [
        (lineno, parts)
        for lineno, raw in enumerate(_read_text(path).splitlines(), 1)
        if (parts := _strip_comment(raw).split())
    ]
    if not lines:
        raise MeshFileError(path, "file is empty")
    lineno, head = lines[0]
    match = _OFF_KEYWORD.fullmatch(head[0])
    if match is None:
        raise MeshFileError(path, f"expected an OFF header, got {head[0][:20]!r}", lineno)
    if match.group(2) or match.group(3):
        raise MeshFileError(path, f"{head[0]} (not 3-D) is not supported", lineno)
    rest = head[1:]
    if rest and rest[0] == "BINARY":
        raise MeshFileError(path, "binary OFF is not supported", lineno)
    cursor = 1
    if not rest:
        if len(lines) < 2:
            raise MeshFileError(path, "file ends before the vertex/face counts", lineno)
        lineno, rest = lines[1]
        cursor = 2
    if len(rest) < 2:
        raise MeshFileError(path, f"expected 'V F E' counts, got {rest}", lineno)
    try:
        n_vertices, n_faces = int(rest[0]), int(rest[1])
    except ValueError:
        raise MeshFileError(path, f"counts {rest[:3]} are not integers", lineno) from None
    if n_vertices < 1 or n_faces < 1:
        raise MeshFileError(
            path, f"needs at least one vertex and face, got V={n_vertices}, F={n_faces}", lineno
        )

    vert = lines[cursor : cursor + n_vertices]
    if len(vert) < n_vertices:
        raise MeshFileError(
            path, f"file ends after {len(vert)} of {n_vertices} vertices", lines[-1][0]
        )
    short = [ln for ln, parts in vert if len(parts) < 3]
    if short:
        raise MeshFileError(path, "vertex needs 3 coordinates", short[0])
    vertices = _floats(path, [p for _, p in vert], [ln for ln, _ in vert], "vertex")

    face_lines_parts = lines[cursor + n_vertices : cursor + n_vertices + n_faces]
    if len(face_lines_parts) < n_faces:
        raise MeshFileError(
            path, f"file ends after {len(face_lines_parts)} of {n_faces} faces", lines[-1][0]
        )
    tokens: list[str] = []
    sizes: list[int] = []
    face_lines: list[int] = []
    for ln, parts in face_lines_parts:
        try:
            size = int(parts[0])
        except ValueError:
            raise MeshFileError(path, f"face size {parts[0]!r} is not an integer", ln) from None
        if size < 3:
            raise MeshFileError(path, f"face has {size} vertices; faces need >= 3", ln)
        if len(parts) < 1 + size:
            raise MeshFileError(
                path, f"face declares {size} vertices but lists {len(parts) - 1}", ln
            )
        tokens.extend(parts[1 : 1 + size])
        sizes.append(size)
        face_lines.append(ln)
    token_lines = np.repeat(np.asarray(face_lines), sizes)
    indices = _ints(path, tokens, token_lines, "face index")
    _check_face_indices(path, indices, token_lines, n_vertices)
    return vertices, _csr(sizes, indices)


# -- PLY ----------------------------------------------------------------------------------------

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
_PLY_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
_PLY_FACE_LISTS = ("vertex_indices", "vertex_index")


@dataclass(slots=True)
class _PlyProperty:
    name: str
    type: str  # numpy type code without byte order, e.g. "f4"
    count_type: str | None = None  # set for list properties


@dataclass(slots=True, eq=False)
class _PlyElement:
    name: str
    count: int
    line: int
    props: list[_PlyProperty] = field(default_factory=list)


def _ply_type(path: Path, name: str, line: int) -> str:
    try:
        return _PLY_TYPES[name]
    except KeyError:
        raise MeshFileError(path, f"unknown PLY property type {name!r}", line) from None


def _read_ply_header(path: Path, data: bytes) -> tuple[str | None, list[_PlyElement], int, int]:
    """Parse the header: (byte order or None for ascii, elements, body offset, header lines)."""
    if not data.startswith(b"ply"):
        raise MeshFileError(path, "not a PLY file (does not start with 'ply')", 1)
    end = re.search(rb"^end_header[ \t]*(\r?\n|\Z)", data, re.MULTILINE)
    if end is None:
        raise MeshFileError(path, "PLY header has no 'end_header' line")
    header = data[: end.start()].decode("ascii", errors="replace").splitlines()
    order: str | None = None
    have_format = False
    elements: list[_PlyElement] = []
    for lineno, text in enumerate(header[1:], 2):
        parts = text.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        key = parts[0]
        if key == "format":
            if len(parts) != 3 or parts[1] not in _PLY_FORMATS:
                raise MeshFileError(path, f"unknown PLY format line {text.strip()!r}", lineno)
            order, have_format = _PLY_FORMATS[parts[1]], True
        elif key == "element":
            if len(parts) != 3 or not parts[2].isdigit():
                raise MeshFileError(path, f"bad element line {text.strip()!r}", lineno)
            elements.append(_PlyElement(parts[1], int(parts[2]), lineno))
        elif key == "property":
            if not elements:
                raise MeshFileError(path, "property before any element", lineno)
            if len(parts) == 5 and parts[1] == "list":
                count_type = _ply_type(path, parts[2], lineno)
                if count_type[0] == "f":
                    raise MeshFileError(path, "list count type must be an integer", lineno)
                prop = _PlyProperty(parts[4], _ply_type(path, parts[3], lineno), count_type)
            elif len(parts) == 3:
                prop = _PlyProperty(parts[2], _ply_type(path, parts[1], lineno))
            else:
                raise MeshFileError(path, f"bad property line {text.strip()!r}", lineno)
            elements[-1].props.append(prop)
        else:
            raise MeshFileError(path, f"unknown PLY header line {text.strip()[:40]!r}", lineno)
    if not have_format:
        raise MeshFileError(path, "PLY header has no 'format' line")
    return order, elements, end.end(), len(header) + 1


def _ply_targets(path: Path, elements: list[_PlyElement]) -> tuple[_PlyElement, _PlyElement]:
    by_name = {e.name: e for e in elements}
    vertex, face = by_name.get("vertex"), by_name.get("face")
    if vertex is None or face is None:
        raise MeshFileError(path, "PLY file needs 'vertex' and 'face' elements")
    names = [p.name for p in vertex.props]
    for axis in "xyz":
        if axis not in names:
            raise MeshFileError(path, f"vertex element has no '{axis}' property", vertex.line)
        if vertex.props[names.index(axis)].count_type is not None:
            raise MeshFileError(path, f"vertex property '{axis}' is a list", vertex.line)
    lists = [p for p in face.props if p.name in _PLY_FACE_LISTS and p.count_type is not None]
    if not lists:
        raise MeshFileError(path, "face element has no 'vertex_indices' list", face.line)
    if lists[0].type[0] == "f":
        raise MeshFileError(path, f"face list '{lists[0].name}' holds floats", face.line)
    if vertex.count < 1 or face.count < 1:
        raise MeshFileError(path, "PLY file needs at least one vertex and one face")
    return vertex, face


def _read_ply(path: Path) -> tuple[np.ndarray, Csr]:
    data = path.read_bytes()
    order, elements, body, header_lines = _read_ply_header(path, data)
    vertex, face = _ply_targets(path, elements)
    if order is None:
        columns = _ply_ascii_body(path, data[body:], elements, header_lines, (vertex, face))
    else:
        columns = _ply_binary_body(path, data, body, order, elements, (vertex, face))
    vertices = np.stack([columns["vertex", axis] for axis in "xyz"], axis=1).astype(np.float64)
    bad = np.flatnonzero(~np.isfinite(vertices).all(axis=1))
    if len(bad):
        raise MeshFileError(path, f"vertex {bad[0]} is not finite: {vertices[bad[0]].tolist()}")
    list_name = next(p.name for p in face.props if p.name in _PLY_FACE_LISTS and p.count_type)
    sizes, indices = columns["face", list_name]
    small = np.flatnonzero(sizes < 3)
    if len(small):
        raise MeshFileError(
            path, f"face {small[0]} has {sizes[small[0]]} vertices; faces need >= 3"
        )
    offsets = np.zeros(len(sizes) + 1, dtype=np.int64)
    np.cumsum(sizes, out=offsets[1:])
    indices = indices.astype(np.int64)
    bad = np.flatnonzero((indices < 0) | (indices >= len(vertices)))
    if len(bad):
        f = int(np.searchsorted(offsets, bad[0], side="right") - 1)
        raise MeshFileError(
            path, f"face {f} refers to vertex {indices[bad[0]]}, outside 0..{len(vertices) - 1}"
        )
    return vertices, (offsets, indices)


def _ply_ascii_body(
    path: Path,
    body: bytes,
    elements: list[_PlyElement],
    header_lines: int,
    wanted: tuple[_PlyElement, ...],
) -> dict[tuple[str, str], Any]:
    rows = [
        (lineno, parts)
        for lineno, raw in enumerate(body.decode("utf-8", errors="replace").splitlines(), 1)
        if (parts := raw.split())
    ]
    columns: dict[tuple[str, str], Any] = {}
    cursor = 0
    for element in elements:
        chunk = rows[cursor : cursor + element.count]
        cursor += element.count
        if len(chunk) < element.count:
            last = header_lines + (rows[-1][0] if rows else 0)
            raise MeshFileError(
                path, f"file ends after {len(chunk)} of {element.count} '{element.name}' rows", last
            )
        if element not in wanted:
            continue
        if all(p.count_type is None for p in element.props):
            n_props = len(element.props)
            short = [ln for ln, parts in chunk if len(parts) != n_props]
            if short:
                raise MeshFileError(
                    path, f"'{element.name}' row needs {n_props} values", header_lines + short[0]
                )
            try:
                table = np.array([p for _, p in chunk], dtype=np.float64)
            except ValueError:
                raise MeshFileError(
                    path,
                    f"'{element.name}' rows hold non-numeric values",
                    header_lines + chunk[0][0],
                ) from None
            for i, prop in enumerate(element.props):
                columns[element.name, prop.name] = table[:, i]
            continue
        lists: dict[str, tuple[list[int], list[str]]] = {
            p.name: ([], []) for p in element.props if p.count_type is not None
        }
        for ln, parts in chunk:
            pos = 0
            for prop in element.props:
                if prop.count_type is None:
                    pos += 1
                    continue
                try:
                    k = int(parts[pos])
                except (ValueError, IndexError):
                    raise MeshFileError(
                        path,
                        f"'{element.name}' row is missing the '{prop.name}' count",
                        header_lines + ln,
                    ) from None
                sizes, items = lists[prop.name]
                sizes.append(k)
                items.extend(parts[pos + 1 : pos + 1 + k])
                pos += 1 + k
            if pos != len(parts):
                raise MeshFileError(
                    path,
                    f"'{element.name}' row has {len(parts)} values, its properties need {pos}",
                    header_lines + ln,
                )
        for name, (sizes, items) in lists.items():
            token_lines = header_lines + np.repeat([ln for ln, _ in chunk], sizes)
            columns[element.name, name] = (
                np.asarray(sizes, dtype=np.int64),
                _ints(path, items, token_lines, f"'{element.name}' {name} value"),
            )
    return columns


def _ply_binary_body(
    path: Path,
    data: bytes,
    offset: int,
    order: str,
    elements: list[_PlyElement],
    wanted: tuple[_PlyElement, ...],
) -> dict[tuple[str, str], Any]:
    columns: dict[tuple[str, str], Any] = {}
    for element in elements:
        if all(p.count_type is None for p in element.props):
            dtype = np.dtype([(f"p{i}", order + p.type) for i, p in enumerate(element.props)])
            need = dtype.itemsize * element.count
            if offset + need > len(data):
                raise MeshFileError(
                    path,
                    f"file ends inside element '{element.name}' (needs "
                    f"{need} bytes at byte {offset}, {len(data) - offset} left)",
                )
            table = np.frombuffer(data, dtype=dtype, count=element.count, offset=offset)
            offset += need
            if element in wanted:
                for i, prop in enumerate(element.props):
                    columns[element.name, prop.name] = table[f"p{i}"]
            continue
        offset, lists = _ply_binary_lists(path, data, offset, order, element)
        if element in wanted:
            for name, value in lists.items():
                columns[element.name, name] = value
    return columns


def _ply_binary_lists(
    path: Path, data: bytes, offset: int, order: str, element: _PlyElement
) -> tuple[int, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Rows of an element with list properties: (offset after it, {list name: (sizes, items)})."""
    if element.count == 0:
        empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
        return offset, {p.name: empty for p in element.props if p.count_type is not None}
    # Fast path: when every row repeats the first row's list lengths (all triangles, all quads)
    # the element is a fixed-size record and numpy reads it in one go.
    fields: list[tuple[Any, ...]] = []
    pos = offset
    for i, prop in enumerate(element.props):
        if prop.count_type is None:
            fields.append((f"p{i}", order + prop.type))
            pos += np.dtype(prop.type).itemsize
            continue
        count_dtype = np.dtype(order + prop.count_type)
        if pos + count_dtype.itemsize > len(data):
            raise MeshFileError(
                path, f"file ends inside element '{element.name}' row 0 (byte {pos})"
            )
        k = int(np.frombuffer(data, count_dtype, 1, pos)[0])
        if k < 0:
            raise MeshFileError(path, f"'{element.name}' row 0 has list length {k} (byte {pos})")
        fields.append((f"n{i}", count_dtype))
        fields.append((f"p{i}", order + prop.type, (k,)))
        pos += count_dtype.itemsize + k * np.dtype(prop.type).itemsize
    record = np.dtype(fields)
    if offset + record.itemsize * element.count <= len(data):
        table = np.frombuffer(data, dtype=record, count=element.count, offset=offset)
        list_ids = [i for i, p in enumerate(element.props) if p.count_type is not None]
        first = [table[f"n{i}"][0] for i in list_ids]
        if all(np.all(table[f"n{i}"] == k) for i, k in zip(list_ids, first, strict=True)):
            lists = {
                element.props[i].name: (
                    np.full(element.count, int(k), dtype=np.int64),
                    table[f"p{i}"].reshape(-1),
                )
                for i, k in zip(list_ids, first, strict=True)
            }
            return offset + record.itemsize * element.count, lists
    return _ply_binary_lists_slow(path, data, offset, order, element)


def _ply_binary_lists_slow(
    path: Path, data: bytes, offset: int, order: str, element: _PlyElement
) -> tuple[int, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Row-by-row reading for lists of varying length (mixed polygon meshes, usually small)."""
    plan: list[tuple[struct.Struct | None, np.dtype, int, str]] = []
    for prop in element.props:
        if prop.count_type is None:
            plan.append((None, np.dtype(prop.type), np.dtype(prop.type).itemsize, prop.name))
        else:
            code = order + np.dtype(prop.count_type).char
            plan.append((struct.Struct(code), np.dtype(order + prop.type), 0, prop.name))
    sizes: dict[str, list[int]] = {p.name: [] for p in element.props if p.count_type}
    starts: dict[str, list[int]] = {name: [] for name in sizes}
    size_of = len(data)
    pos = offset
    for row in range(element.count):
        for counter, item, fixed, name in plan:
            if counter is None:
                pos += fixed
                continue
            if pos + counter.size > size_of:
                raise MeshFileError(
                    path, f"file ends inside element '{element.name}' row {row} (byte {pos})"
                )
            (k,) = counter.unpack_from(data, pos)
            if k < 0:
                raise MeshFileError(
                    path, f"'{element.name}' row {row} has list length {k} (byte {pos})"
                )
            pos += counter.size
            sizes[name].append(k)
            starts[name].append(pos)
            pos += k * item.itemsize
        if pos > size_of:
            raise MeshFileError(
                path, f"file ends inside element '{element.name}' row {row} (byte {size_of})"
            )
    lists: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for counter, item, _, name in plan:
        if counter is None:
            continue
        k = np.asarray(sizes[name], dtype=np.int64)
        start = np.asarray(starts[name], dtype=np.int64)
        # Byte offsets of every list item, gathered without a per-row Python loop.
        row_of = np.repeat(np.arange(len(k)), k)
        within = np.arange(int(k.sum())) - np.repeat(np.cumsum(k) - k, k)
        byte = start[row_of] + within * item.itemsize
        raw = np.frombuffer(data, dtype=np.uint8)
        gathered = raw[byte[:, None] + np.arange(item.itemsize)].reshape(-1)
        lists[name] = (k, np.frombuffer(gathered.tobytes(), dtype=item))
    return pos, lists


# -- VTK family ---------------------------------------------------------------------------------


def _vtk_reader(suffix: str):
    from vtkmodules.vtkIOGeometry import vtkSTLReader
    from vtkmodules.vtkIOLegacy import vtkDataSetReader
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader, vtkXMLUnstructuredGridReader

    return {
        ".vtk": vtkDataSetReader,
        ".vtp": vtkXMLPolyDataReader,
        ".vtu": vtkXMLUnstructuredGridReader,
        ".stl": vtkSTLReader,
    }[suffix]()


def _read_vtk(path: Path) -> tuple[np.ndarray, Csr]:
    import pyvista as pv
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkCommonCore import vtkLogger
    from vtkmodules.vtkFiltersGeometry import vtkDataSetSurfaceFilter

    if not path.is_file():
        # VTK readers only log a missing file; report it the way open() would.
        raise FileNotFoundError(2, "No such file or directory", str(path))
    reader = _vtk_reader(path.suffix.lower())
    reader.SetFileName(str(path))
    # VTK reports problems through its logger and output window, not exceptions: collect them
    # and keep them off stderr while reading.
    cutoff = vtkLogger.GetCurrentVerbosityCutoff()
    with pv.VtkErrorCatcher(send_to_logging=False) as catcher:
        vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_OFF)
        try:
            reader.Update()
        finally:
            vtkLogger.SetStderrVerbosity(cutoff)
    errors = [e.alert for e in catcher.events if e.kind == "ERROR"]
    if errors:
        raise MeshFileError(path, f"VTK could not read it: {errors[0]}")
    data = reader.GetOutputDataObject(0)
    if data is None or data.GetNumberOfPoints() == 0:
        raise MeshFileError(path, "no points read")
    if not data.IsA("vtkPolyData"):
        surface = vtkDataSetSurfaceFilter()
        surface.SetInputData(data)
        surface.Update()
        data = surface.GetOutput()
    if data.GetNumberOfStrips():
        raise MeshFileError(
            path, f"{data.GetNumberOfStrips()} triangle strips; only polygon cells are supported"
        )
    polys = data.GetPolys()
    if polys.GetNumberOfCells() == 0:
        raise MeshFileError(path, "no polygon cells")
    vertices = vtk_to_numpy(data.GetPoints().GetData()).astype(np.float64)
    bad = np.flatnonzero(~np.isfinite(vertices).all(axis=1))
    if len(bad):
        raise MeshFileError(path, f"point {bad[0]} is not finite: {vertices[bad[0]].tolist()}")
    offsets = vtk_to_numpy(polys.GetOffsetsArray()).astype(np.int64)
    indices = vtk_to_numpy(polys.GetConnectivityArray()).astype(np.int64)
    return vertices, (offsets, indices)


_READERS: dict[str, Callable[[Path], tuple[np.ndarray, Csr]]] = {
    ".obj": _read_obj,
    ".off": _read_off,
    ".ply": _read_ply,
    ".vtk": _read_vtk,
    ".vtp": _read_vtk,
    ".vtu": _read_vtk,
    ".stl": _read_vtk,
}
MESH_EXTENSIONS = tuple(sorted(_READERS))


# -- triangle writers ---------------------------------------------------------------------------


def _check_triangles(tri_mesh: TriangleMeshLike, path: Path):
    vertices = np.asarray(tri_mesh.vertices, dtype=np.float64)
    faces = np.asarray(tri_mesh.faces)
    normals = getattr(tri_mesh, "normals", None)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise MeshFileError(path, f"vertices must have shape (N, 3), N >= 1, got {vertices.shape}")
    if not np.isfinite(vertices).all():
        raise MeshFileError(path, "vertices contain NaN or inf")
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise MeshFileError(
            path, f"faces must be an (T, 3) integer array, got {faces.shape} {faces.dtype}"
        )
    faces = faces.astype(np.int64)
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise MeshFileError(path, f"face indices outside 0..{len(vertices) - 1}")
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
        if normals.shape != vertices.shape:
            raise MeshFileError(
                path, f"normals must have shape {vertices.shape}, got {normals.shape}"
            )
    return vertices, faces, normals


def _write_ply(fh, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None) -> None:
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    table = np.empty(len(vertices), dtype=fields)
    for i, axis in enumerate("xyz"):
        table[axis] = vertices[:, i]
        if normals is not None:
            table["n" + axis] = normals[:, i]
    props = "".join(f"property float {name}\n" for name, _ in fields)
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment lattice-session tessellation\n"
        f"element vertex {len(vertices)}\n{props}"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    tris = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    tris["n"] = 3
    tris["v"] = faces
    fh.write(header.encode("ascii"))
    fh.write(table.tobytes())
    fh.write(tris.tobytes())


def _write_obj(fh, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None) -> None:
    fh.write(b"# lattice-session tessellation\n")
    np.savetxt(fh, vertices, fmt="v %.9g %.9g %.9g")
    one = faces + 1
    if normals is not None:
        np.savetxt(fh, normals, fmt="vn %.6g %.6g %.6g")
        np.savetxt(fh, np.repeat(one, 2, axis=1), fmt="f %d//%d %d//%d %d//%d")
    else:
        np.savetxt(fh, one, fmt="f %d %d %d")


def _write_stl(fh, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None) -> None:
    corners = vertices[faces]
    facet = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    length = np.linalg.norm(facet, axis=1, keepdims=True)
    facet = np.divide(facet, length, out=np.zeros_like(facet), where=length > 0)
    records = np.zeros(len(faces), dtype=[("n", "<f4", (3,)), ("v", "<f4", (3, 3)), ("a", "<u2")])
    records["n"] = facet
    records["v"] = corners
    fh.write(b"lattice-session tessellation".ljust(80, b" "))
    fh.write(struct.pack("<I", len(faces)))
    fh.write(records.tobytes())


def _write_off(fh, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None) -> None:
    fh.write(f"OFF\n{len(vertices)} {len(faces)} 0\n".encode("ascii"))
    np.savetxt(fh, vertices, fmt="%.9g %.9g %.9g")
    np.savetxt(fh, faces, fmt="3 %d %d %d")


_WRITERS = {".ply": _write_ply, ".obj": _write_obj, ".stl": _write_stl, ".off": _write_off}
TRIANGLE_EXTENSIONS = tuple(sorted(_WRITERS))
