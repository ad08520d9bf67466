"""Lattice core: coarse polygon meshes with rounding weights, rounded into smooth surfaces."""

from lattice_core.codec import CodecError, save
from lattice_core.convert import ConversionResult, convert, convert_with_report
from lattice_core.files import load
from lattice_core.fit import PreparedFit, fit_samples, prepare_fit
from lattice_core.inverse import InverseRounding, inverse_round
from lattice_core.io import read_mesh, write_triangles
from lattice_core.mesh import LatticeMesh
from lattice_core.surface import LatticeSurface, Projection, TriangleMesh, round_mesh
from lattice_core.topology import LatticeMeshError, Topology, build_topology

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
