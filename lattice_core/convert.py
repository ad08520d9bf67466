"""Dense triangle mesh -> Lattice mesh (issue 3, design note sections 3-4).

Pipeline of :func:`convert_with_report`:

1. :func:`lattice_core.clean.clean_mesh`: merge seams, drop degenerate/duplicate faces, make the
   mesh manifold and consistently oriented, report holes and components.
2. :func:`lattice_core.simplify.simplify`: QEM with rounded positions, run once down to the
   smallest face count the search may need; any face count above it is a replay.
3. :func:`lattice_core.features.merge_quads` (optional) and sharp-feature creases
   (:func:`lattice_core.features.crease_weights`, optional).
4. Global inverse rounding (:func:`lattice_core.inverse.inverse_round`): lattice vertices whose
   rounded points are the QEM points.
5. Iterated closest-point fitting (:func:`fit_to_dense`), both directions, point-to-plane plus a
   little point-to-point, with a decaying umbrella regulariser.
6. Quantisation by the codec with the fewest position bits that keep the surface within a
   small share of the error budget; with a tolerance, the grid then coarsens while the
   measured distances stay within the bounds (:func:`_coarsest_grid`). The returned mesh is the
   decoded one, so the report describes exactly what the ``.lat`` file holds.

With a ``tolerance`` (wanted symmetric RMS distance relative to the input's bounding-box
diagonal) the face count is searched: start coarse, predict the next count from the measured
error (RMS falls about as 1/F on dense references), and stop at the first count that meets it.
An error-driven second QEM pass then keeps more vertices where the first lattice was worst. With
a ``hausdorff`` bound as well, the vertices nearest the worst points are sharpened (lower vertex
weights, :func:`_sharpen_worst`); if that is not enough, the face count keeps growing, each time
with collapses steered by the worst errors seen so far and the new lattice sharpened again, until
the maximum distance is within it (ridges and process tips are where the maximum sits, at 5-8x
the RMS).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from lattice_core import codec
from lattice_core.clean import CleanReport, clean_mesh
from lattice_core.distance import (
    ClosestPointQuery,
    SurfaceDistance,
    check_triangles,
    sample_surface,
    surface_distance,
)
from lattice_core.features import SharpEdges, crease_weights, merge_quads, sharp_edges
from lattice_core.mesh import LatticeMesh
from lattice_core.simplify import QemHistory, simplify
from lattice_core.topology import LatticeMeshError

ProgressFn = Callable[[str, float], None]

REPORT_TESSELLATION = 8
FIT_TESSELLATION = 3
DEFAULT_TOLERANCE = 1e-3
MIN_FACES = 24
DENSE_FIT_SAMPLES = 20_000
SEARCH_SAMPLES = 30_000
MIN_QUANTISATION_RMS = 2e-5  # relative to the diagonal
QUANTISATION_SHARE = 0.35  # of the wanted RMS given to quantisation (RMS displacement)
MAX_TRIES = 6
SEARCH_CAP = 10_000  # largest lattice triangle count the tolerance search tries
SMALL_INPUT = 2_000  # inputs up to this many faces may keep all of them
# Second pass: quadrics of dense vertices scaled by 1 + (error / rms)^4 (see :func:`_refine`);
# on the mandible, calcaneus and vertebra (F = 400) it cut Hausdorff by 6-35 % at equal RMS.
IMPORTANCE_POWER = 4.0
# Correspondences are re-weighted by 1 + EMPHASIS (d / rms)^2 every iteration: a mild push
# toward the worst points (ridges and process tips), which cut the Hausdorff distance by 20-35 %
# at equal RMS on the mandible, vertebra and calcaneus (F = 400).
EMPHASIS = 0.25
# With a Hausdorff bound: grow the face count by this factor per step, up to HAUSDORFF_STEPS
# steps, re-running the collapses with importance from every lattice tried so far (on the
# mandible, 432 -> 655 faces took the Hausdorff distance from 0.69 % to 0.39 % of the diagonal).
HAUSDORFF_GROWTH = 1.15
HAUSDORFF_STEPS = 8
# With a Hausdorff bound, before (and with) more faces: the vertex nearest the worst point is
# sharpened one step down SHARPEN_LADDER (its vertex weight; the surface then passes closer to
# it) and the lattice refitted, kept when the Hausdorff distance falls. On the vertebra's 0.1 %
# lattice (257 vertices), four sharpened vertices took it from 0.72 % to 0.48 % of the diagonal
# for 20 bytes; more faces needed 1.9x the vertices for 0.43 %. Weight 0 (a corner) was worse.
SHARPEN_LADDER = {1.0: 0.5, 0.5: 0.25}
SHARPEN_TRIALS = 12
SHARPEN_REJECTS = 3  # consecutive rejected trials end the search
SHARPEN_ITERATIONS = 4
SHARPEN_CANDIDATES = 400  # worst points whose nearest vertices may be tried
SHARPEN_SAMPLES = 60_000
# RMS relative to the diagonal times the face count, typical of the dense references
# (fit-feasibility.md); only seeds the search.
RMS_TIMES_FACES = 0.35
# The coarsest grid: bisection on the logarithm of the grid step, between the chosen grid and
# one GRID_RANGE times coarser, with one measurement per step; a step is kept when the
# search's measurement is within GRID_MARGIN of the bounds (the report's finer measurement
# differs by about 0.3 %, and it has the last word).
GRID_STEPS = 5
GRID_RANGE = 4.0
GRID_MARGIN = 0.99


@dataclass(frozen=True)
class ConversionReport:
    """Figures of one conversion (distances between the n = 8 tessellation and the input).

    ``rms``/``hausdorff`` are in input units, ``rel_*`` relative to the input's bounding-box
    diagonal. ``tries`` lists (triangle faces before quad merging, relative RMS) of the face
    counts the tolerance search fitted. ``creases`` counts edges of weight 0, ``sharpened``
    vertices of weight below 1. ``bytes`` is the encoded ``.lat`` size. ``reached``
    is true when the RMS tolerance and the Hausdorff bound (if any) were both met.
    """

    lattice_vertices: int
    lattice_faces: int
    face_sizes: dict[int, int]
    creases: int
    sharpened: int
    bytes: int
    position_bits: int
    rms: float
    hausdorff: float
    rel_rms: float
    rel_hausdorff: float
    mean: float
    diagonal: float
    seconds: float
    tolerance: float | None
    reached: bool
    tries: tuple[tuple[int, float], ...]
    clean: CleanReport = field(repr=False)
    hausdorff_bound: float | None = None

    def as_dict(self) -> dict:
        out = asdict(self)
        out["face_sizes"] = {str(k): v for k, v in self.face_sizes.items()}
        out["tries"] = [list(t) for t in self.tries]
        out["clean"] = self.clean.as_dict()
        return out

    def summary(self) -> str:
        sizes = ", ".join(f"{k}-gons {v}" for k, v in sorted(self.face_sizes.items()))
        return (
            f"lattice {self.lattice_vertices} vertices, {self.lattice_faces} faces ({sizes}), "
            f"{self.creases} crease edges, {self.sharpened} sharpened vertices\n"
            f"{self.bytes} bytes ({self.position_bits}-bit positions)\n"
            f"RMS {self.rel_rms * 100:.4f} % of diagonal ({self.rms:.4g}), "
            f"Hausdorff {self.rel_hausdorff * 100:.4f} % ({self.hausdorff:.4g}), "
            f"diagonal {self.diagonal:.4g}\n"
            f"{self.seconds:.1f} s"
        )


@dataclass(frozen=True)
class ConversionResult:
    """The converted (decoded) Lattice mesh, its ``.lat`` bytes and the report."""

    mesh: LatticeMesh
    data: bytes
    report: ConversionReport


@dataclass(frozen=True)
class DenseTarget:
    """The dense mesh prepared for fitting: locator, face normals, and fixed area samples."""

    vertices: np.ndarray
    faces: np.ndarray
    face_normals: np.ndarray
    query: ClosestPointQuery
    samples: np.ndarray
    sample_normals: np.ndarray
    diagonal: float

    @classmethod
    def build(cls, vertices, faces, *, n_samples: int = DENSE_FIT_SAMPLES, seed: int = 0):
        v, f = check_triangles(vertices, faces, "dense mesh")
        tri = v[f]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        fn /= np.maximum(np.linalg.norm(fn, axis=1), 1e-300)[:, None]
        pts, tri_id, _ = sample_surface(v, f, n_samples, seed)
        return cls(
            vertices=v,
            faces=f,
            face_normals=fn,
            query=ClosestPointQuery(v, f),
            samples=pts,
            sample_normals=fn[tri_id],
            diagonal=float(np.linalg.norm(v.max(axis=0) - v.min(axis=0))),
        )


def fit_to_dense(
    mesh: LatticeMesh,
    dense: DenseTarget,
    *,
    iterations: int = 8,
    n: int = FIT_TESSELLATION,
    point_weight: float = 0.01,
    lam: float = 1e-5,
    progress: ProgressFn | None = None,
) -> tuple[LatticeMesh, float]:
    """Fit the lattice vertices so that the rounded surface hugs the dense mesh.

    Each iteration tessellates at ``n`` (T_n, fixed rows), pairs tessellation vertices with
    their closest dense points and dense samples with their closest tessellation points (rows
    interpolated barycentrically), and solves point-to-plane least squares plus
    ``point_weight`` x point-to-point, each direction normalised by its sample count, plus
    ``lam`` x ||L X||^2 (umbrella Laplacian, relative to the data term, halving per iteration).

    Returns:
        The fitted mesh and the RMS of the last correspondences (relative to the diagonal), an
        estimate of the symmetric distance.
    """
    from lattice_core.fit import umbrella_laplacian
    from lattice_core.surface import round_mesh

    surface = round_mesh(mesh)
    T = surface.tessellation_matrix(n).tocsr()
    tess_faces = surface.plan(n).faces
    L = umbrella_laplacian(mesh)
    LtL = (L.T @ L).tocsr()
    X = np.array(mesh.vertices)
    fitted = mesh
    estimate = math.inf
    for it in range(iterations):
        S = T @ X
        # Surface -> dense.
        target_a, tri_a, dist_a = dense.query(S)
        normal_a = dense.face_normals[tri_a]
        # Dense -> surface: closest tessellation point, its row interpolated barycentrically.
        tq = ClosestPointQuery(S, tess_faces)
        foot, tri_b, dist_b = tq(dense.samples)
        corners = tess_faces[tri_b]
        bary = _barycentric(foot, S[corners])
        B = sp.csr_matrix(
            (bary.ravel(), (np.repeat(np.arange(len(foot)), 3), corners.ravel())),
            shape=(len(foot), len(S)),
        )
        rows = sp.vstack([T, B @ T]).tocsr()
        targets = np.vstack([target_a, dense.samples])
        normals = np.vstack([normal_a, dense.sample_normals])
        dist = np.r_[dist_a, dist_b]
        rms = np.sqrt(np.mean(dist**2))
        emphasis = 1.0 + EMPHASIS * (dist / max(rms, 1e-300)) ** 2
        weights = np.r_[np.full(len(S), 0.5 / len(S)), np.full(len(foot), 0.5 / len(foot))]
        weights = weights * emphasis
        estimate = float(
            np.sqrt(0.5 * np.mean(dist_a**2) + 0.5 * np.mean(dist_b**2)) / dense.diagonal
        )
        X = _solve_point_to_plane(
            rows, targets, normals, weights, LtL, point_weight, lam * 0.5**it, X
        )
        if progress:
            progress("fit", (it + 1) / iterations)
        try:
            fitted = mesh.with_vertices(X)
        except LatticeMeshError:
            # A control face came out exactly flat (symmetric planar regions with creases):
            # the surface would be fine, but a LatticeMesh cannot hold it; keep the last one.
            break
    return fitted, estimate


def _barycentric(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(n, 3) barycentric coordinates of points p (n, 3) in triangles tri (n, 3, 3), clamped."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    safe = np.where(np.abs(den) > 0, den, 1.0)
    v = np.where(np.abs(den) > 0, (d11 * d20 - d01 * d21) / safe, 1 / 3)
    w = np.where(np.abs(den) > 0, (d00 * d21 - d01 * d20) / safe, 1 / 3)
    out = np.clip(np.stack([1 - v - w, v, w], axis=1), 0.0, 1.0)
    return out / out.sum(axis=1, keepdims=True)


def _solve_point_to_plane(rows, targets, normals, weights, LtL, mu, lam, X0):
    """argmin sum w ((a X - d).n)^2 + mu sum w |a X - d|^2 + lam' ||L X||^2 (3V unknowns)."""
    V = rows.shape[1]
    blocks = [[None] * 3 for _ in range(3)]
    AtWA = (rows.T @ sp.diags(weights) @ rows).tocsr()
    scale = AtWA.diagonal().mean()
    reg = lam * scale * LtL + mu * AtWA
    nd = np.einsum("ij,ij->i", normals, targets)
    rhs = []
    for i in range(3):
        for j in range(i, 3):
            block = (rows.T @ sp.diags(weights * normals[:, i] * normals[:, j]) @ rows).tocsr()
            if i == j:
                block = block + reg
            blocks[i][j] = block
            if i != j:
                blocks[j][i] = block.T
        rhs.append(
            rows.T @ (weights * normals[:, i] * nd) + mu * (rows.T @ (weights * targets[:, i]))
        )
    system = sp.bmat(blocks, format="csc")
    b = np.concatenate(rhs)
    try:
        x = spla.splu(system).solve(b)
    except RuntimeError as exc:
        raise LatticeMeshError(f"fit system is singular ({V} lattice vertices): {exc}") from exc
    X = np.stack([x[:V], x[V : 2 * V], x[2 * V :]], axis=1)
    return X if np.isfinite(X).all() else X0


