"""The ``lattice`` command line.

Subcommands are registered in :data:`COMMANDS` as ``(name, help, "module:function")``. Only the
chosen command's module is imported, so ``lattice info`` never loads the session server. The
function receives its argparse sub-parser, adds its arguments and sets ``func`` through
``parser.set_defaults(func=handler)``; ``handler(args)`` returns the exit code. To add a
command, append one line to :data:`COMMANDS`.

Errors in input (LatticeMeshError, including file errors, and OSError) print
``lattice: error: <message>`` to stderr and exit with status 2, with no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from collections.abc import Callable, Sequence
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

from lattice_core.mesh import LatticeMesh
from lattice_core.topology import LatticeMeshError

COMMANDS: list[tuple[str, str, str]] = [
    ("info", "print statistics of a mesh file", "lattice_core.cli:add_info"),
    ("tessellate", "round a mesh and write its triangles", "lattice_core.cli:add_tessellate"),
    ("demo", "serve the demo scenes (CT slices, jaw motion, ...)", "scenes.cli:add_demo"),
    ("reconstruct", "CT/MR volume -> Lattice mesh", "lattice_core.volume.cli:add_reconstruct"),
    ("slices", "volume slice -> PNG with its placement", "lattice_core.volume.cli:add_slices"),
    ("volume", "attach a CT/MR volume to a session (upload)", "clients.volume_cli:add_volume"),
    ("convert", "convert a dense triangle mesh to a .lat file", "lattice_core.convert:add_parser"),
    ("export", "write X3D/VRML or a tessellated surface", "lattice_core.x3d:add_export"),
    ("serve", "run the session server (--demo: with the demo scenes)", "scenes.cli:add_serve"),
    ("token", "print a join link for a session", "session.cli:add_token"),
    ("view", "show a live session in a pyvista window", "clients.viewer:add_view"),
    ("record", "export a session to a .lrec recording", "replay.cli:add_record"),
    ("replay", "describe a .lrec recording or serve it live", "replay.cli:add_replay"),
    ("obfuscate", "replace a recording's texts, keep its structure", "replay.cli:add_obfuscate"),
    ("bots", "run scripted bot clients against a server (load test)", "clients.bots.cli:add_bots"),
]


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``lattice`` command line; returns the process exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _build_parser(argv[0] if argv else None)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (LatticeMeshError, OSError) as exc:
        print(f"{parser.prog}: error: {_describe(exc)}", file=sys.stderr)
        return 2


def _describe(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        return f"{exc.filename}: {exc.strerror}"
    return str(exc)


def _build_parser(command: str | None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lattice", description="Lattice meshes: inspect, round, tessellate, share."
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, help_text, target in COMMANDS:
        command_parser = sub.add_parser(name, help=help_text, description=help_text)
        if name == command:
            _resolve(target)(command_parser)
    return parser


def _resolve(target: str) -> Callable[[argparse.ArgumentParser], None]:
    module_name, _, function = target.partition(":")
    return getattr(importlib.import_module(module_name), function)


def _version() -> str:
    try:
        return version("lattice-session")
    except PackageNotFoundError:
        return "unknown"


# -- info ---------------------------------------------------------------------------------------


def add_info(parser: argparse.ArgumentParser) -> None:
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
    from lattice_core.io import load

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
    parser.add_argument("input", metavar="INPUT", help="mesh file (.lat, .obj, .off, .ply, ...)")
    parser.add_argument("-n", type=_positive_int, default=8, help="segments per patch edge")
    parser.add_argument(
        "-o", "--output", required=True, type=Path, help="triangle file (.ply, .obj, .stl, .off)"
    )
    parser.set_defaults(func=_run_tessellate)


def _run_tessellate(args: argparse.Namespace) -> int:
    from lattice_core import round_mesh
    from lattice_core.io import TRIANGLE_EXTENSIONS, MeshFileError, load, write_triangles

    # Checked before the (possibly long) rounding so a typo fails at once.
    if args.output.suffix.lower() not in TRIANGLE_EXTENSIONS:
        raise MeshFileError(
            args.output, f"cannot write {args.output.suffix!r}; expected {TRIANGLE_EXTENSIONS}"
        )
    tri = round_mesh(load(args.input)).tessellate(args.n)
    write_triangles(tri, args.output)
    print(f"wrote {args.output}: {len(tri.faces)} triangles, {len(tri.vertices)} vertices")
    return 0


if __name__ == "__main__":
    sys.exit(main())
