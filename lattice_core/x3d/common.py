"""Constants and small helpers shared by the X3D / VRML / glTF writers and readers."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lattice_core.units import UNIT_NAMES, UNIT_TO_METRES, unknown_units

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
#: Vertical field of view of the framing Viewpoint (X3D's default, 45 degrees).
FIELD_OF_VIEW = math.pi / 4


def check_units(path: Path, units: str) -> None:
    """Raise MeshFileError unless ``units`` is one of :data:`UNIT_TO_METRES`."""
    from lattice_core.errors import MeshFileError

    problem = unknown_units(units)
    if problem:
        raise MeshFileError(path, problem)


@dataclass(frozen=True)
class Framing:
    """A Viewpoint and NavigationInfo that show the whole model, in model units.

    Without them an X3D browser starts at (0, 0, 10) looking down -z with a near plane at
    0.125 (half the default avatar size), so a model in metres, or far from the origin, or
    larger than a few units, is out of sight until the user asks to view all.
    """

    center: np.ndarray  # (3,) centre of the bounding box: position seen and rotated around
    position: np.ndarray  # (3,) camera on +z of the centre, looking down -z (no orientation)
    avatar_size: tuple[float, float, float]  # collision radius (near plane = half), height, step
    speed: float  # model units per second
    visibility_limit: float  # far plane

    @classmethod
    def of(cls, vertices: np.ndarray) -> Framing:
        """Frame (N, 3) vertices: the bounding sphere fills the field of view, 5 % margin."""
        lo, hi = vertices.min(axis=0), vertices.max(axis=0)
        center = (lo + hi) / 2
        radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-12 * max(1.0, float(np.abs(lo).max())))
        distance = 1.05 * radius / math.sin(FIELD_OF_VIEW / 2)
        return cls(
            center=center,
            position=center + np.array([0.0, 0.0, distance]),
            # A near plane at 0.5 % of the radius clips nothing the camera looks at from
            # outside, and keeps the far / near ratio (depth precision) about 1e4.
            avatar_size=(0.01 * radius, 0.05 * radius, 0.02 * radius),
            speed=radius,
            visibility_limit=20 * (distance + radius),
        )

    def xml(self, scene: ET.Element) -> None:
        """Append the Viewpoint and NavigationInfo to an X3D XML ``Scene``."""
        ET.SubElement(
            scene,
            "Viewpoint",
            {
                "DEF": "WholeModel",
                "description": "Whole model",
                "position": numbers(self.position.tolist()),
                "centerOfRotation": numbers(self.center.tolist()),
                "fieldOfView": repr(FIELD_OF_VIEW),
            },
        )
        ET.SubElement(
            scene,
            "NavigationInfo",
            {
                "type": '"EXAMINE" "ANY"',
                "avatarSize": numbers(list(self.avatar_size)),
                "speed": repr(self.speed),
                "visibilityLimit": repr(self.visibility_limit),
            },
        )

    def classic(self, vrml97: bool) -> list[str]:
        """The same two nodes in the classic encoding (VRML97 has no centerOfRotation)."""
        center = "" if vrml97 else f" centerOfRotation {numbers(self.center.tolist())}"
        return [
            f'DEF WholeModel Viewpoint {{ description "Whole model" '
            f"position {numbers(self.position.tolist())}{center} "
            f"fieldOfView {FIELD_OF_VIEW!r} }}",
            f'NavigationInfo {{ type [ "EXAMINE" "ANY" ] '
            f"avatarSize [ {numbers(list(self.avatar_size))} ] speed {self.speed!r} "
            f"visibilityLimit {self.visibility_limit!r} }}",
        ]


def unit_xml(head: ET.Element, units: str) -> None:
    """Append X3D's ``unit`` statement (length) for ``units`` to an XML ``head``."""
    ET.SubElement(
        head,
        "unit",
        {
            "category": "length",
            "name": UNIT_NAMES[units],
            "conversionFactor": repr(UNIT_TO_METRES[units]),
        },
    )


def unit_classic(units: str) -> str:
    """X3D classic ``UNIT`` statement (length) for ``units``."""
    return f"UNIT length {UNIT_NAMES[units]} {UNIT_TO_METRES[units]!r}"


def numbers(values, per_group: int = 0, separator: str = ", ") -> str:
    """Shortest round-trip text of numbers; groups of ``per_group`` joined by ``separator``."""
    words = [repr(v) if isinstance(v, float) else str(v) for v in values]
    if not per_group:
        return " ".join(words)
    return separator.join(
        " ".join(words[i : i + per_group]) for i in range(0, len(words), per_group)
    )
