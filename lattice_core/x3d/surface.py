"""Tessellated surfaces as binary glTF 2.0 (.glb) or X3D XML IndexedTriangleSet (.x3d)."""

from __future__ import annotations

import json
import os
import struct
import xml.etree.ElementTree as ET
from collections.abc import Callable
from pathlib import Path

import numpy as np

from lattice_core.atomic import atomic_write
from lattice_core.errors import MeshFileError
from lattice_core.io import TriangleMeshLike
from lattice_core.units import UNIT_TO_METRES
from lattice_core.x3d.common import (
    COLOR,
    SURFACE_EXTENSIONS,
    Framing,
    check_units,
    numbers,
    unit_xml,
)

# -- tessellated surfaces ----------------------------------------------------------------------


def export_surface(
    tri_mesh: TriangleMeshLike, path: str | os.PathLike, *, units: str = "mm"
) -> Path:
    """Write a tessellated surface (e.g. ``round_mesh(m).tessellate(n)``) as ``.glb`` or ``.x3d``.

    Args:
        tri_mesh: (N, 3) ``vertices``, (T, 3) ``faces`` and optional (N, 3) ``normals``; a
            ``render_arrays()`` method (LatticeSurface tessellations) is preferred when present,
            so creases keep split normals. Missing normals are computed (area weighted).
        path: ``.glb`` (binary glTF 2.0) or ``.x3d`` (X3D XML IndexedTriangleSet).
        units: model length unit; the glTF node scale converts it to metres (glTF's unit), X3D
            gets it as the scene's length ``UNIT``.

    X3D files start at a Viewpoint framing the surface (see :func:`export_lattice`). The file
    is written to a temporary name and renamed. Raises MeshFileError for an unknown
    extension, unknown units or invalid arrays; OSError when the file cannot be written.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SURFACE_EXTENSIONS:
        raise MeshFileError(
            path, f"cannot export a surface as {suffix!r}; expected {SURFACE_EXTENSIONS}"
        )
    check_units(path, units)
    vertices, normals, faces = _surface_arrays(tri_mesh, path)
    if suffix == ".glb":
        data = _glb(vertices, normals, faces, UNIT_TO_METRES[units])
    else:
        data = _triangle_set_xml(vertices, normals, faces, units).encode("utf-8")
    atomic_write(path, data)
    return path


def _surface_arrays(tri_mesh: TriangleMeshLike, path: Path):
    render: Callable | None = getattr(tri_mesh, "render_arrays", None)
    if render is not None:
        vertices, normals, faces = render()
    else:
        vertices, faces = tri_mesh.vertices, tri_mesh.faces
        normals = getattr(tri_mesh, "normals", None)
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise MeshFileError(path, f"vertices must have shape (N, 3), N >= 1, got {vertices.shape}")
    if not np.isfinite(vertices).all():
        raise MeshFileError(path, "vertices contain NaN or inf")
    if (
        faces.ndim != 2
        or faces.shape[1] != 3
        or len(faces) == 0
        or not np.issubdtype(faces.dtype, np.integer)
    ):
        raise MeshFileError(
            path, f"faces must be a non-empty (T, 3) integer array, got {faces.shape} {faces.dtype}"
        )
    faces = faces.astype(np.int64)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshFileError(path, f"face indices outside 0..{len(vertices) - 1}")
    if normals is None:
        normals = np.zeros_like(vertices)
        corners = vertices[faces]
        area_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        for c in range(3):
            np.add.at(normals, faces[:, c], area_normals)
    normals = np.asarray(normals, dtype=np.float64)
    if normals.shape != vertices.shape or not np.isfinite(normals).all():
        raise MeshFileError(
            path, f"normals must be finite with shape {vertices.shape}, got {normals.shape}"
        )
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    # glTF requires unit normals; a vertex with no area around it gets +z.
    normals = np.where(length > 0, normals / np.where(length > 0, length, 1), [0.0, 0.0, 1.0])
    return vertices, normals, faces


def _glb(vertices: np.ndarray, normals: np.ndarray, faces: np.ndarray, scale: float) -> bytes:
    positions = vertices.astype("<f4")
    normal_data = normals.astype("<f4")
    index_type = 5123 if len(vertices) < 65536 else 5125  # UNSIGNED_SHORT / UNSIGNED_INT
    indices = faces.astype("<u2" if index_type == 5123 else "<u4").ravel()
    chunks, views, offset = [], [], 0
    for array, target in ((positions, 34962), (normal_data, 34962), (indices, 34963)):
        raw = array.tobytes()
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(raw), "target": target})
        padded = raw + b"\x00" * (-len(raw) % 4)
        chunks.append(padded)
        offset += len(padded)
    binary = b"".join(chunks)
    doc = {
        "asset": {"version": "2.0", "generator": "lattice-session"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "scale": [scale] * 3}],
        "meshes": [
            {
                "primitives": [
                    {
                        "attributes": {"POSITION": 0, "NORMAL": 1},
                        "indices": 2,
                        "mode": 4,
                        "material": 0,
                    }
                ]
            }
        ],
        "materials": [
            {
                "pbrMetallicRoughness": {
                    "baseColorFactor": [*COLOR, 1.0],
                    "metallicFactor": 0.0,
                    "roughnessFactor": 0.7,
                },
                "doubleSided": True,
            }
        ],
        "buffers": [{"byteLength": len(binary)}],
        "bufferViews": views,
        "accessors": [
            {
                "bufferView": 0,
                "componentType": 5126,
                "count": len(positions),
                "type": "VEC3",
                "min": positions.min(axis=0).astype(float).tolist(),
                "max": positions.max(axis=0).astype(float).tolist(),
            },
            {"bufferView": 1, "componentType": 5126, "count": len(normal_data), "type": "VEC3"},
            {"bufferView": 2, "componentType": index_type, "count": len(indices), "type": "SCALAR"},
        ],
    }
    text = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    return b"".join(
        [
            struct.pack("<4sII", b"glTF", 2, total),
            struct.pack("<I4s", len(text), b"JSON"),
            text,
            struct.pack("<I4s", len(binary), b"BIN\x00"),
            binary,
        ]
    )


def _triangle_set_xml(
    vertices: np.ndarray, normals: np.ndarray, faces: np.ndarray, units: str
) -> str:
    root = ET.Element("X3D", {"profile": "Interchange", "version": "3.3"})
    head = ET.SubElement(root, "head")
    unit_xml(head, units)
    ET.SubElement(head, "meta", {"name": "generator", "content": "lattice-session"})
    scene = ET.SubElement(root, "Scene")
    Framing.of(vertices).xml(scene)
    shape = ET.SubElement(scene, "Shape")
    ET.SubElement(ET.SubElement(shape, "Appearance"), "Material", {"diffuseColor": numbers(COLOR)})
    its = ET.SubElement(
        shape,
        "IndexedTriangleSet",
        {"solid": "false", "normalPerVertex": "true", "index": numbers(faces.ravel().tolist())},
    )
    ET.SubElement(
        its,
        "Coordinate",
        {"point": numbers(vertices.astype(np.float32).astype(float).ravel().tolist(), 3)},
    )
    ET.SubElement(
        its,
        "Normal",
        {"vector": numbers(normals.astype(np.float32).astype(float).ravel().tolist(), 3)},
    )
    ET.indent(root, space=" ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"
