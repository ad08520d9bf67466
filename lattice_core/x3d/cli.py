"""``lattice export``: Lattice mesh to X3D/VRML, or its tessellated surface to any format."""

from __future__ import annotations

import argparse
from pathlib import Path

from lattice_core.errors import MeshFileError
from lattice_core.units import UNIT_TO_METRES
from lattice_core.x3d.common import DEFAULT_TESSELLATION, LATTICE_EXTENSIONS, SURFACE_EXTENSIONS
from lattice_core.x3d.lattice import export_lattice, import_lattice
from lattice_core.x3d.surface import export_surface

# -- command line ------------------------------------------------------------------------------


def add_export(parser: argparse.ArgumentParser) -> None:
    """write X3D/VRML or a tessellated surface"""
    parser.add_argument(
        "input", metavar="INPUT", help="Lattice mesh (.lat, .x3d, .x3dv, .wrl, .obj, ...)"
    )
    parser.add_argument(
        "-o",
        "--output",
        required=True,
        type=Path,
        help="output: .x3d/.x3dv/.wrl (Lattice mesh) or .stl/.obj/.ply/.off/.glb/.x3d (surface)",
    )
    parser.add_argument(
        "-n",
        type=int,
        default=None,
        help="tessellate with N segments per patch edge (default 8 for surface formats); "
        "with .x3d, -n writes the tessellated surface instead of the Lattice mesh",
    )
    parser.add_argument(
        "--units",
        choices=sorted(UNIT_TO_METRES),
        help="length unit of the positions (default: the .lat file's, else mm)",
    )
    parser.set_defaults(func=_run_export)


def _run_export(args: argparse.Namespace) -> int:
    from lattice_core.files import load
    from lattice_core.io import TRIANGLE_EXTENSIONS, write_triangles

    out: Path = args.output
    suffix = out.suffix.lower()
    if args.n is not None and args.n < 1:
        raise MeshFileError(out, f"-n {args.n} must be >= 1")
    surface_formats = tuple(sorted({*TRIANGLE_EXTENSIONS, *SURFACE_EXTENSIONS}))
    if suffix in (".wrl", ".x3dv") and args.n is not None:
        raise MeshFileError(
            out, f"{suffix} holds the Lattice mesh; -n needs one of {surface_formats}"
        )
    lattice_output = suffix in LATTICE_EXTENSIONS and not (suffix == ".x3d" and args.n is not None)
    if not lattice_output and suffix not in surface_formats:
        raise MeshFileError(
            out,
            f"cannot write {suffix!r}: Lattice mesh formats {LATTICE_EXTENSIONS}, "
            f"surface formats {surface_formats}",
        )
    source = Path(args.input)
    units = args.units or "mm"
    if source.suffix.lower() == ".lat":
        from lattice_core import codec

        mesh, info = codec.decode_with_info(source.read_bytes())
        units = args.units or info.units
    elif source.suffix.lower() in LATTICE_EXTENSIONS:
        mesh = import_lattice(source)
    else:
        mesh = load(source)
    if lattice_output:
        export_lattice(mesh, out, units=units)
        print(f"wrote {out}: Lattice mesh, {mesh.n_vertices} vertices, {mesh.n_faces} faces")
        return 0
    from lattice_core import round_mesh

    tri = round_mesh(mesh).tessellate(args.n or DEFAULT_TESSELLATION)
    if suffix in SURFACE_EXTENSIONS:
        export_surface(tri, out, units=units)
    else:
        write_triangles(tri, out)
    print(f"wrote {out}: {len(tri.faces)} triangles, {len(tri.vertices)} vertices")
    return 0