# -- one face count ------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Candidate:
    """One encoded lattice: ``fitted`` before quantisation (in the codec's canonical order),
    ``mesh`` as decoded from ``data``, and its distances as the search measures them (once
    through :func:`_sharpen_worst`, as it judges them)."""

    tri_faces: int
    fitted: LatticeMesh
    mesh: LatticeMesh
    data: bytes
    bits: int
    distance: SurfaceDistance


def _within_bounds(
    distance: SurfaceDistance,
    tolerance: float | None,
    max_hausdorff: float | None,
    margin: float = 1.0,
) -> bool:
    """RMS within ``margin`` x tolerance and Hausdorff distance within ``margin`` x
    ``max_hausdorff`` (relative; None means no bound)."""
    return (tolerance is None or distance.rel_rms <= margin * tolerance) and (
        max_hausdorff is None or distance.rel_hausdorff <= margin * max_hausdorff
    )


@dataclass(frozen=True, eq=False)
class _Search:
    """What every candidate lattice of one conversion is fitted to and encoded with."""

    v: np.ndarray
    f: np.ndarray
    dense: DenseTarget
    sharp: SharpEdges | None
    quads: bool
    iterations: int
    tolerance: float | None
    metadata: dict | None
    seed: int

    def candidate(
        self, history: QemHistory, n_faces: int, progress: ProgressFn | None = None
    ) -> _Candidate:
        """The lattice of ``n_faces`` collapsed triangles, fitted, then encoded with the fewest
        bits its error budget allows, decoded and measured (what a .lat reader gets)."""
        fitted = _lattice_at(
            history,
            n_faces,
            self.dense,
            self.sharp,
            quads=self.quads,
            iterations=self.iterations,
            progress=progress,
        )
        return self.encoded(n_faces, fitted)

    def encoded(
        self,
        n_faces: int,
        fitted: LatticeMesh,
        measure: Callable[[LatticeMesh], SurfaceDistance] | None = None,
    ) -> _Candidate:
        """``fitted`` encoded with the fewest bits its error budget allows, decoded, and
        measured by ``measure`` (default: the search's measurement)."""
        budget = _quantisation_budget(self.tolerance, _fit_rms(fitted, self.dense, self.seed))
        canonical = codec.canonical_order(fitted)
        data, bits, decoded = _encode(canonical, budget, self.dense, self.metadata)
        distance = (measure or self.measure)(decoded)
        return _Candidate(n_faces, canonical, decoded, data, bits, distance)

    def measure(self, mesh: LatticeMesh) -> SurfaceDistance:
        return _measure(mesh, self.dense, FIT_TESSELLATION + 1, SEARCH_SAMPLES, self.seed)

    def on_grid(self, candidate: _Candidate, max_error: float) -> _Candidate | None:
        """``candidate``'s lattice on the grid whose vertex error is ``max_error`` (model
        units), measured; None where the grid snaps a thin control face flat."""
        data = codec.encode(candidate.fitted, tolerance=max_error, metadata=self.metadata)
        try:
            decoded, info = codec.decode_with_info(data)
        except codec.CodecError:
            return None
        return dataclasses.replace(
            candidate, mesh=decoded, data=data, bits=info.position_bits,
            distance=self.measure(decoded),
        )  # fmt: skip


