"""``lattice convert``: a dense mesh file in, a ``.lat`` file out, the report on the terminal.

A bound asked for (``--tolerance``, ``--hausdorff``) is met, or the command writes nothing,
says the closest it reached and what stopped it, and exits with :data:`EXIT_NOT_REACHED`
(``--best-effort`` writes the closest lattice all the same).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from lattice_core.atomic import atomic_write
from lattice_core.convert.search import MIN_FACES, convert_with_report
from lattice_core.dense import DENSE_EXTENSIONS, read_dense
from lattice_core.topology import LatticeMeshError
from lattice_core.units import DEFAULT_UNITS, UNIT_TO_METRES

#: Exit status when a bound asked for is not reached (input errors exit with 2).
EXIT_NOT_REACHED = 1


def add_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``lattice convert`` (registered lazily by :mod:`lattice_core.cli`)."""
    parser.add_argument(
        "input", metavar="DENSE", help=f"dense mesh ({', '.join(DENSE_EXTENSIONS)})"
    )
    parser.add_argument("-o", "--output", required=True, type=Path, help="output .lat file")
    size = parser.add_mutually_exclusive_group()
    size.add_argument(
        "--tolerance",
        type=_fraction,
        help="wanted RMS distance relative to the bounding-box diagonal (default 0.001 = 0.1 %%)",
    )
    size.add_argument("--faces", type=_face_count, help="lattice triangle count (before quads)")
    parser.add_argument(
        "--hausdorff",
        type=_fraction,
        help="also bound the maximum distance (relative to the diagonal, e.g. 0.004 = 0.4 %%)",
    )
    parser.add_argument("--no-features", action="store_true", help="no crease detection")
    parser.add_argument("--no-quads", action="store_true", help="keep an all-triangle lattice")
    parser.add_argument(
        "--keep", choices=("all", "largest"), default="all", help="components to keep"
    )
    parser.add_argument(
        "--units",
        choices=sorted(UNIT_TO_METRES),
        default=DEFAULT_UNITS,
        help=f"length unit of the input's coordinates (default {DEFAULT_UNITS}); the .lat file "
        "records it and the report's distances are in it",
    )
    parser.add_argument(
        "--best-effort",
        action="store_true",
        help="write the closest lattice even when a bound is not reached (exit status 0)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the samplers")
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object")
    parser.set_defaults(func=_run_convert)


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0 < value < 1:
        raise argparse.ArgumentTypeError(f"must be in (0, 1) (0.001 = 0.1 %), got {value}")
    return value


def _face_count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < MIN_FACES:
        raise argparse.ArgumentTypeError(f"must be >= {MIN_FACES}, got {value}")
    return value


def _run_convert(args: argparse.Namespace) -> int:
    if args.output.suffix.lower() != ".lat":
        raise LatticeMeshError(f"{args.output}: output must be a .lat file")
    vertices, faces = read_dense(args.input)
    last = {"stage": None}

    def progress(stage: str, fraction: float) -> None:
        if stage != last["stage"] or fraction >= 1.0:
            print(f"[convert] {stage} {fraction * 100:3.0f} %", file=sys.stderr, flush=True)
            last["stage"] = stage

    result = convert_with_report(
        vertices,
        faces,
        args.tolerance,
        args.faces,
        features=not args.no_features,
        quads=not args.no_quads,
        progress=progress,
        seed=args.seed,
        keep=args.keep,
        metadata={"source": Path(args.input).name},
        hausdorff=args.hausdorff,
        units=args.units,
    )
    report = result.report
    # A bound asked for is a bound met: a lattice that misses one is written only on request.
    write = report.reached or args.best_effort
    if write:
        atomic_write(args.output, result.data)
    if args.json:
        print(json.dumps({"output": str(args.output) if write else None, **report.as_dict()}))
    else:
        print(report.clean.summary(), file=sys.stderr)
        default = " (the default; --units says otherwise)" if args.units == DEFAULT_UNITS else ""
        print(f"units: {args.units}{default}", file=sys.stderr)
        print(f"wrote {args.output}" if write else f"{args.output} not written")
        print(report.summary())
    if report.reached:
        return 0
    asked = [f"RMS <= {report.tolerance:g}"] if report.tolerance is not None else []
    if report.hausdorff_bound is not None:
        asked.append(f"Hausdorff <= {report.hausdorff_bound:g}")
    print(
        f"lattice convert: not reached: {' and '.join(asked)} (of the diagonal) asked; the "
        f"closest lattice has RMS {report.rel_rms:.4g} and Hausdorff "
        f"{report.rel_hausdorff:.4g} in {report.bytes} bytes; stopped by {report.reason}. "
        + (
            "Written all the same (--best-effort)."
            if args.best_effort
            else "Nothing written: loosen the bounds, or --best-effort writes the closest."
        ),
        file=sys.stderr,
    )
    return 0 if args.best_effort else EXIT_NOT_REACHED
