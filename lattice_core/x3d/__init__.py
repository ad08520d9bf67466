"""X3D / VRML interchange of Lattice meshes, and glTF / X3D export of tessellated surfaces.

Lattice meshes (:func:`export_lattice`, :func:`import_lattice`) are written as X3D XML (``.x3d``),
X3D classic VRML encoding (``.x3dv``) or VRML97 (``.wrl``): a ``Shape`` whose
``IndexedFaceSet`` (DEF ``LatticeControlMesh``) is the polygon mesh, and next to it a ``Switch``
with ``whichChoice -1`` holding one instance of the PROTO ``LatticeRounding``::

    PROTO LatticeRounding [
      field SFBool   rounding     TRUE  # FALSE: a plain polygon mesh (weights all 0 on import)
      field MFFloat  vertexWeight []    # one per vertex, or empty when all are 1
      field MFInt32  edgeStart    []    # edges whose weight is not 1: vertex pairs ...
      field MFInt32  edgeEnd      []
      field MFFloat  edgeWeight   []    # ... and their weights
      field SFInt32  tessellation 8     # suggested segments per patch edge
      field SFString units        "mm"
    ] { Group { } }

A browser without Lattice support shows the polygon mesh (the Switch shows nothing); ours rounds
it. Floats are written with Python's shortest round-trip repr, so import restores the exact
mesh. Import also reads plain X3D/VRML files: the IndexedFaceSet DEF'd ``LatticeControlMesh``
or else the first one, with default weights when there is no ``LatticeRounding``.

Tessellated surfaces (:func:`export_surface`) go to binary glTF 2.0 (``.glb``: positions,
normals, uint32 indices; node scale converts the model units to glTF's metres) or X3D XML
``IndexedTriangleSet`` (``.x3d``). STL/OBJ/PLY are :func:`lattice_core.io.write_triangles`.

Every failure to read is a :class:`~lattice_core.errors.MeshFileError` naming the file and line.
``lattice export`` is :mod:`lattice_core.x3d.cli`.
"""

from lattice_core.x3d.common import LATTICE_EXTENSIONS, SURFACE_EXTENSIONS
from lattice_core.x3d.lattice import export_lattice, import_lattice
from lattice_core.x3d.surface import export_surface

__all__ = [
    "LATTICE_EXTENSIONS",
    "SURFACE_EXTENSIONS",
    "export_lattice",
    "export_surface",
    "import_lattice",
]
