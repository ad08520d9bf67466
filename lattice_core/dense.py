"""Dense triangle meshes in: one reader, :func:`read_dense`, for every scan, segmentation or
exported surface that is to be converted, from a file or from uploaded bytes alike.

The reader returns the file's triangles as raw arrays, nothing merged, repaired or reordered
(polygons are split into fans): :func:`lattice_core.clean.clean_mesh` does the repairs, the same
for every input. STL, OBJ, PLY and OFF are read with trimesh (``process=False``), the VTK formats
with pyvista. :func:`check_dense` is the input check the converter applies to arrays from any
source, so a caller that builds its arrays itself gets the same refusals.
"""

from __future__ import annotations

import io
import os
import tempfile
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from lattice_core.errors import LatticeMeshError

#: Formats :func:`read_dense` reads, by extension (without the dot).
DENSE_FORMATS = ("stl", "obj", "ply", "off", "vtk", "vtp", "vtu")
DENSE_EXTENSIONS = tuple(f".{fmt}" for fmt in DENSE_FORMATS)
_VTK_FORMATS = ("vtk", "vtp", "vtu")
#: Largest coordinate magnitude accepted (model units). Far beyond any anatomy in any unit
#: (a kilometre in micrometres is 1e9), and small enough that squared distances, quadrics and
#: the codec's float32 bounding box stay finite and accurate.
MAX_COORDINATE = 1e9


class DenseMesh(NamedTuple):
    """Raw triangles of a dense mesh: ``vertices`` (V, 3) float64, ``faces`` (F, 3) int64."""

    vertices: np.ndarray
    faces: np.ndarray


def read_dense(
    source: str | os.PathLike | bytes | bytearray | memoryview,
    fmt: str | None = None,
    *,
    name: str | None = None,
) -> DenseMesh:
    """Read a dense triangle mesh from a file or from its bytes.

    Args:
        source: a path, or the file's bytes (for example an upload; untrusted).
        fmt: format, one of :data:`DENSE_FORMATS` (a leading dot and upper case are accepted);
            default the path's extension; required with bytes.
        name: how error messages name the input; default the path, or ``"<FMT> data"``.

    Returns:
        :class:`DenseMesh` with the file's vertices and triangles as written (polygons fanned).

    Raises:
        LatticeMeshError naming the input for an unknown format, an unreadable or garbled file,
        a file without triangles, a face index outside the vertices, or a coordinate that is not
        finite or exceeds :data:`MAX_COORDINATE` in magnitude; OSError if a path cannot be
        opened. Accepts untrusted input: the parsers' output is bounded by the input's size.
    """
    if isinstance(source, bytes | bytearray | memoryview):
        if fmt is None:
            raise LatticeMeshError(
                f"{name or 'mesh data'}: format of {len(source)} bytes not given"
            )
        data = bytes(source)
        fmt = fmt.lower().lstrip(".")
        label = name or f"{fmt.upper()} data"
    else:
        path = Path(source)
        fmt = (path.suffix if fmt is None else fmt).lower().lstrip(".")
        label = name or str(path)
        data = b""
    if fmt not in DENSE_FORMATS:
        raise LatticeMeshError(
            f"{label}: unknown mesh format {fmt!r}; expected one of {', '.join(DENSE_FORMATS)}"
        )
    if not data:
        data = Path(source).read_bytes()  # type: ignore[arg-type]  # OSError names the path
    try:
        vertices, faces = _read_vtk(data, fmt) if fmt in _VTK_FORMATS else _read_trimesh(data, fmt)
    except LatticeMeshError:
        raise
    except Exception as exc:  # the parsers raise many unrelated types on garbage
        raise LatticeMeshError(f"{label}: cannot read mesh: {exc}") from exc
    if len(faces) == 0:
        raise LatticeMeshError(f"{label}: holds no triangles")
    return check_dense(vertices, faces, label)


def check_dense(vertices, faces, name: str = "input mesh") -> DenseMesh:
    """Validate dense triangle arrays; returns them as float64 / int64 :class:`DenseMesh`.

    Raises:
        LatticeMeshError naming ``name`` and the first offending element: wrong shapes, no
        faces, non-integer or out-of-range face indices, a non-finite coordinate, or one larger
        in magnitude than :data:`MAX_COORDINATE`.
    """
    from lattice_core.distance import check_triangles

    v, f = check_triangles(vertices, faces, name)
    big = np.flatnonzero((np.abs(v) > MAX_COORDINATE).any(axis=1))
    if len(big):
        raise LatticeMeshError(
            f"{name}: vertex {big[0]} {v[big[0]].tolist()} has a coordinate beyond "
            f"+-{MAX_COORDINATE:g} (model units); scale the mesh first"
        )
    return DenseMesh(v, f)


def _read_trimesh(data: bytes, fmt: str) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    loaded: Any = trimesh.load(io.BytesIO(data), file_type=fmt, process=False, force="mesh")
    return np.asarray(loaded.vertices, dtype=np.float64), np.asarray(loaded.faces, dtype=np.int64)


def _read_vtk(data: bytes, fmt: str) -> tuple[np.ndarray, np.ndarray]:
    import pyvista as pv

    # VTK's readers read files only: the bytes go to a private temporary one.
    with tempfile.TemporaryDirectory(prefix="lattice-dense-") as folder:
        path = Path(folder) / f"mesh.{fmt}"
        path.write_bytes(data)
        surface = pv.read(path).extract_surface(algorithm=None).triangulate()
    vertices = np.asarray(surface.points, dtype=np.float64)
    faces = np.asarray(surface.faces).reshape(-1, 4)[:, 1:]
    return vertices, faces.astype(np.int64)
