"""Volume -> .lat timing table: the head phantom at the seed's CT size and the real headsq scan.

Each row reads the volume from disk (the phantom is written once as raw NRRD first, so reading is
timed like a real file), segments it, builds the dense surface (marching cubes + Taubin), converts
it to a Lattice mesh (``lattice_core.convert``, default tolerance) and writes the .lat file.
Columns: seconds per step and in total (target: under 60 s for 512 x 512 x 100), dense
triangles, .lat bytes, lattice faces, the conversion's RMS / Hausdorff against the dense surface
(% of the bounding diagonal), and for the phantom the distance of the dense surface and of the
rounded Lattice surface (tessellated, n = 8) to the analytic surface (RMS / max, in voxels of the
largest spacing).

    .venv/bin/python bench/reconstruct.py [--phantom-shape 512 512 100] [--skip-headsq]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lattice_core.volume import head_phantom, read_volume, reconstruct_surface_with_info, write_nrrd
from lattice_core.volume.reconstruct import (
    convert_surface,
)

DATA = Path(
    os.environ.get("LATTICE_SHARED_DATA") or Path(__file__).resolve().parents[2] / "shared" / "data"
)


class Progress:
    """Stage changes on stderr, so long runs show where they are."""

    def __init__(self, label: str) -> None:
        self.label, self.stage, self.t0 = label, None, time.perf_counter()

    def __call__(self, stage: str, fraction: float) -> None:
        if stage != self.stage:
            self.stage = stage
            elapsed = time.perf_counter() - self.t0
            print(f"  [{self.label}] {elapsed:6.1f} s  {stage}", file=sys.stderr, flush=True)


def run_case(label, path, options, geometry=None, surface_name=None) -> dict:
    progress = Progress(label)
    t0 = time.perf_counter()
    volume = read_volume(path, **options.pop("read", {}))
    t_read = time.perf_counter() - t0
    dense = reconstruct_surface_with_info(volume, progress=progress, **options)
    t_dense = time.perf_counter() - t0 - t_read
    row = {
        "case": label,
        "shape": "x".join(map(str, volume.shape)),
        "read": t_read,
        "dense": t_dense,
        "triangles": len(dense.faces),
        "closed": dense.info["mesh"]["closed"],
    }
    voxel = float(volume.spacing.max())
    if geometry is not None:
        d = np.abs(geometry.distance(surface_name, dense.vertices))
        row["dense_err"] = f"{np.sqrt((d**2).mean()) / voxel:.3f}/{d.max() / voxel:.2f}"
    t1 = time.perf_counter()
    try:
        result = convert_surface(dense, volume, progress=progress)
    except ValueError as exc:  # LatticeMeshError, CodecError: report the row, keep going
        row["convert"] = time.perf_counter() - t1
        row["error"] = f"conversion failed: {exc}"
        row["total"] = time.perf_counter() - t0
        return row
    with tempfile.NamedTemporaryFile(suffix=".lat", delete=False) as fh:
        fh.write(result.data)
    os.unlink(fh.name)
    row["convert"] = time.perf_counter() - t1
    row["bytes"] = len(result.data)
    row["lat_faces"] = result.mesh.n_faces
    row["rms_hd"] = f"{result.report.rel_rms * 100:.3f}/{result.report.rel_hausdorff * 100:.3f}"
    if geometry is not None:
        from lattice_core import round_mesh

        tri = round_mesh(result.mesh).tessellate(8)
        d = np.abs(geometry.distance(surface_name, tri.vertices))
        row["lat_err"] = f"{np.sqrt((d**2).mean()) / voxel:.3f}/{d.max() / voxel:.2f}"
    row["total"] = time.perf_counter() - t0
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--phantom-shape", type=int, nargs=3, default=[512, 512, 100])
    parser.add_argument("--skip-headsq", action="store_true")
    args = parser.parse_args()

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        shape = tuple(args.phantom_shape)
        t0 = time.perf_counter()
        phantom, geometry = head_phantom(shape, progress=Progress("phantom"))
        path = Path(tmp) / "phantom.nrrd"
        write_nrrd(path, phantom, encoding="raw")
        print(f"phantom {shape} built and written in {time.perf_counter() - t0:.1f} s (not timed "
              "below)", file=sys.stderr)  # fmt: skip
        del phantom
        cases = [
            ("phantom skin", {"read": {"modality": "CT"}, "preset": "skin",
                              "fill_cavities": True}, "skin"),
            ("phantom bone", {"read": {"modality": "CT"}, "preset": "bone", "largest": False},
             "bone"),
        ]  # fmt: skip
        for label, options, surface in cases:
            rows.append(run_case(label, path, options, geometry, surface))
    headsq = DATA / "volumes" / "headsq" / "quarter.nhdr"
    if not args.skip_headsq and headsq.exists():
        rows.append(run_case("headsq skin 500", headsq, {"threshold": 500.0}))
        rows.append(run_case("headsq bone 1150", headsq, {"threshold": 1150.0}))
    elif not args.skip_headsq:
        print(f"note: {headsq} absent; headsq rows skipped", file=sys.stderr)

    columns = [("case", "{}"), ("shape", "{}"), ("read", "{:.2f}"), ("dense", "{:.2f}"),
               ("convert", "{:.2f}"), ("total", "{:.2f}"), ("triangles", "{:,}"),
               ("closed", "{}"), ("bytes", "{:,}"), ("lat_faces", "{}"), ("rms_hd", "{}"),
               ("dense_err", "{}"), ("lat_err", "{}")]  # fmt: skip
    table = [[fmt.format(r[c]) if c in r else "-" for c, fmt in columns] for r in rows]
    widths = [max(len(c), *(len(t[i]) for t in table)) for i, (c, _) in enumerate(columns)]
    print("  ".join(c.ljust(w) for (c, _), w in zip(columns, widths, strict=True)))
    for t in table:
        print("  ".join(v.ljust(w) for v, w in zip(t, widths, strict=True)))
    for r in rows:
        if "error" in r:
            print(f"{r['case']}: {r['error']}")
    print("seconds: read / dense (segment, marching cubes, smoothing) / convert / total; "
          "rms_hd: conversion RMS/Hausdorff vs dense, % of diagonal; dense_err, lat_err: "
          "RMS/max distance to the analytic surface in voxels")  # fmt: skip


if __name__ == "__main__":
    main()
