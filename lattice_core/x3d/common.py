"""Constants and small helpers shared by the X3D / VRML / glTF writers and readers."""

from __future__ import annotations

from typing import Any

LATTICE_EXTENSIONS = (".wrl", ".x3d", ".x3dv")
SURFACE_EXTENSIONS = (".glb", ".x3d")
PROTO_NAME = "LatticeRounding"
MESH_DEF = "LatticeControlMesh"
DEFAULT_TESSELLATION = 8
COLOR = (0.89, 0.85, 0.79)  # bone-like
#: Field name -> (VRML type, default) of the LatticeRounding PROTO, in declaration order.
PROTO_FIELDS: dict[str, tuple[str, Any]] = {
    "rounding": ("SFBool", True),
    "vertexWeight": ("MFFloat", []),
    "edgeStart": ("MFInt32", []),
    "edgeEnd": ("MFInt32", []),
    "edgeWeight": ("MFFloat", []),
    "tessellation": ("SFInt32", DEFAULT_TESSELLATION),
    "units": ("SFString", "mm"),
}
UNIT_TO_METRES = {"m": 1.0, "cm": 0.01, "mm": 0.001, "um": 1e-6, "in": 0.0254}


def numbers(values, per_group: int = 0, separator: str = ", ") -> str:
    """Shortest round-trip text of numbers; groups of ``per_group`` joined by ``separator``."""
    words = [repr(v) if isinstance(v, float) else str(v) for v in values]
    if not per_group:
        return " ".join(words)
    return separator.join(
        " ".join(words[i : i + per_group]) for i in range(0, len(words), per_group)
    )
