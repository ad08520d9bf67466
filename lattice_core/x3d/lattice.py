"""Lattice meshes as X3D XML, X3D classic and VRML97: export and import (see the package doc)."""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np

from lattice_core.atomic import atomic_write
from lattice_core.errors import LatticeMeshError, MeshFileError
from lattice_core.mesh import LatticeMesh
from lattice_core.x3d.common import (
    COLOR,
    DEFAULT_TESSELLATION,
    LATTICE_EXTENSIONS,
    MESH_DEF,
    PROTO_FIELDS,
    PROTO_NAME,
    Framing,
    check_units,
    numbers,
    unit_classic,
    unit_xml,
)
from lattice_core.x3d.parse import ClassicParser, Node, Scene, parse_xml

# -- export of the Lattice mesh ----------------------------------------------------------------


def export_lattice(
    mesh: LatticeMesh,
    path: str | os.PathLike,
    *,
    tessellation: int = DEFAULT_TESSELLATION,
    units: str = "mm",
) -> Path:
    """Write ``mesh`` (polygons and weights) as ``.x3d``, ``.x3dv`` or ``.wrl``; returns the path.

    Args:
        mesh: the Lattice mesh.
        path: output file; the extension picks the encoding (:data:`LATTICE_EXTENSIONS`).
        tessellation: suggested segments per patch edge for rounding viewers, >= 1.
        units: length unit of the positions (one of ``UNIT_TO_METRES``): recorded in the
            LatticeRounding node and, in X3D (not VRML97), as the scene's length ``UNIT``.

    The scene starts at a Viewpoint that frames the whole model, with a NavigationInfo scaled
    to it (:class:`~lattice_core.x3d.common.Framing`). The file is written to a temporary name
    and renamed. Raises MeshFileError for an unknown extension, unknown units or bad
    arguments, OSError when the file cannot be written.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in LATTICE_EXTENSIONS:
        raise MeshFileError(
            path, f"cannot export a Lattice mesh as {suffix!r}; expected {LATTICE_EXTENSIONS}"
        )
    if isinstance(tessellation, bool) or not isinstance(tessellation, int) or tessellation < 1:
        raise MeshFileError(path, f"tessellation={tessellation!r} must be an int >= 1")
    check_units(path, units)
    fields = _rounding_fields(mesh, tessellation, units)
    text = (
        _lattice_xml(mesh, fields, units)
        if suffix == ".x3d"
        else _lattice_classic(mesh, fields, suffix, units)
    )
    atomic_write(path, text.encode("utf-8"))
    return path


def _rounding_fields(mesh: LatticeMesh, tessellation: int, units: str) -> dict[str, Any]:
    changed = np.flatnonzero(mesh.edge_weights != 1)
    vertex_weights = mesh.vertex_weights.tolist() if np.any(mesh.vertex_weights != 1) else []
    return {
        "rounding": True,
        "vertexWeight": vertex_weights,
        "edgeStart": mesh.edges[changed, 0].tolist(),
        "edgeEnd": mesh.edges[changed, 1].tolist(),
        "edgeWeight": mesh.edge_weights[changed].tolist(),
        "tessellation": tessellation,
        "units": units,
    }


def _coord_index(mesh: LatticeMesh) -> str:
    return " ".join(" ".join(map(str, f.tolist())) + " -1" for f in mesh.faces)


def _xml_value(kind: str, value: Any) -> str:
    if kind == "SFBool":
        return "true" if value else "false"
    if kind == "SFString":
        return value
    if kind.startswith("MF"):
        return numbers(value)
    return str(value)


def _classic_value(kind: str, value: Any) -> str:
    if kind == "SFBool":
        return "TRUE" if value else "FALSE"
    if kind == "SFString":
        return json.dumps(value)  # VRML strings escape " and \ the way JSON does
    if kind.startswith("MF"):
        return f"[ {numbers(value)} ]" if value else "[ ]"
    return str(value)


def _lattice_xml(mesh: LatticeMesh, fields: dict[str, Any], units: str) -> str:
    root = ET.Element("X3D", {"profile": "Immersive", "version": "3.3"})
    head = ET.SubElement(root, "head")
    unit_xml(head, units)
    ET.SubElement(head, "meta", {"name": "generator", "content": "lattice-session"})
    scene = ET.SubElement(root, "Scene")
    Framing.of(mesh.vertices).xml(scene)
    declare = ET.SubElement(scene, "ProtoDeclare", {"name": PROTO_NAME})
    interface = ET.SubElement(declare, "ProtoInterface")
    for name, (kind, default) in PROTO_FIELDS.items():
        attrs = {"accessType": "initializeOnly", "name": name, "type": kind}
        if not (kind.startswith("MF") and not default):
            attrs["value"] = _xml_value(kind, default)
        ET.SubElement(interface, "field", attrs)
    ET.SubElement(ET.SubElement(declare, "ProtoBody"), "Group")
    group = ET.SubElement(scene, "Group", {"DEF": "LatticeMesh"})
    shape = ET.SubElement(group, "Shape")
    appearance = ET.SubElement(shape, "Appearance")
    ET.SubElement(appearance, "Material", {"diffuseColor": numbers(COLOR)})
    ifs = ET.SubElement(
        shape,
        "IndexedFaceSet",
        {"DEF": MESH_DEF, "solid": "false", "convex": "false", "coordIndex": _coord_index(mesh)},
    )
    ET.SubElement(ifs, "Coordinate", {"point": numbers(mesh.vertices.ravel().tolist(), 3)})
    switch = ET.SubElement(group, "Switch", {"whichChoice": "-1"})
    instance = ET.SubElement(switch, "ProtoInstance", {"name": PROTO_NAME})
    for name, (kind, _) in PROTO_FIELDS.items():
        ET.SubElement(
            instance, "fieldValue", {"name": name, "value": _xml_value(kind, fields[name])}
        )
    ET.indent(root, space=" ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def _lattice_classic(mesh: LatticeMesh, fields: dict[str, Any], suffix: str, units: str) -> str:
    vrml97 = suffix == ".wrl"
    access = "field" if vrml97 else "initializeOnly"
    lines = ["#VRML V2.0 utf8"] if vrml97 else ["#X3D V3.3 utf8", "PROFILE Immersive"]
    if not vrml97:
        lines += [unit_classic(units), 'META "generator" "lattice-session"']
    lines.append(f"PROTO {PROTO_NAME} [")
    for name, (kind, default) in PROTO_FIELDS.items():
        lines.append(f"  {access} {kind} {name} {_classic_value(kind, default)}")
    lines.append("] { Group { } }")
    lines += Framing.of(mesh.vertices).classic(vrml97)
    instance = " ".join(
        f"{name} {_classic_value(kind, fields[name])}" for name, (kind, _) in PROTO_FIELDS.items()
    )
    faces = ",\n          ".join(" ".join(map(str, f.tolist())) + " -1" for f in mesh.faces)
    points = numbers(mesh.vertices.ravel().tolist(), 3, ",\n            ")
    color = numbers(COLOR)
    lines += [
        "DEF LatticeMesh Group {",
        "  children [",
        "    Shape {",
        f"      appearance Appearance {{ material Material {{ diffuseColor {color} }} }}",
        f"      geometry DEF {MESH_DEF} IndexedFaceSet {{",
        "        solid FALSE",
        "        convex FALSE",
        f"        coord Coordinate {{ point [\n            {points}\n        ] }}",
        f"        coordIndex [\n          {faces}\n        ]",
        "      }",
        "    }",
        "    Switch {",
        "      whichChoice -1",
        f"      {'choice' if vrml97 else 'children'} [ {PROTO_NAME} {{ {instance} }} ]",
        "    }",
        "  ]",
        "}",
    ]
    return "\n".join(lines) + "\n"


def import_lattice(path: str | os.PathLike) -> LatticeMesh:
    """Read a Lattice mesh (polygons and weights) from ``.x3d``, ``.x3dv`` or ``.wrl``.

    Takes the IndexedFaceSet DEF'd ``LatticeControlMesh`` (else the first IndexedFaceSet) and the
    first ``LatticeRounding`` node for the weights (all 1 without one; all 0 if its ``rounding``
    is FALSE). Faces are kept as written, never triangulated.

    Raises:
        MeshFileError naming the file and line for unparseable text, a missing or malformed
        IndexedFaceSet, bad field values, or connectivity LatticeMesh rejects; OSError when the
        file cannot be read. Accepts untrusted input.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in LATTICE_EXTENSIONS:
        raise MeshFileError(
            path, f"not an X3D/VRML file extension {suffix!r}; expected {LATTICE_EXTENSIONS}"
        )
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise MeshFileError(path, f"not UTF-8 text (byte {exc.start})") from None
    try:
        if suffix == ".x3d" or text.lstrip().startswith("<"):
            scene = parse_xml(text, path)
        else:
            scene = ClassicParser(text, path).parse()
        return _mesh_from_scene(scene, path)
    except RecursionError:
        # The parsers recurse once per nesting level; a hostile file can nest thousands deep.
        raise MeshFileError(path, "nodes are nested too deeply") from None


