"""Load a Lattice mesh from a file of any format the core reads: the one entry point above the
readers (:mod:`lattice_core.codec` for ``.lat``, :mod:`lattice_core.x3d` for X3D/VRML,
:mod:`lattice_core.io` for polygon mesh files), so that none of them needs to know the others.
"""

from __future__ import annotations

import os
from pathlib import Path

from lattice_core.mesh import LatticeMesh

__all__ = ["load"]


def load(path: str | os.PathLike) -> LatticeMesh:
    """Load a LatticeMesh: ``.lat`` files (weights included) via :mod:`lattice_core.codec`,
    X3D/VRML (``.x3d``, ``.x3dv``, ``.wrl``, weights included) via :mod:`lattice_core.x3d`,
    anything else via :func:`lattice_core.io.read_mesh`. Accepts untrusted input.

    Raises:
        CodecError for a bad ``.lat`` file, MeshFileError for a bad X3D/VRML or polygon mesh
        file (both are LatticeMeshError); OSError if the file cannot be opened.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    # Each reader is imported when its format is asked for: `lattice info x.obj` never loads the
    # codec or the XML parser.
    if suffix == ".lat":
        from lattice_core.codec import load_lat

        return load_lat(path)
    from lattice_core.x3d.common import LATTICE_EXTENSIONS

    if suffix in LATTICE_EXTENSIONS:
        from lattice_core.x3d.lattice import import_lattice

        return import_lattice(path)
    from lattice_core.io import read_mesh

    return read_mesh(path)
