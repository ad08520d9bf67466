"""``lattice reconstruct`` and ``lattice slices`` (registered in pyproject.toml's
``lattice.commands`` entry points).

Each ``add_*`` function receives its argparse sub-parser. Volume and reconstruction errors print
``lattice: error: <message>`` on stderr and exit with status 2; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

from lattice_core.atomic import atomic_write
from lattice_core.volume.bounded import MAX_VOLUME_BYTES
from lattice_core.volume.data import VolumeError


def _triple(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not three comma-separated numbers") from None
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"{text!r} must be three comma-separated numbers X,Y,Z")
    return values[0], values[1], values[2]


def _pair(text: str) -> tuple[float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not two comma-separated numbers") from None
    if len(values) != 2:
        raise argparse.ArgumentTypeError(f"{text!r} must be CENTER,WIDTH")
    return values[0], values[1]


_UNITS = {"": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}


def byte_size(text: str) -> int:
    """``"2G"``, ``"512M"``, ``"64KiB"`` or ``"1000000"`` as bytes (K, M, G, T: powers of 1024)."""
    match = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([kmgt]?)(?:i?b)?\s*", text.lower())
    if match is None:
        raise argparse.ArgumentTypeError(f"{text!r} is not a size such as 2G, 512M or 1000000")
    value = int(float(match.group(1)) * _UNITS[match.group(2)])
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be at least one byte")
    return value


def _add_volume_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "volume",
        metavar="VOLUME",
        help="DICOM folder or .zip, .nii/.nii.gz, .nrrd/.nhdr, .mhd/.mha, .raw, .npy",
    )
    group = parser.add_argument_group("reading")
    group.add_argument("--modality", choices=("CT", "MR"), help="override the volume's modality")
    group.add_argument("--spacing", type=_triple, metavar="SI,SJ,SK", help="mm, for .npy/.raw")
    group.add_argument("--series", type=int, metavar="N", help="DICOM SeriesNumber to read")
    group.add_argument(
        "--fill-missing", action="store_true", help="interpolate missing DICOM slices"
    )
    group.add_argument(
        "--max-volume-bytes",
        type=byte_size,
        default=MAX_VOLUME_BYTES,
        metavar="SIZE",
        help="refuse volumes whose voxels would take more (default 2G; K/M/G suffixes)",
    )


class _StderrProgress:
    """Prints ``prog: stage NN%`` lines on stderr, at most one per 10 % step of a stage."""

    def __init__(self, prog: str, quiet: bool) -> None:
        self.prog, self.quiet = prog, quiet
        self.last: tuple[str, int] | None = None

    def __call__(self, stage: str, fraction: float) -> None:
        if self.quiet:
            return
        bucket = int(fraction * 10)
        if self.last == (stage, bucket):
            return
        self.last = (stage, bucket)
        print(f"{self.prog}: {stage} {bucket * 10}%", file=sys.stderr, flush=True)


def _fail(message: str) -> int:
    print(f"lattice: error: {message}", file=sys.stderr)
    return 2


def _read(args: argparse.Namespace, progress):
    from lattice_core.volume.readers import read_volume

    return read_volume(
        args.volume,
        spacing=args.spacing,
        modality=args.modality,
        series=args.series,
        fill_missing=args.fill_missing,
        progress=progress,
        max_bytes=args.max_volume_bytes,
    )


# -- reconstruct ------------------------------------------------------------------------------


def add_reconstruct(parser: argparse.ArgumentParser) -> None:
    """CT/MR volume -> Lattice mesh"""
    parser.description = (
        "Segment a structure of a CT/MR volume, build its closed surface in the volume's world "
        "millimetres and convert it to a Lattice mesh (.lat)."
    )
    _add_volume_options(parser)
    parser.add_argument("-o", "--output", type=Path, metavar="OUT.lat", help="Lattice mesh file")
    parser.add_argument(
        "--dense",
        type=Path,
        metavar="DENSE.ply",
        help="also write the dense surface (.ply/.obj/.stl/.off)",
    )
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--threshold", type=float, metavar="V", help="iso level (HU for CT)")
    what.add_argument("--preset", choices=("bone", "skin"), help="CT HU or MR percentile preset")
    what.add_argument(
        "--contours", type=Path, metavar="POINTS.json", help="character points per slice"
    )
    seg = parser.add_argument_group("segmentation")
    seg.add_argument("--seed", type=_triple, metavar="X,Y,Z", help="world mm inside the structure")
    seg.add_argument(
        "--all-components", action="store_true", help="keep every component (default: largest)"
    )
    seg.add_argument("--fill-cavities", action="store_true", help="drop enclosed inner surfaces")
    surf = parser.add_argument_group("surface")
    surf.add_argument("--method", choices=("marching_cubes", "contours"), default="marching_cubes")
    surf.add_argument("--axis", default="z", help="slice axis for --method contours (x, y, z)")
    surf.add_argument(
        "--smooth", type=int, metavar="N", help="Taubin iterations (default 10; 0 for contours)"
    )
    surf.add_argument("--step", type=int, default=1, metavar="N", help="marching-cubes step")
    conv = parser.add_argument_group("conversion").add_mutually_exclusive_group()
    conv.add_argument("--tolerance", type=float, metavar="REL", help="RMS / bounding diagonal")
    conv.add_argument("--faces", type=int, metavar="N", help="lattice triangle budget")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    parser.set_defaults(func=_run_reconstruct)


def _run_reconstruct(args: argparse.Namespace) -> int:
    from lattice_core.volume.reconstruct import convert_surface, reconstruct_surface_with_info

    if args.output is None and args.dense is None:
        return _fail("give -o OUT.lat, --dense DENSE.ply, or both")
    progress = _StderrProgress("reconstruct", args.quiet or args.json)
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    try:
        volume = _read(args, progress)
        times["read"] = time.perf_counter() - t0
        surface = reconstruct_surface_with_info(
            volume,
            threshold=args.threshold,
            preset=args.preset,
            contours=args.contours,
            seed=args.seed,
            largest=not args.all_components,
            fill_cavities=args.fill_cavities,
            method=args.method,
            axis=args.axis,
            smoothing=args.smooth,
            step=args.step,
            progress=progress,
        )
    except VolumeError as exc:
        return _fail(str(exc))
    times["surface"] = time.perf_counter() - t0 - times["read"]
    out: dict = {
        "volume": {
            "shape": list(volume.shape),
            "spacing_mm": [round(float(s), 6) for s in volume.spacing],
            "modality": volume.modality,
            "format": volume.metadata.get("format"),
            "space": volume.metadata.get("space"),
        },
        "surface": dict(surface.info),
    }
    if args.dense is not None:
        from lattice_core.io import write_triangles

        write_triangles(surface, args.dense)
        out["dense"] = str(args.dense)
    if args.output is not None:
        t1 = time.perf_counter()
        try:
            result = convert_surface(
                surface, volume, tolerance=args.tolerance, max_faces=args.faces, progress=progress
            )
        except ValueError as exc:
            return _fail(f"conversion failed: {exc}")
        atomic_write(args.output, result.data)
        times["convert"] = time.perf_counter() - t1
        out["output"] = str(args.output)
        out["bytes"] = len(result.data)
        out["conversion"] = result.report.as_dict()
        out["conversion"].pop("clean", None)
    times["total"] = time.perf_counter() - t0
    out["seconds"] = {k: round(v, 3) for k, v in times.items()}
    if args.json:
        print(json.dumps(out))
        return 0
    info = surface.info
    mesh = info["mesh"]
    lo, hi = info["bounds_mm"]
    size = " x ".join(f"{b - a:.1f}" for a, b in zip(lo, hi, strict=True))
    print(f"volume {volume}")
    level = f" at level {info['level']:g}" if "level" in info else ""
    print(
        f"dense surface ({info['method']}{level}): {mesh['vertices']} vertices, {mesh['faces']} "
        f"triangles, {mesh['components']} component(s), closed={mesh['closed']}, {size} mm"
    )
    if args.dense is not None:
        print(f"wrote {args.dense}")
    if args.output is not None:
        print(result.report.summary())
        print(f"wrote {args.output}: {len(result.data)} bytes")
    print(f"{times['total']:.1f} s")
    return 0


# -- slices -------------------------------------------------------------------------------------


def add_slices(parser: argparse.ArgumentParser) -> None:
    """volume slice -> PNG with its placement"""
    parser.description = (
        "Write one slice of a volume as a PNG with a window, and beside it a .json with the "
        "slice's placement in world (model) millimetres."
    )
    _add_volume_options(parser)
    parser.add_argument("--axis", default="z", help="slice normal: x, y or z (index axes i, j, k)")
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--index", type=int, metavar="K", help="slice index")
    where.add_argument("--mm", type=float, metavar="P", help="plane position in mm along the axis")
    parser.add_argument("--window", type=_pair, metavar="CENTER,WIDTH", help="grey window")
    parser.add_argument("-o", "--output", type=Path, required=True, metavar="SLICE.png")
    parser.add_argument("--json", action="store_true", help="print the placement JSON on stdout")
    parser.set_defaults(func=_run_slices)


def _run_slices(args: argparse.Namespace) -> int:
    from lattice_core.volume.slices import extract_slice, write_slice_png

    try:
        volume = _read(args, None)
        image = extract_slice(
            volume, axis=args.axis, index=args.index, position_mm=args.mm, window=args.window
        )
        png, sidecar = write_slice_png(image, args.output, volume)
    except VolumeError as exc:
        return _fail(str(exc))
    if args.json:
        print(json.dumps(image.sidecar(png.name, volume)))
    else:
        h, w = image.pixels.shape
        print(f"wrote {png} ({w}x{h}, axis {args.axis}, index {image.index}) and {sidecar}")
    return 0