def _mesh_from_scene(scene: Scene, path: Path) -> LatticeMesh:
    face_sets = [n for n in scene.walk() if n.type == "IndexedFaceSet"]
    if not face_sets:
        raise MeshFileError(path, "no IndexedFaceSet in the file")
    named = [n for n in face_sets if scene.defs.get(MESH_DEF) is n]
    ifs = named[0] if named else face_sets[0]
    coords = [c for c in ifs.children if c.type in ("Coordinate", "CoordinateDouble")]
    if not coords:
        raise MeshFileError(path, "IndexedFaceSet has no Coordinate node", ifs.line)
    points = _floats(coords[0].fields.get("point", []), "Coordinate.point", path, coords[0].line)
    if len(points) % 3:
        raise MeshFileError(
            path, f"Coordinate.point has {len(points)} numbers, not a multiple of 3", coords[0].line
        )
    index = _ints(ifs.fields.get("coordIndex", []), "coordIndex", path, ifs.line)
    faces = _split_faces(index, path, ifs.line)
    rounding = next((n for n in scene.walk() if n.type == PROTO_NAME), None)
    try:
        mesh = LatticeMesh(points.reshape(-1, 3), faces)
        if rounding is not None:
            mesh = _apply_rounding(mesh, rounding, scene.protos.get(PROTO_NAME, {}), path)
    except MeshFileError:
        raise
    except LatticeMeshError as exc:
        raise MeshFileError(path, str(exc), ifs.line) from exc
    return mesh


