"""Rate-distortion of Lattice conversion against Draco, alone and after QEM simplification.

For every mesh in ../shared/data/meshes (or --data), in one run and with one distance code
(lattice_core.distance: METRO-style, area-weighted samples on both sides, exact point-to-triangle
distances, relative to the input's bounding-box diagonal):

* Draco on the dense mesh: DracoPy, compression level 10, quantisation 7..14 bits;
* QEM + Draco: fast-simplification at 50..99 % reduction, then Draco as above;
* Lattice: ``convert_with_report`` at several tolerances; the .lat bytes; its surface
  tessellated at n = 8. Then, at each RMS budget where the cheapest Lattice entry misses the
  best Draco-based entry's Hausdorff distance, a conversion asked for both (``tolerance`` and
  ``hausdorff``).

Prints a table of the fewest bytes each reaches at RMS budgets of 0.1 %, 0.05 % and 0.02 % of the
diagonal, the Lattice entry additionally required to have a Hausdorff distance no worse than the
best Draco-based entry's, and the ratio; writes a PNG of bytes against RMS and a JSON of all points.
Also times the conversion of a ~100,000-face mesh (a real mesh subdivided twice) with a
tolerance, with a tolerance and a Hausdorff bound, and at a fixed face count (wall and CPU
seconds), and the clinical row: the smooth mandible within 0.25 mm everywhere in <= 2 KB.

    .venv/bin/python bench/compression.py [--data DIR] [--out DIR] [--meshes a.obj b.stl]
        [--no-speed] [--no-clinical] [--only-rows]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lattice_core.clean import clean_mesh  # noqa: E402
from lattice_core.convert import convert_with_report  # noqa: E402
from lattice_core.dense import read_dense  # noqa: E402
from lattice_core.distance import ClosestPointQuery, surface_distance  # noqa: E402

DRACO_BITS = range(7, 15)
QEM_REDUCTIONS = (0.5, 0.75, 0.9, 0.95, 0.97, 0.98, 0.99)
TOLERANCES = (0.002, 0.001, 0.0007, 0.0005, 0.0003, 0.0002, 0.00015)
BUDGETS = (0.001, 0.0005, 0.0002)
ANATOMICAL = (
    "mandible_artisynth_jaw_smooth.obj",
    "mandible_artisynth_jaw_raw.obj",
    "vertebra_c3_artisynth.obj",
    "skull_low_resolution.obj",
    "calcaneus_left_vhf.stl",
    "patella_left_vhf.stl",
    "maxilla_artisynth.obj",
)
# The clinical row: the smooth mandible (about 166 mm across) within half a typical cone-beam
# CT voxel everywhere, in at most 2 KB.
CLINICAL_MESH = "mandible_artisynth_jaw_smooth.obj"
CLINICAL_HAUSDORFF_MM = 0.25
CLINICAL_BYTES = 2048


def _default_data() -> Path:
    env = os.environ.get("LATTICE_SHARED_DATA")
    return Path(env) if env else ROOT.parent / "shared" / "data"


def _draco_points(v, f, ref, query, label, n_samples):
    import DracoPy

    out = []
    for bits in DRACO_BITS:
        data = DracoPy.encode(v, f, quantization_bits=bits, compression_level=10)
        decoded = DracoPy.decode(data)
        dv = np.asarray(decoded.points, dtype=np.float64)
        df = np.asarray(decoded.faces, dtype=np.int64).reshape(-1, 3)
        d = surface_distance(dv, df, *ref, n_samples=n_samples, reference_query=query)
        out.append(
            {
                "method": label,
                "setting": f"q{bits}",
                "faces": len(df),
                "bytes": len(data),
                "rms": d.rel_rms,
                "hausdorff": d.rel_hausdorff,
            }
        )
    return out


def bench_mesh(path: Path, n_samples: int) -> dict:
    """All points of one mesh; an exception becomes an ``error`` entry (the pool keeps going)."""
    try:
        return _bench_mesh(path, n_samples)
    except Exception as exc:
        import traceback

        return {
            "mesh": path.name,
            "error": f"{type(exc).__name__}: {exc}",
            "traceback": traceback.format_exc(),
            "points": [],
            "faces": 0,
        }


def _bench_mesh(path: Path, n_samples: int) -> dict:
    import fast_simplification

    t0 = time.perf_counter()
    raw_v, raw_f = read_dense(path)
    cleaned = clean_mesh(raw_v, raw_f)
    v, f = np.asarray(cleaned.vertices), np.asarray(cleaned.faces)
    ref = (v, f)
    query = ClosestPointQuery(v, f)
    points = _draco_points(v, f, ref, query, "draco", n_samples)
    for reduction in QEM_REDUCTIONS:
        qv, qf = fast_simplification.simplify(
            np.array(v), np.array(f, dtype=np.int64), target_reduction=reduction
        )
        points += _draco_points(qv, qf, ref, query, f"qem{int(reduction * 100)}+draco", n_samples)
    points += [_lattice_point(path.name, v, f, tol, None, n_samples) for tol in TOLERANCES]
    # At every budget where the cheapest Lattice entry within it misses the best Draco-based
    # entry's Hausdorff distance, the conversion is asked for both bounds (which can cost less
    # than the tighter tolerance that happens to meet both).
    for budget in BUDGETS:
        anchor = best_at(points, budget)
        cheapest = best_at(points, budget, lattice=True)
        if anchor and cheapest and cheapest["hausdorff"] > anchor["hausdorff"]:
            points.append(_lattice_point(path.name, v, f, budget, anchor["hausdorff"], n_samples))
    print(
        f"[bench] {path.name} done in {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True
    )
    return {
        "mesh": path.name,
        "faces": len(f),
        "points": points,
        "seconds": time.perf_counter() - t0,
    }


def _lattice_point(
    name: str, v, f, tolerance: float, hausdorff: float | None, n_samples: int
) -> dict:
    r = convert_with_report(
        v, f, tolerance=tolerance, hausdorff=hausdorff, n_samples=n_samples
    ).report
    bound = "" if hausdorff is None else f"+H{hausdorff * 100:.3f}%"
    # A mesh's conversions take up to twenty minutes together: say each one.
    print(
        f"[bench] {name}: lattice tol {tolerance:g}{bound}: {r.bytes} B, RMS "
        f"{r.rel_rms * 100:.4f} %, H {r.rel_hausdorff * 100:.4f} %, {r.seconds:.0f} s",
        file=sys.stderr,
        flush=True,
    )
    return {
        "method": "lattice",
        "setting": f"tol{tolerance:g}{bound}",
        "faces": r.lattice_faces,
        "vertices": r.lattice_vertices,
        "bytes": r.bytes,
        "rms": r.rel_rms,
        "hausdorff": r.rel_hausdorff,
        "seconds": r.seconds,
        "bits": r.position_bits,
        "creases": r.creases,
        "tries": r.tries,
    }


def best_at(points, budget, max_hausdorff=None, lattice=False):
    """Fewest-bytes point with RMS <= budget (and Hausdorff <= max_hausdorff if given)."""
    ok = [
        p
        for p in points
        if (p["method"] == "lattice") == lattice
        and p["rms"] <= budget
        and (max_hausdorff is None or p["hausdorff"] <= max_hausdorff)
    ]
    return min(ok, key=lambda p: p["bytes"]) if ok else None


def table(results) -> str:
    head = "| mesh | budget | best Draco-based (setting) | B | H % | Lattice B (RMS only) |"
    head += " Lattice B (H <=) | H % | ratio |\n|---|---|---|---|---|---|---|---|---|"
    lines = [head]
    for res in results:
        for budget in BUDGETS:
            anchor = best_at(res["points"], budget)
            lat_rms = best_at(res["points"], budget, lattice=True)
            if anchor is None:
                lines.append(f"| {res['mesh']} | {budget * 100:g} % | not reached | | | | | | |")
                continue
            lat = best_at(res["points"], budget, anchor["hausdorff"], lattice=True)
            ratio = f"{lat['bytes'] / anchor['bytes']:.2f}" if lat else "n.r."
            lines.append(
                f"| {res['mesh']} | {budget * 100:g} % | {anchor['method']} {anchor['setting']} "
                f"| {anchor['bytes']} | {anchor['hausdorff'] * 100:.3f} "
                f"| {lat_rms['bytes'] if lat_rms else 'n.r.'} "
                f"| {lat['bytes'] if lat else 'n.r.'} "
                f"| {lat['hausdorff'] * 100:.3f} | {ratio} |"
                if lat
                else f"| {res['mesh']} | {budget * 100:g} % | {anchor['method']} "
                f"{anchor['setting']} | {anchor['bytes']} | {anchor['hausdorff'] * 100:.3f} "
                f"| {lat_rms['bytes'] if lat_rms else 'n.r.'} | n.r. | | n.r. |"
            )
    return "\n".join(lines)


def lattice_curve(results) -> str:
    lines = [
        "| mesh | tolerance | V | F | creases | bits | bytes | RMS % | H % | s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for res in results:
        for p in res["points"]:
            if p["method"] == "lattice":
                lines.append(
                    f"| {res['mesh']} | {p['setting'][3:]} | {p['vertices']} | {p['faces']} "
                    f"| {p['creases']} | {p['bits']} | {p['bytes']} | {p['rms'] * 100:.4f} "
                    f"| {p['hausdorff'] * 100:.4f} | {p['seconds']:.1f} |"
                )
    return "\n".join(lines)


def plot(results, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(results)
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 4 * rows), squeeze=False)
    for ax, res in zip(axes.ravel(), results, strict=False):
        pts = res["points"]
        groups = {
            "Draco (dense)": [p for p in pts if p["method"] == "draco"],
            "QEM + Draco": [p for p in pts if p["method"].startswith("qem")],
            "Lattice": [p for p in pts if p["method"] == "lattice"],
        }
        for (label, group), marker in zip(groups.items(), ("s", ".", "o"), strict=True):
            if group:
                ax.scatter(
                    [p["rms"] * 100 for p in group],
                    [p["bytes"] for p in group],
                    label=label,
                    marker=marker,
                    s=18 if marker != "." else 8,
                )
        for budget in BUDGETS:
            ax.axvline(budget * 100, color="0.8", lw=0.8, zorder=0)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("symmetric RMS, % of diagonal")
        ax.set_ylabel("bytes")
        ax.set_title(f"{res['mesh']} ({res['faces']} faces)", fontsize=9)
        ax.grid(True, which="both", alpha=0.2)
        ax.legend(fontsize=7)
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def speed_row(data: Path) -> str:
    import trimesh

    raw_v, raw_f = read_dense(data / "meshes" / "patella_left_vhf.stl")
    c = clean_mesh(raw_v, raw_f)
    v, f = trimesh.remesh.subdivide(*trimesh.remesh.subdivide(c.vertices, c.faces))
    rows = []
    # The Hausdorff bound binds: the tolerance alone gives 0.39 % there.
    settings = (
        {"tolerance": 0.001},
        {"tolerance": 0.001, "hausdorff": 0.0025},
        {"max_faces": 1000},
    )
    for kwargs in settings:
        t, cpu = time.perf_counter(), time.process_time()
        r = convert_with_report(v, f, **kwargs).report
        rows.append(
            f"| patella subdivided x16 | {len(f)} | {kwargs} | {r.lattice_faces} | {r.bytes} "
            f"| {r.rel_rms * 100:.4f} | {r.rel_hausdorff * 100:.4f} | {r.reached} "
            f"| {time.perf_counter() - t:.1f} | {time.process_time() - cpu:.1f} |"
        )
    head = "| mesh | dense faces | setting | lattice F | bytes | RMS % | H % | reached | seconds "
    head += "| CPU s |\n|---|---|---|---|---|---|---|---|---|---|"
    return head + "\n" + "\n".join(rows)


def clinical_row(data: Path) -> str:
    """The smooth mandible at Hausdorff <= 0.25 mm (and 0.1 % RMS): bytes against 2 KB."""
    raw_v, raw_f = read_dense(data / "meshes" / CLINICAL_MESH)
    c = clean_mesh(raw_v, raw_f)
    v, f = np.asarray(c.vertices), np.asarray(c.faces)
    diagonal = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    bound = CLINICAL_HAUSDORFF_MM / diagonal
    t, cpu = time.perf_counter(), time.process_time()
    r = convert_with_report(v, f, tolerance=0.001, hausdorff=bound, units="mm").report
    head = "| mesh | diagonal mm | asked | bytes (target) | RMS mm | H mm | reached | reason "
    head += "| seconds | CPU s |\n|---|---|---|---|---|---|---|---|---|---|"
    row = (
        f"| {CLINICAL_MESH} | {diagonal:.1f} | RMS 0.1 %, H {CLINICAL_HAUSDORFF_MM} mm "
        f"({bound * 100:.3f} %) | {r.bytes} (<= {CLINICAL_BYTES}) | {r.rms:.3f} "
        f"| {r.hausdorff:.3f} | {r.reached and r.bytes <= CLINICAL_BYTES} | {r.reason} "
        f"| {time.perf_counter() - t:.1f} | {time.process_time() - cpu:.1f} |"
    )
    return head + "\n" + row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=_default_data(), help="shared data folder")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out", help="output folder")
    parser.add_argument("--meshes", nargs="*", help="file names to run (default: all)")
    parser.add_argument("--samples", type=int, default=60_000, help="samples per side")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--no-speed", action="store_true", help="skip the 100k-face timing row")
    parser.add_argument("--no-clinical", action="store_true", help="skip the clinical row")
    parser.add_argument("--only-rows", action="store_true", help="only the speed and clinical rows")
    args = parser.parse_args()
    folder = args.data / "meshes"
    if not folder.is_dir():
        print(f"no meshes at {folder} (set --data or LATTICE_SHARED_DATA)", file=sys.stderr)
        return 2
    paths = sorted(
        p for p in folder.iterdir() if p.suffix.lower() in (".obj", ".stl", ".vtk", ".ply", ".off")
    )
    if args.meshes:
        paths = [p for p in paths if p.name in args.meshes]
    if args.only_rows:
        paths = []
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
        results = pool.starmap(bench_mesh, [(p, args.samples) for p in paths])
    (args.out / "compression.json").write_text(json.dumps(results, indent=1))
    for res in results:
        if "error" in res:
            print(f"{res['mesh']}: failed: {res['error']}\n{res['traceback']}", file=sys.stderr)
    results = [r for r in results if "error" not in r]
    if results:
        plot(results, args.out / "compression.png")
    print("## Fewest bytes at RMS budgets (Lattice also needs Hausdorff <= the Draco entry's)\n")
    print(table(results))
    print("\n## Lattice points\n")
    print(lattice_curve(results))
    if not args.no_speed:
        print("\n## Conversion speed (about 100,000 faces)\n")
        print(speed_row(args.data))
    if not args.no_clinical:
        print("\n## Clinical row\n")
        print(clinical_row(args.data))
    print(f"\n{time.perf_counter() - t0:.0f} s; plot {args.out / 'compression.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
