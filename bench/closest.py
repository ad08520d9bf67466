"""Exact closest points on a triangle mesh: lattice_core.closest against VTK's static cell locator.

Every distance the conversion measures (fitting targets, METRO samples) is a closest-point
query, so their speed sets the conversion's. For each mesh: queries near the surface (the
fitting case: mesh vertices jittered by 0.1 % of the diagonal) and far from it (uniform in the
box grown by 30 %), the build and query seconds of both, the ratio, and the largest difference
of the distances (both are exact, so it is rounding).

    .venv/bin/python bench/closest.py [--data DIR] [--points N]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lattice_core.clean import clean_mesh  # noqa: E402
from lattice_core.dense import read_dense  # noqa: E402
from lattice_core.distance import ClosestPointQuery  # noqa: E402


def _vtk_distances(vertices, faces, points):
    import pyvista as pv

    cells = np.hstack([np.full((len(faces), 1), 3), faces]).ravel()
    mesh = pv.PolyData(vertices, cells)
    t = time.perf_counter()
    _, closest = mesh.find_closest_cell(points, return_closest_point=True)
    return time.perf_counter() - t, np.linalg.norm(closest - points, axis=1)


def _meshes(data: Path):
    names = (
        "mandible_artisynth_jaw_smooth.obj",
        "skull_low_resolution.obj",
        "patella_left_vhf.stl",
    )
    for name in names:
        path = data / "meshes" / name
        if path.exists():
            cleaned = clean_mesh(*read_dense(path))
            yield name, cleaned.vertices, cleaned.faces


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--points", type=int, default=100_000)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    ClosestPointQuery(np.eye(3), np.array([[0, 1, 2]]))(np.zeros((1, 3)))  # compile or load
    rows = []
    meshes = list(_meshes(args.data))
    if not meshes:
        print(f"no meshes under {args.data}; measuring a generated sphere", file=sys.stderr)
        import trimesh

        sphere = trimesh.creation.icosphere(subdivisions=6)
        meshes = [("icosphere(6)", np.asarray(sphere.vertices), np.asarray(sphere.faces))]
    for name, v, f in meshes:
        diag = float(np.linalg.norm(np.ptp(v, axis=0)))
        near = v[rng.integers(len(v), size=args.points)]
        near = near + rng.normal(size=near.shape) * 0.001 * diag
        far = rng.uniform(v.min(0) - 0.3 * diag, v.max(0) + 0.3 * diag, size=(args.points, 3))
        t = time.perf_counter()
        query = ClosestPointQuery(v, f)
        build = time.perf_counter() - t
        for label, points in (("near", near), ("far", far)):
            t = time.perf_counter()
            ours = query(points)[2]
            ours_s = time.perf_counter() - t
            vtk_s, theirs = _vtk_distances(v, f, points)
            rows.append(
                f"| {name} | {len(f)} | {label} | {build:.3f} | {ours_s:.3f} | {vtk_s:.3f} "
                f"| {vtk_s / ours_s:.1f} | {np.abs(ours - theirs).max() / diag:.1e} |"
            )
    print(f"{args.points} query points per row\n")
    print(
        "| mesh | faces | points | build s | query s | VTK query s | VTK / ours | max diff / diag |"
    )
    print("|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