def _split_faces(index: np.ndarray, path: Path, line: int) -> list[list[int]]:
    """coordIndex into faces: -1 ends a face (the last may lack it); other negatives are errors."""
    bad = np.flatnonzero(index < -1)
    if len(bad):
        raise MeshFileError(path, f"coordIndex[{bad[0]}]={index[bad[0]]} is negative", line)
    ends = np.flatnonzero(index == -1)
    starts = np.concatenate([[0], ends + 1])
    stops = np.concatenate([ends, [len(index)]])
    return [index[a:b].tolist() for a, b in zip(starts, stops, strict=True) if b > a]


def _apply_rounding(
    mesh: LatticeMesh, node: Node, defaults: dict[str, Any], path: Path
) -> LatticeMesh:
    values = {**defaults, **node.fields}
    line = node.line
    rounding = _bool(values.get("rounding", [True]), "rounding", path, line)
    if not rounding:
        return mesh.with_weights(np.zeros(mesh.n_vertices), np.zeros(mesh.n_edges))
    vertex = _floats(values.get("vertexWeight", []), "vertexWeight", path, line)
    if len(vertex) not in (0, mesh.n_vertices):
        raise MeshFileError(
            path, f"vertexWeight has {len(vertex)} values for {mesh.n_vertices} vertices", line
        )
    start = _ints(values.get("edgeStart", []), "edgeStart", path, line)
    end = _ints(values.get("edgeEnd", []), "edgeEnd", path, line)
    weight = _floats(values.get("edgeWeight", []), "edgeWeight", path, line)
    if not len(start) == len(end) == len(weight):
        raise MeshFileError(
            path,
            f"edgeStart/edgeEnd/edgeWeight have {len(start)}/{len(end)}/{len(weight)} values",
            line,
        )
    edges = {(int(a), int(b)): float(w) for a, b, w in zip(start, end, weight, strict=True)}
    return mesh.with_weights(vertex if len(vertex) else None, edges or None)


def _tokens_of(value: Any) -> list:
    return value if isinstance(value, list) else [value]


def _floats(value: Any, name: str, path: Path, line: int) -> np.ndarray:
    items = _tokens_of(value)
    try:
        out = np.array([float(x) for x in items], dtype=np.float64)
    except (TypeError, ValueError):
        bad = next(x for x in items if not _is_number(x))
        raise MeshFileError(path, f"{name}: {bad!r} is not a number", line) from None
    if not np.isfinite(out).all():
        raise MeshFileError(path, f"{name} contains NaN or inf", line)
    return out


def _ints(value: Any, name: str, path: Path, line: int) -> np.ndarray:
    items = _tokens_of(value)
    try:
        return np.array(
            [int(x, 0) if isinstance(x, str) else int(x) for x in items], dtype=np.int64
        )
    except (TypeError, ValueError, OverflowError):
        bad = next(x for x in items if not _is_int(x))
        raise MeshFileError(path, f"{name}: {bad!r} is not an integer", line) from None


def _bool(value: Any, name: str, path: Path, line: int) -> bool:
    items = _tokens_of(value)
    if len(items) == 1 and isinstance(items[0], bool):
        return items[0]
    if len(items) == 1 and str(items[0]).lower() in ("true", "false"):
        return str(items[0]).lower() == "true"
    raise MeshFileError(path, f"{name}: {items!r} is not TRUE or FALSE", line)


def _is_number(x: Any) -> bool:
    try:
        float(x)
    except (TypeError, ValueError):
        return False
    return True


def _is_int(x: Any) -> bool:
    try:
        int(x, 0) if isinstance(x, str) else int(x)
    except (TypeError, ValueError, OverflowError):
        return False
    return not isinstance(x, float)
