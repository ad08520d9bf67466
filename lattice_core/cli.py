"""lattice_core's own ``lattice`` subcommands: ``info``, ``tessellate`` and ``convert`` (the
mesh converter's arguments live in :mod:`lattice_core.convert`).

They are registered in pyproject.toml's ``lattice.commands`` entry points and dispatched by
:mod:`lattice_cli`; ``reconstruct``/``slices`` (:mod:`lattice_core.volume.cli`) and ``export``
(:mod:`lattice_core.x3d.cli`) are registered there too. Each ``add_*`` function's docstring is
the command's help.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from lattice_core.mesh import LatticeMesh

# -- info ---------------------------------------------------------------------------------------


def add_info(parser: argparse.ArgumentParser) -> None:
    """print statistics of a mesh file"""
    parser.add_argument("input", metavar="INPUT", help="mesh file (.lat, .obj, .off, .ply, ...)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=_run_info)


def mesh_info(mesh: LatticeMesh) -> dict:
    """Statistics of a LatticeMesh as a JSON-ready dict.

    Keys: vertices, faces, edges, face_sizes ({size: count}), valences ({valence: count}),
    euler_characteristic, components, genus (None when disconnected), boundary_loops,
    extraordinary_vertices (interior valence != 4, boundary valence != 3),
    extraordinary_faces (size != 4), creased_edges / weighted_vertices (weight < 1),
    bounding_box ([min, max]), diagonal.
    """
    topo = mesh.topology
    valence = topo.valence
    boundary = topo.vertex_boundary
    regular = np.where(boundary, 3, 4)
    sizes = topo.face_sizes
    return {
        "vertices": mesh.n_vertices,
        "faces": mesh.n_faces,
        "edges": mesh.n_edges,
        "face_sizes": _histogram(sizes),
        "valences": _histogram(valence),
        "euler_characteristic": topo.euler_characteristic(),
        "components": topo.n_components(),
        "genus": topo.genus(),
        "boundary_loops": len(topo.boundary_loops()),
        "extraordinary_vertices": int(np.count_nonzero(valence != regular)),
        "extraordinary_faces": int(np.count_nonzero(sizes != 4)),
        "creased_edges": int(np.count_nonzero(mesh.edge_weights < 1)),
        "weighted_vertices": int(np.count_nonzero(mesh.vertex_weights < 1)),
        "bounding_box": mesh.bounding_box.tolist(),
        "diagonal": mesh.diagonal,
    }


def _histogram(values: np.ndarray) -> dict[str, int]:
    keys, counts = np.unique(values, return_counts=True)
    return {str(int(k)): int(c) for k, c in zip(keys, counts, strict=True)}


def _run_info(args: argparse.Namespace) -> int:
    from lattice_core.files import load

    info = mesh_info(load(args.input))
    if args.json:
        print(json.dumps(info))
        return 0
    lo, hi = info["bounding_box"]
    sizes = ", ".join(f"{k}-gons {v}" for k, v in info["face_sizes"].items())
    genus = "n/a (disconnected)" if info["genus"] is None else info["genus"]
    rows = [
        ("file", args.input),
        ("V / F / E", f"{info['vertices']} / {info['faces']} / {info['edges']}"),
        ("faces", sizes),
        ("Euler characteristic", info["euler_characteristic"]),
        ("components", info["components"]),
        ("genus", genus),
        ("boundary loops", info["boundary_loops"]),
        ("extraordinary vertices", info["extraordinary_vertices"]),
        ("non-quad faces", info["extraordinary_faces"]),
        ("creased edges", info["creased_edges"]),
        ("weighted vertices", info["weighted_vertices"]),
        ("bounding box", f"{_fmt(lo)} .. {_fmt(hi)}"),
        ("diagonal", f"{info['diagonal']:.6g}"),
    ]
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        print(f"{key:<{width}}  {value}")
    return 0


def _fmt(point: list[float]) -> str:
    return "(" + ", ".join(f"{x:.6g}" for x in point) + ")"


# -- tessellate ---------------------------------------------------------------------------------


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def add_tessellate(parser: argparse.ArgumentParser) -> None:
    """round a mesh and write its triangles"""
    parser.add_argument("input", metavar="INPUT", help="mesh file (.lat, .obj, .off, .ply, ...)")
    parser.add_argument("-n", type=_positive_int, default=8, help="segments per patch edge")
    parser.add_argument(
        "-o", "--output", required=True, type=Path, help="triangle file (.ply, .obj, .stl, .off)"
    )
    parser.set_defaults(func=_run_tessellate)


def _run_tessellate(args: argparse.Namespace) -> int:
    from lattice_core import round_mesh
    from lattice_core.files import load
    from lattice_core.io import TRIANGLE_EXTENSIONS, MeshFileError, write_triangles

    # Checked before the (possibly long) rounding so a typo fails at once.
    if args.output.suffix.lower() not in TRIANGLE_EXTENSIONS:
        raise MeshFileError(
            args.output, f"cannot write {args.output.suffix!r}; expected {TRIANGLE_EXTENSIONS}"
        )
    tri = round_mesh(load(args.input)).tessellate(args.n)
    write_triangles(tri, args.output)
    print(f"wrote {args.output}: {len(tri.faces)} triangles, {len(tri.vertices)} vertices")
    return 0


# -- convert ------------------------------------------------------------------------------------


def add_convert(parser: argparse.ArgumentParser) -> None:
    """convert a dense triangle mesh to a .lat file"""
    from lattice_core.convert import add_parser

    add_parser(parser)