def _lattice_at(
    history: QemHistory,
    n_faces: int,
    dense: DenseTarget,
    sharp: SharpEdges | None,
    *,
    quads: bool,
    iterations: int,
    progress: ProgressFn | None,
) -> LatticeMesh:
    from lattice_core.inverse import inverse_round

    qem = history.mesh_at(n_faces)
    points = np.asarray(qem.points)
    creases = np.zeros((0, 2), dtype=np.int64)
    if sharp is not None:
        tri = LatticeMesh(points, qem.faces)
        creases = tri.edges[crease_weights(points, tri.topology, sharp) == 0]
    # Quad merging keeps crease edges, so the crease pairs stay edges of the lattice.
    faces = merge_quads(points, qem.faces, keep_edges=creases) if quads else qem.faces
    lattice = LatticeMesh(
        points, faces, edge_weights={(int(a), int(b)): 0.0 for a, b in creases.tolist()}
    )
    try:
        start = inverse_round(lattice, points).mesh
    except LatticeMeshError:
        start = lattice  # inverse rounding made a control face exactly flat; the fit moves on
    fitted, _ = fit_to_dense(start, dense, iterations=iterations, progress=progress)
    return fitted


def _quantisation_budget(tolerance: float | None, fit_rms: float) -> float:
    """RMS surface displacement (relative) that quantisation may add to a fit of ``fit_rms``.

    With a tolerance the budget is what is left of it in quadrature (quantisation noise is
    uncorrelated with the fit error), at least QUANTISATION_SHARE of it; without one,
    QUANTISATION_SHARE of the fit's own RMS. Floored at MIN_QUANTISATION_RMS so that an almost
    exact fit (a creased box) does not ask for 24 bits.
    """
    if tolerance is None:
        share = QUANTISATION_SHARE * fit_rms
    else:
        left = (0.97 * tolerance) ** 2 - fit_rms**2
        share = max(math.sqrt(max(left, 0.0)), QUANTISATION_SHARE * tolerance)
    return max(share, MIN_QUANTISATION_RMS)


