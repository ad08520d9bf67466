"""Lattice core: coarse polygon meshes with rounding weights, rounded into smooth surfaces."""

from lattice_core.mesh import LatticeMesh
from lattice_core.topology import LatticeMeshError, Topology, build_topology

__all__ = ["LatticeMesh", "LatticeMeshError", "Topology", "build_topology"]
