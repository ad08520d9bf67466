"""Normals on the spot control mesh: the construction of docs/rounding.md against the Doo-Sabin
limit, and against the best face points its boundary curves allow.

Test 4 of docs/rounding.md §7 accepts a normal deviation of at most 5 degrees from the Doo-Sabin
limit; on the spot control mesh the construction reaches about 15.8 degrees on a few sub-patches
near sharp corners with short edges. This study asks which part of the construction limits it.
For each of the worst sub-patches it keeps the 12 boundary points (the shared curves,
docs/rounding.md §3.5) and fits the 8 face points by least squares to the exact limit samples that
project onto the patch: positions plus a tangency term ``mu * ((du . n)^2 + (dv . n)^2)`` with the
exact limit normal n. That patch is free of the G1 conditions its neighbours impose, so it is at
least as good as any face-point rule could be. If it still misses 5 degrees, the shared curves
(their mode-1 corner handles) are what limits the normals, and meeting the bound means changing
them.

Last, the other way out, refining before rounding: the construction on the lattice after one
and after two plain Doo-Sabin steps, against the same limit samples. Spot's weights are all 1,
so such a step is the construction's own first one and the limit surface stays the same, with
four (sixteen) times the sub-patches. After two steps the reference is only two levels beyond
the construction's own M1, so that comparison is the less strict one.

Needs ../shared/data (or LATTICE_SHARED_DATA). Run: .venv/bin/python bench/spot_normals.py
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import lattice_core as lc
from lattice_core import gregory
from lattice_testkit import doo_sabin

DATA = Path(
    os.environ.get("LATTICE_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
)
BOUND_DEG = 5.0
EXTRA_LEVELS = 4  # M1 plus four plain Doo-Sabin steps: level 5, as test 4 asks
TANGENCY_WEIGHTS = (0.1, 1.0, 10.0)
FACE_POINT_SLOTS = [5, 6, 9, 10, 16, 17, 18, 19]


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cross = np.linalg.norm(np.cross(a, b), axis=1)
    return np.degrees(np.arctan2(cross, np.abs(np.einsum("sd,sd->s", a, b))))


def limit_samples(surface: lc.LatticeSurface) -> tuple[np.ndarray, np.ndarray]:
    """Exact limit points and normals: face centroids of M1 refined by plain Doo-Sabin."""
    st = surface.stencil
    m1_faces = [f.tolist() for f in st.m1.faces()]
    vertices = st.m1_point @ surface.mesh.vertices
    return doo_sabin.interior_limit_samples(vertices, m1_faces, EXTRA_LEVELS)


def best_patch(control, u, v, points, normals, mu):
    """The patch with its face points fitted to positions plus mu x tangency (least squares)."""
    W, Wu, Wv = gregory.basis(u, v)
    free = FACE_POINT_SLOTS
    fixed = [k for k in range(20) if k not in free]
    m = len(free)
    blocks, rhs = [], []
    for c in range(3):  # positions; unknowns ordered (slot, coordinate)
        A = np.zeros((len(u), 3 * m))
        A[:, c::3] = W[:, free]
        blocks.append(A)
        rhs.append(points[:, c] - W[:, fixed] @ control[fixed, c])
    for D in (Wu, Wv):  # the derivatives orthogonal to the exact normal
        A = np.zeros((len(u), 3 * m))
        for c in range(3):
            A[:, c::3] = D[:, free] * normals[:, c : c + 1]
        r = -np.einsum("sk,kc,sc->s", D[:, fixed], control[fixed], normals)
        blocks.append(np.sqrt(mu) * A)
        rhs.append(np.sqrt(mu) * r)
    z, *_ = np.linalg.lstsq(np.vstack(blocks), np.concatenate(rhs), rcond=None)
    fitted = control.copy()
    fitted[free] = z.reshape(m, 3)
    n = np.cross(Wu @ fitted, Wv @ fitted)
    return W @ fitted, n / np.linalg.norm(n, axis=1, keepdims=True)


def main() -> int:
    path = DATA / "meshes" / "spot_control_mesh.obj"
    if not path.exists():
        print(f"{path} not present: this study needs ../shared/data")
        return 0
    mesh = lc.load(path)
    surface = lc.round_mesh(mesh)
    points, normals = limit_samples(surface)
    projection = surface.project(points)
    angle = angle_deg(projection.normals, normals)
    distance = projection.distance / mesh.diagonal
    over = angle > BOUND_DEG
    print(
        f"spot control mesh: {mesh.n_faces} faces, {surface.n_patches} sub-patches, "
        f"{len(points)} exact limit samples (M1 + {EXTRA_LEVELS} Doo-Sabin levels)"
    )
    print(
        f"construction: max normal deviation {angle.max():.2f} deg, max distance "
        f"{distance.max():.2e} of the diagonal; {over.sum()} samples on "
        f"{len(np.unique(projection.patch[over]))} sub-patches exceed {BOUND_DEG:g} deg\n"
    )
    worst = np.argsort(-np.bincount(projection.patch, weights=over, minlength=surface.n_patches))
    header = f"{'patch':>5s} {'samples':>7s} {'ours deg':>8s} {'ours dist':>9s}"
    for mu in TANGENCY_WEIGHTS:
        header += f" {'best face pts, mu=' + format(mu, 'g'):>24s}"
    print(header)
    print("-" * len(header))
    control = surface.control_points
    for p in worst[:6]:
        sel = projection.patch == p
        line = f"{p:5d} {sel.sum():7d} {angle[sel].max():8.2f} {distance[sel].max():9.2e}"
        for mu in TANGENCY_WEIGHTS:
            fit_points, fit_normals = best_patch(
                control[p], projection.u[sel], projection.v[sel], points[sel], normals[sel], mu
            )
            a = angle_deg(fit_normals, normals[sel]).max()
            d = np.linalg.norm(fit_points - points[sel], axis=1).max() / mesh.diagonal
            line += f" {f'{a:6.2f} deg {d:.1e}':>24s}"
        print(line)
    print(
        "\nper cell: the fitted patch's max normal deviation and max distance on the samples "
        f"that project onto it; the bound is {BOUND_DEG:g} deg and 2e-3 of the diagonal"
    )
    print()
    vertices, faces = mesh.vertices, [list(f) for f in mesh.faces]
    for steps in (1, 2):
        vertices, faces = doo_sabin.subdivide(vertices, faces)
        finer = lc.round_mesh(lc.LatticeMesh(vertices, faces))
        projection = finer.project(points)
        angle = angle_deg(projection.normals, normals)
        print(
            f"{steps} plain Doo-Sabin step(s), then the construction "
            f"({finer.n_patches} sub-patches): max normal deviation {angle.max():.2f} deg, max "
            f"distance {projection.distance.max() / mesh.diagonal:.2e} of the diagonal; "
            f"{(angle > BOUND_DEG).sum()} samples exceed {BOUND_DEG:g} deg"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