def _encode(
    canonical: LatticeMesh, budget: float, dense: DenseTarget, metadata
) -> tuple[bytes, int, LatticeMesh]:
    """Fewest position bits whose quantisation moves the surface by <= ``budget`` x diagonal (RMS).

    The mesh is in the codec's canonical order (no permutation is stored), so the decoded mesh
    has the same numbering and the surface displacement is measured vertex by vertex on the
    tessellation (an upper bound of the change in distance to the data).
    """
    from lattice_core.surface import round_mesh

    T = round_mesh(canonical).tessellation_matrix(FIT_TESSELLATION)
    budget = budget * dense.diagonal
    reference = T @ canonical.vertices
    for bits in range(8, 25):
        data = codec.encode(canonical, position_bits=bits, metadata=metadata)
        try:
            decoded = codec.decode(data)
        except codec.CodecError:
            # The grid snapped a thin control face flat and the decoder rejects it: more bits.
            continue
        moved = np.sqrt(np.mean(np.sum((T @ decoded.vertices - reference) ** 2, axis=1)))
        if moved <= budget:
            break
    return data, bits, decoded


def _measure(mesh: LatticeMesh, dense: DenseTarget, n: int, n_samples: int, seed: int):
    from lattice_core.surface import round_mesh

    tess = round_mesh(mesh).tessellate(n)
    return surface_distance(
        tess.vertices,
        tess.faces,
        dense.vertices,
        dense.faces,
        n_samples=n_samples,
        seed=seed,
        reference_query=dense.query,
    )


