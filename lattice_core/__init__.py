"""Lattice core: coarse polygon meshes with rounding weights, rounded into smooth surfaces.

The public names below are loaded on first use (module ``__getattr__``), so that ``import
lattice_core`` costs almost nothing and a command that only reads a mesh never imports the
converter, the fitting solvers or numba (bench/startup.py measures it).
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from lattice_core.codec import CodecError, save
    from lattice_core.convert import ConversionResult, convert, convert_with_report
    from lattice_core.errors import LatticeMeshError
    from lattice_core.files import load
    from lattice_core.fit import PreparedFit, fit_samples, prepare_fit
    from lattice_core.inverse import InverseRounding, inverse_round
    from lattice_core.io import read_mesh, write_triangles
    from lattice_core.mesh import LatticeMesh
    from lattice_core.surface import LatticeSurface, Projection, TriangleMesh, round_mesh
    from lattice_core.topology import Topology, build_topology

#: Public name -> the module that defines it.
_HOMES = {
    "CodecError": "lattice_core.codec",
    "save": "lattice_core.codec",
    "ConversionResult": "lattice_core.convert",
    "convert": "lattice_core.convert",
    "convert_with_report": "lattice_core.convert",
    "LatticeMeshError": "lattice_core.errors",
    "load": "lattice_core.files",
    "PreparedFit": "lattice_core.fit",
    "fit_samples": "lattice_core.fit",
    "prepare_fit": "lattice_core.fit",
    "InverseRounding": "lattice_core.inverse",
    "inverse_round": "lattice_core.inverse",
    "read_mesh": "lattice_core.io",
    "write_triangles": "lattice_core.io",
    "LatticeMesh": "lattice_core.mesh",
    "LatticeSurface": "lattice_core.surface",
    "Projection": "lattice_core.surface",
    "TriangleMesh": "lattice_core.surface",
    "round_mesh": "lattice_core.surface",
    "Topology": "lattice_core.topology",
    "build_topology": "lattice_core.topology",
}

__all__ = [
    "CodecError",
    "ConversionResult",
    "InverseRounding",
    "LatticeMesh",
    "LatticeMeshError",
    "LatticeSurface",
    "PreparedFit",
    "Projection",
    "Topology",
    "TriangleMesh",
    "build_topology",
    "convert",
    "convert_with_report",
    "fit_samples",
    "inverse_round",
    "load",
    "prepare_fit",
    "read_mesh",
    "round_mesh",
    "save",
    "write_triangles",
]


def __getattr__(name: str) -> Any:
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module 'lattice_core' has no attribute {name!r}")
    value = getattr(importlib.import_module(home), name)
    globals()[name] = value  # later look-ups are plain attribute reads
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_HOMES})


class _Package(types.ModuleType):
    """The package's module type: importing the submodule ``lattice_core.convert`` must not
    replace the public function ``lattice_core.convert`` (Python sets a package attribute for
    each submodule it imports; with eager imports the function was simply bound last)."""

    def __setattr__(self, name: str, value: Any) -> None:
        if name in _HOMES and isinstance(value, types.ModuleType):
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
