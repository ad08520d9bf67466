"""Tessellation speed: Lattice rounding (cold and warm) against Loop subdivision peers.

For the spot control mesh (when ../shared/data is present) and a generated ~1,000-face lattice,
at n = 4, 8, 16:

* cold: stencil and tessellation plan built from scratch, then one tessellation;
* warm: new vertex positions with the same topology and weights (a presenter's drag or a
  lattice edit): one sparse product and one dense product with the cached plan;
* VTK's Loop subdivision (``pyvista.PolyData.subdivide(k, "loop")``) and
  ``trimesh.remesh.subdivide_loop`` at the level k giving about the same number of triangles.

Loop multiplies triangles by 4 per level, so the counts match only roughly: exactly for quads
(2 n^2 triangles per sub-patch, 4 sub-patches per quad, against 2 * 4^k), but a lattice
triangle gives us 6 n^2 triangles and Loop 4^k, 1.5 times fewer. The ratios are therefore
taken on throughput, output vertices per second, which is the time ratio where the counts are
equal; the time ratios are printed too. The generated lattices come as all quads (counts equal)
and as a mix with triangles (ours 1.25 times larger).

VTK's Loop filter returns float32 points (also from float64 input, as here), so the float32
path, which renders, is the like-for-like comparison; the float64 reference is shown beside it.

All timings single-threaded (OPENBLAS_NUM_THREADS=1, as VTK's filter is): the best of five
rounds that run ours and VTK's in turn, each once untimed and then timed (this machine's speed
drifts; interleaving keeps a slow spell from landing on one side of a ratio).
Targets (issue 2): cold at least as fast as VTK's Loop; warm at least 20x faster than it.

Run: .venv/bin/python bench/tessellate.py
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import math
import sys
import time
from pathlib import Path

import numpy as np
import pyvista as pv
import trimesh

import lattice_core as lc
from lattice_core import surface as surface_module

DATA = Path(
    os.environ.get("LATTICE_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
)


def generated_lattice(
    nu: int = 36, nv: int = 20, seed: int = 3, triangles: bool = True
) -> lc.LatticeMesh:
    """A bumpy torus of quads; with ``triangles``, every other quad split in two (~1,000 faces)."""
    a = 2 * np.pi * np.arange(nu) / nu
    b = 2 * np.pi * np.arange(nv) / nv
    A, B = np.meshgrid(a, b, indexing="ij")
    r = 0.7 + 0.08 * np.sin(5 * A) * np.cos(3 * B)
    xyz = np.stack(
        [(2 + r * np.cos(B)) * np.cos(A), (2 + r * np.cos(B)) * np.sin(A), r * np.sin(B)], -1
    )
    rng = np.random.default_rng(seed)
    vertices = xyz.reshape(-1, 3) + rng.normal(scale=0.01, size=(nu * nv, 3))

    def idx(i, j):
        return (i % nu) * nv + (j % nv)

    faces = []
    for i in range(nu):
        for j in range(nv):
            q = [idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1)]
            split = triangles and (i + j) % 2 == 0
            faces += [[q[0], q[1], q[2]], [q[0], q[2], q[3]]] if split else [q]
    return lc.LatticeMesh(vertices, faces)


def triangulated(mesh: lc.LatticeMesh) -> tuple[np.ndarray, np.ndarray]:
    tris = [[f[0], f[i], f[i + 1]] for f in mesh.faces for i in range(1, len(f) - 1)]
    return mesh.vertices, np.asarray(tris, dtype=np.int64)


def best_of(fns: dict, rounds: int) -> dict:
    """Fastest time of each function over ``rounds`` rounds that call every one in turn.

    Interleaved, so that a slow spell of this shared machine slows both sides of a ratio
    rather than one of them (run-to-run swings of VTK's own time reach 1.5x). In each round a
    function runs once untimed and then timed, so that it is measured in its steady state and
    not in the wake of the previous one's allocations.
    """
    times = {name: math.inf for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            fn()
            t = time.perf_counter()
            fn()
            times[name] = min(times[name], time.perf_counter() - t)
    return times


def trimesh_loop(v: np.ndarray, f: np.ndarray, k: int):
    return trimesh.remesh.subdivide_loop(v, f, iterations=k)


def cold(mesh: lc.LatticeMesh, n: int):
    surface_module._stencils.clear()
    return lc.round_mesh(mesh).tessellate(n)


def main() -> int:
    meshes = []
    spot = DATA / "meshes" / "spot_control_mesh.obj"
    if spot.exists():
        meshes.append(("spot control mesh", lc.load(spot)))
    else:
        print(f"(spot control mesh skipped: {spot} not present)")
    meshes.append(
        ("generated 1,080-quad lattice", generated_lattice(nu=36, nv=30, triangles=False))
    )
    meshes.append(("generated 1,080-face mixed lattice", generated_lattice()))
    rng = np.random.default_rng(0)
    rows = []
    vtk_dtypes: set[str] = set()
    for name, mesh in meshes:
        v, f = triangulated(mesh)
        poly = pv.PolyData(v, np.hstack([np.full((len(f), 1), 3), f]).ravel())
        lc.round_mesh(mesh).tessellate(2)  # imports and first-call overheads out of the way
        for n in (4, 8, 16):
            tri = cold(mesh, n)
            triangles = len(tri.faces)
            k = max(1, round(math.log(triangles / len(f), 4)))
            moved = [
                mesh.vertices + rng.normal(scale=1e-3, size=mesh.vertices.shape) for _ in range(4)
            ]
            vtk_out = poly.subdivide(k, "loop")
            vtk_dtypes.add(str(vtk_out.points.dtype))
            t = best_of(
                {
                    "cold": lambda mesh=mesh, n=n: cold(mesh, n),
                    "warm": lambda moved=moved, mesh=mesh, n=n: [
                        lc.round_mesh(mesh.with_vertices(x)).tessellate(n) for x in moved
                    ],
                    "warm32": lambda moved=moved, mesh=mesh, n=n: [
                        lc.round_mesh(mesh.with_vertices(x)).tessellate(n, dtype=np.float32)
                        for x in moved
                    ],
                    "vtk": lambda poly=poly, k=k: poly.subdivide(k, "loop"),
                },
                5,
            )
            t_cold, t_vtk = t["cold"], t["vtk"]
            t_warm, t_warm32 = t["warm"] / len(moved), t["warm32"] / len(moved)
            t_tm = best_of({"trimesh": lambda v=v, f=f, k=k: trimesh_loop(v, f, k)}, 2)["trimesh"]
            rows.append(
                (
                    name,
                    n,
                    triangles,
                    len(tri.vertices),
                    k,
                    vtk_out.n_cells,
                    vtk_out.n_points,
                    t_cold,
                    t_warm,
                    t_warm32,
                    t_vtk,
                    t_tm,
                )
            )
    header = (
        f"{'mesh':34s} {'n':>3s} {'tris':>8s} {'verts':>8s} {'k':>2s} {'loop tris':>9s} "
        f"{'cold ms':>8s} {'warm ms':>8s} {'f32 ms':>7s} {'vtk ms':>8s} {'trimesh ms':>10s} "
        f"{'cold Mv/s':>9s} {'f32 Mv/s':>9s} {'vtk Mv/s':>8s} "
        f"{'cold x':>6s} {'warm x':>6s} {'f32 x':>6s} {'tm/warm':>8s} {'time: f32':>9s}"
    )
    print(header)
    print("-" * len(header))
    for name, n, tris, verts, k, ltris, lverts, tc, tw, tw32, tv, tt in rows:
        vtk_rate = lverts / tv
        print(
            f"{name:34s} {n:3d} {tris:8d} {verts:8d} {k:2d} {ltris:9d} {tc * 1e3:8.1f} "
            f"{tw * 1e3:8.2f} {tw32 * 1e3:7.2f} {tv * 1e3:8.1f} {tt * 1e3:10.1f} "
            f"{verts / tc / 1e6:9.2f} {verts / tw32 / 1e6:9.2f} {vtk_rate / 1e6:8.2f} "
            f"{verts / tc / vtk_rate:6.2f} {verts / tw / vtk_rate:6.1f} "
            f"{verts / tw32 / vtk_rate:6.1f} {tt / tw * verts / lverts:8.1f} {tv / tw32:9.1f}"
        )
    print(
        "\nwarm = float64 reference; f32 = tessellate(n, dtype=np.float32), the render path."
        "\ncold x, warm x, f32 x: our output vertices per second over VTK Loop's (vtk Mv/s);"
        "\ntm/warm: the same for trimesh's Loop against our float64; time: f32 = VTK ms / f32 ms."
    )
    print(f"VTK Loop output points: {', '.join(sorted(vtk_dtypes))}")
    print("targets: cold x >= 1 (cold as fast as VTK Loop); f32 x >= 20 (warm, like for like)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