# -- the public entry points ---------------------------------------------------------------------


def convert(
    vertices: np.ndarray,
    faces: np.ndarray,
    tolerance: float | None = None,
    max_faces: int | None = None,
    *,
    features: bool = True,
    quads: bool = True,
    progress: ProgressFn | None = None,
    seed: int = 0,
    hausdorff: float | None = None,
) -> LatticeMesh:
    """Convert a dense triangle mesh into a Lattice mesh; see :func:`convert_with_report`."""
    return convert_with_report(
        vertices,
        faces,
        tolerance,
        max_faces,
        features=features,
        quads=quads,
        progress=progress,
        seed=seed,
        hausdorff=hausdorff,
    ).mesh


def convert_with_report(
    vertices: np.ndarray,
    faces: np.ndarray,
    tolerance: float | None = None,
    max_faces: int | None = None,
    *,
    features: bool = True,
    quads: bool = True,
    progress: ProgressFn | None = None,
    seed: int = 0,
    iterations: int = 8,
    n_samples: int = 60_000,
    keep: Literal["all", "largest"] = "all",
    metadata: dict | None = None,
    hausdorff: float | None = None,
) -> ConversionResult:
    """Convert a dense triangle mesh into a Lattice mesh and measure the result.

    Args:
        vertices: (V, 3) dense positions (any units; the report uses them).
        faces: (F, 3) triangles (a soup is fine: cleaning merges and repairs).
        tolerance: wanted symmetric RMS distance relative to the bounding-box diagonal
            (e.g. 1e-3 = 0.1 %). The face count grows until the measured RMS meets it.
        max_faces: upper bound on the lattice's triangle count before quad merging. Alone (no
            tolerance) it is the count used; with a tolerance it caps the search.
            With neither, ``tolerance`` defaults to 0.1 %.
        features: turn dense sharp edges (dihedral > 50 deg) into creases (edge weight 0).
        quads: merge flat, near-rectangular triangle pairs into quads.
        progress: ``progress(stage, fraction)`` callback for long runs.
        seed: seed of every sampler (results are deterministic for a given seed).
        iterations: fitting iterations per face count.
        n_samples: samples per side of the final METRO measurement.
        keep: ``"all"`` components or the ``"largest"`` (see :func:`clean_mesh`).
        metadata: extra entries for the ``.lat`` metadata map.
        hausdorff: wanted maximum symmetric distance relative to the diagonal (e.g. 4e-3). When
            the lattice that meets the RMS tolerance exceeds it, the vertices nearest the worst
            points are sharpened (vertex weights 0.5 or 0.25); if that is not enough, the face
            count grows with collapses steered toward the worst regions until it is met (or
            the search cap). With ``max_faces`` alone the count is fixed: only the sharpening
            applies.

    Returns:
        A :class:`ConversionResult`: the decoded mesh (what a ``.lat`` reader gets), its bytes and
        the :class:`ConversionReport`.

    Raises:
        LatticeMeshError for empty or non-finite input, bad indices, a non-orientable mesh, a
        tolerance or Hausdorff bound outside (0, 1), or ``max_faces`` < 24.
    """
    t0 = time.perf_counter()
    if tolerance is not None and not 0 < tolerance < 1:
        raise LatticeMeshError(f"tolerance must be in (0, 1) (relative RMS), got {tolerance}")
    if hausdorff is not None and not 0 < hausdorff < 1:
        raise LatticeMeshError(f"hausdorff must be in (0, 1) (relative maximum), got {hausdorff}")
    if max_faces is not None and max_faces < MIN_FACES:
        raise LatticeMeshError(f"max_faces must be >= {MIN_FACES}, got {max_faces}")
    if tolerance is None and max_faces is None:
        tolerance = DEFAULT_TOLERANCE
    report = progress or (lambda stage, fraction: None)

    report("clean", 0.0)
    cleaned = clean_mesh(vertices, faces, keep=keep)
    v, f = np.asarray(cleaned.vertices), np.asarray(cleaned.faces)
    if len(f) < 4:
        raise LatticeMeshError(f"input mesh has only {len(f)} usable faces; need at least 4")
    report("clean", 1.0)
    dense = DenseTarget.build(v, f, seed=seed)
    sharp = sharp_edges(v, f) if features else None
    # Dense references get at most half their face count (a smooth surface cannot follow
    # facets finer than that); small inputs such as control meshes may use all of it.
    room = len(f) if len(f) <= SMALL_INPUT else max(len(f) // 2, SMALL_INPUT)
    cap = min(max_faces or len(f), max(MIN_FACES, min(room, SEARCH_CAP)))
    if tolerance is None:
        start = min(int(max_faces or 0), len(f))
        cap = start
    else:
        guess = RMS_TIMES_FACES / tolerance
        start = int(np.clip(guess / 2, MIN_FACES, cap))
    history = simplify(
        v, f, min(start, len(f)), intermediate_faces=max(6 * start, 2000), progress=progress
    )
    search = _Search(v, f, dense, sharp, quads, iterations, tolerance, metadata, seed)

    def attempt(hist: QemHistory, n: int) -> _Candidate:
        report(f"faces {n}", 0.0)
        candidate = search.candidate(hist, n, progress)
        tries.append((n, candidate.distance.rel_rms))
        return candidate

    tries: list[tuple[int, float]] = []
    best: _Candidate | None = None
    if tolerance is None:
        best = attempt(history, start)
    else:
        closest: _Candidate | None = None
        failed, n, bisected = 0, start, False
        for _ in range(MAX_TRIES):
            if n > history.max_faces:
                history = simplify(v, f, start, intermediate_faces=6 * n, progress=progress)
            cand = attempt(history, n)
            if cand.distance.rel_rms <= tolerance:
                if best is None or len(cand.data) < len(best.data):
                    best = cand
                # One bisection toward the last failing count when the jump was large.
                if failed and not bisected and n > 1.3 * failed:
                    n, bisected = int(math.sqrt(failed * n)), True
                    continue
                break
            if closest is None or cand.distance.rel_rms < closest.distance.rel_rms:
                closest = cand
            failed = max(failed, n)
            if best is not None or n >= cap:
                break
            ratio = cand.distance.rel_rms / tolerance
            n = min(cap, int(n * min(max(1.1 * ratio**1.1, 1.25), 3.0)))
        best = best or closest
    assert best is not None
    refined = _refine(best, history, search)
    if (
        refined.distance.rel_hausdorff < best.distance.rel_hausdorff
        and refined.distance.rel_rms
        <= (tolerance if tolerance is not None else 1.05 * best.distance.rel_rms)
    ):
        best = refined
    if hausdorff is not None and best.distance.rel_hausdorff > hausdorff:
        report("sharpen", 0.0)
        best = _sharpen_worst(best, search, hausdorff)
        report("sharpen", 1.0)
    if hausdorff is not None and best.distance.rel_hausdorff > hausdorff:
        best = _tighten_hausdorff(best, history, search, hausdorff, cap, report, tries)
    report("grid", 0.0)
    coarser = best if tolerance is None else _coarsest_grid(best, search, hausdorff)
    report("grid", 1.0)
    report("measure", 0.0)
    final = _measure(best.mesh, dense, REPORT_TESSELLATION, n_samples, seed)
    if coarser is not best:
        # The report's measurement has the last word: keep the coarser grid only within bounds.
        on_coarser = _measure(coarser.mesh, dense, REPORT_TESSELLATION, n_samples, seed)
        cap = None if hausdorff is None else max(hausdorff, final.rel_hausdorff)
        if _within_bounds(on_coarser, tolerance, cap):
            best, final = coarser, on_coarser
    report("measure", 1.0)
    mesh = best.mesh
    sizes = np.bincount(mesh.topology.face_sizes)
    rep = ConversionReport(
        lattice_vertices=mesh.n_vertices,
        lattice_faces=mesh.n_faces,
        face_sizes={int(k): int(c) for k, c in enumerate(sizes) if c},
        creases=int((mesh.edge_weights == 0).sum()),
        sharpened=int((mesh.vertex_weights < 1).sum()),
        bytes=len(best.data),
        position_bits=best.bits,
        rms=final.rms,
        hausdorff=final.hausdorff,
        rel_rms=final.rel_rms,
        rel_hausdorff=final.rel_hausdorff,
        mean=final.mean,
        diagonal=final.diagonal,
        seconds=time.perf_counter() - t0,
        tolerance=tolerance,
        reached=(tolerance is None or final.rel_rms <= tolerance)
        and (hausdorff is None or final.rel_hausdorff <= hausdorff),
        tries=tuple(tries),
        clean=cleaned.report,
        hausdorff_bound=hausdorff,
    )
    return ConversionResult(mesh, best.data, rep)


def _refine(best: _Candidate, history: QemHistory, search: _Search) -> _Candidate:
    """Error-driven second pass: re-run the collapses with quadrics scaled up where the first
    lattice left large errors, so that ridges and process tips keep more vertices."""
    v, f = search.v, search.f
    importance = _error_importance(best.mesh, v)
    again = simplify(
        history.vertices, history.faces, best.tri_faces, quadric_mesh=(v, f), importance=importance
    )
    return search.candidate(again, best.tri_faces)


def _error_importance(mesh: LatticeMesh, v: np.ndarray) -> np.ndarray:
    """1 + (error / RMS)^IMPORTANCE_POWER per dense vertex, against the mesh's surface."""
    from lattice_core.surface import round_mesh

    tess = round_mesh(mesh).tessellate(FIT_TESSELLATION + 1)
    error = ClosestPointQuery(tess.vertices, tess.faces)(v)[2]
    rms = max(float(np.sqrt(np.mean(error**2))), 1e-300)
    return 1.0 + (error / rms) ** IMPORTANCE_POWER


def _tighten_hausdorff(
    best: _Candidate,
    history: QemHistory,
    search: _Search,
    hausdorff: float,
    cap: int,
    report: ProgressFn,
    tries: list[tuple[int, float]],
) -> _Candidate:
    """More faces, spent where the worst errors are, until the Hausdorff bound is met.

    Each step grows the face count by HAUSDORFF_GROWTH and re-runs the collapses with quadrics
    scaled by the largest importance any lattice tried so far gave each dense vertex (a fresh
    map alone lets a fixed region fall back). The first count within the bound (and the RMS
    tolerance) may overshoot by up to that factor, so one count halfway back (geometrically) is
    tried too and kept if it is within the bounds and smaller. Every new lattice is sharpened
    (:func:`_sharpen_worst`) before it is judged. Without any count within the bound, returns
    the candidate with the smallest Hausdorff distance.
    """
    v, f, tolerance = search.v, search.f, search.tolerance
    importance = np.ones(len(v))

    def collapsed_to(n: int) -> _Candidate:
        nonlocal history
        if n > history.max_faces:
            history = simplify(v, f, n, intermediate_faces=6 * n)
        again = simplify(
            history.vertices, history.faces, n, quadric_mesh=(v, f), importance=importance
        )
        candidate = _sharpen_worst(search.candidate(again, n), search, hausdorff)
        tries.append((n, candidate.distance.rel_rms))
        return candidate

    def within(candidate: _Candidate) -> bool:
        return _within_bounds(candidate.distance, tolerance, hausdorff)

    candidate, closest = best, best
    failed = n = best.tri_faces
    for step in range(HAUSDORFF_STEPS):
        n = int(n * HAUSDORFF_GROWTH)
        if n > cap:
            break
        report("hausdorff", step / HAUSDORFF_STEPS)
        importance = np.maximum(importance, _error_importance(candidate.mesh, v))
        candidate = collapsed_to(n)
        if candidate.distance.rel_hausdorff < closest.distance.rel_hausdorff:
            closest = candidate
        if within(candidate):
            middle = int(math.sqrt(failed * n))
            if failed < middle < n:
                trial = collapsed_to(middle)
                if within(trial) and len(trial.data) < len(candidate.data):
                    candidate = trial
            report("hausdorff", 1.0)
            return candidate
        failed = n
    report("hausdorff", 1.0)
    return closest


def _sharpen_worst(best: _Candidate, search: _Search, hausdorff: float) -> _Candidate:
    """Sharpen the vertices nearest the worst points while that lowers the Hausdorff distance.

    Smooth surfaces round off process tips and ridge corners, and a least-squares fit cannot
    pull them out without bulging the neighbourhood. A lower vertex weight shrinks that
    vertex's V-face, so the surface passes closer to the vertex and the fit can reach the tip
    locally. Each trial steps one vertex down SHARPEN_LADDER (the nearest to the worst point
    whose weight was not tried yet), refits and re-encodes; it is kept when the Hausdorff
    distance falls and the RMS stays within the tolerance (without one, within 1.1x
    the start's). Stops within the bound, after SHARPEN_TRIALS trials or after SHARPEN_REJECTS
    rejections in a row. A weight costs about two bytes in the ``.lat`` file.

    Trials are measured as the report measures (n = 8, SHARPEN_SAMPLES samples per side) but on
    samples of another seed; the returned candidate carries that measurement.
    """
    from lattice_core.surface import round_mesh

    dense = search.dense

    def judge(mesh: LatticeMesh) -> SurfaceDistance:
        # Trials are kept on the lowest measurement, so they would fit the samples they are
        # judged on: judge them at the report's tessellation on samples of their own seed.
        return _measure(mesh, dense, REPORT_TESSELLATION, SHARPEN_SAMPLES, search.seed + 1)

    current = dataclasses.replace(best, distance=judge(best.mesh))
    tried, rejects = set(), 0
    # Without a tolerance (a fixed face count) the RMS may grow by at most 10 %.
    rms_cap = search.tolerance or 1.1 * current.distance.rel_rms
    for _ in range(SHARPEN_TRIALS):
        if current.distance.rel_hausdorff <= hausdorff or rejects >= SHARPEN_REJECTS:
            break
        mesh = current.mesh
        tess = round_mesh(mesh).tessellate(FIT_TESSELLATION + 1)
        points = np.vstack([dense.vertices, tess.vertices])
        errors = np.r_[
            ClosestPointQuery(tess.vertices, tess.faces)(dense.vertices)[2],
            dense.query(tess.vertices)[2],
        ]
        worst = points[np.argsort(-errors)[:SHARPEN_CANDIDATES]]
        nearest = cKDTree(mesh.vertices).query(worst)[1]
        weights = np.array(current.fitted.vertex_weights)
        vertex = next(
            (
                int(k)
                for k in nearest
                if float(weights[k]) in SHARPEN_LADDER and (int(k), float(weights[k])) not in tried
            ),
            None,
        )
        if vertex is None:
            break
        tried.add((vertex, float(weights[vertex])))
        weights[vertex] = SHARPEN_LADDER[float(weights[vertex])]
        fitted, _ = fit_to_dense(
            current.fitted.with_weights(vertex_weights=weights),
            dense,
            iterations=SHARPEN_ITERATIONS,
        )
        trial = search.encoded(current.tri_faces, fitted, judge)
        if (
            trial.distance.rel_hausdorff < current.distance.rel_hausdorff
            and trial.distance.rel_rms <= rms_cap
        ):
            # Sharpening one vertex changes which of its neighbours pays off: retry them all.
            current, rejects = trial, 0
            tried.clear()
        else:
            rejects += 1
    return current


def _coarsest_grid(best: _Candidate, search: _Search, hausdorff: float | None) -> _Candidate:
    """``best`` on the coarsest quantisation grid whose measured distances stay within bounds.

    The grid of a candidate comes from a proxy: how far quantisation moves the tessellation's
    vertices. The tolerance is about the distance to the data, which noise along the surface
    hardly changes, so the proxy is conservative (on the mandible at 0.1 %, one bit coarser
    still measured 0.099 %). Bisection on the logarithm of the grid step, GRID_STEPS
    measurements; a grid is kept only with its RMS within GRID_MARGIN of the tolerance and,
    with a Hausdorff bound, its Hausdorff distance within GRID_MARGIN of the larger of the
    bound and ``best``'s own (a grid never undoes what the bound bought).
    """
    tolerance = search.tolerance
    assert tolerance is not None
    cap = None if hausdorff is None else max(hausdorff, best.distance.rel_hausdorff)

    def within(distance: SurfaceDistance) -> bool:
        return _within_bounds(distance, tolerance, cap, GRID_MARGIN)

    if not within(best.distance):
        return best
    fine = codec.position_error(best.fitted, position_bits=best.bits)
    coarse = GRID_RANGE * fine
    kept = best
    for _ in range(GRID_STEPS):
        middle = math.sqrt(fine * coarse)
        trial = search.on_grid(best, middle)
        if trial is not None and within(trial.distance) and len(trial.data) < len(kept.data):
            fine, kept = middle, trial
        else:
            coarse = middle
    return kept


def _fit_rms(mesh: LatticeMesh, dense: DenseTarget, seed: int) -> float:
    return _measure(mesh, dense, FIT_TESSELLATION + 1, 10_000, seed).rel_rms


# -- reading dense meshes ------------------------------------------------------------------------

DENSE_EXTENSIONS = (".stl", ".obj", ".ply", ".off", ".vtk", ".vtp", ".vtu")


def read_dense(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a dense mesh file as raw (vertices, triangles) arrays, nothing merged or repaired.

    STL/OBJ/PLY/OFF are read with trimesh (polygons triangulated), VTK formats with pyvista.

    Raises:
        LatticeMeshError naming the file for an unknown extension, an unreadable or garbled file,
        or a file without triangles; OSError if it cannot be opened.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in DENSE_EXTENSIONS:
        raise LatticeMeshError(
            f"{path}: unknown mesh file extension {ext!r}; expected one of {DENSE_EXTENSIONS}"
        )
    with open(path, "rb"):
        pass  # raises OSError (missing file, permissions) before any parser guesses
    try:
        if ext in (".vtk", ".vtp", ".vtu"):
            import pyvista as pv

            data = pv.read(path)
            surface = data.extract_surface(algorithm=None).triangulate()
            vertices = np.asarray(surface.points, dtype=np.float64)
            faces = np.asarray(surface.faces).reshape(-1, 4)[:, 1:]
        else:
            import trimesh

            loaded = trimesh.load(path, process=False, force="mesh")
            vertices = np.asarray(loaded.vertices, dtype=np.float64)
            faces = np.asarray(loaded.faces, dtype=np.int64)
    except LatticeMeshError:
        raise
    except Exception as exc:  # the readers raise many unrelated types on garbage
        raise LatticeMeshError(f"{path}: cannot read mesh: {exc}") from exc
    if len(faces) == 0:
        raise LatticeMeshError(f"{path}: file holds no triangles")
    return vertices, faces.astype(np.int64)


# -- command line --------------------------------------------------------------------------------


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
    )
    args.output.write_bytes(result.data)
    report = result.report
    if args.json:
        print(json.dumps({"output": str(args.output), **report.as_dict()}))
    else:
        print(report.clean.summary(), file=sys.stderr)
        print(f"wrote {args.output}")
        print(report.summary())
        if not report.reached:
            print(
                f"warning: tolerance {report.tolerance} / Hausdorff bound "
                f"{report.hausdorff_bound} not reached (RMS {report.rel_rms:.3g}, Hausdorff "
                f"{report.rel_hausdorff:.3g}); raise --faces cap or loosen them",
                file=sys.stderr,
            )
    return 0
