"""What a conversion does for the maximum distance: importance-steered collapses, sharpened
vertices, and more faces where the worst errors are.

Ridges and process tips hold the maximum distance, at 5-8x the RMS. :func:`refine` re-runs the
collapses with quadrics scaled up where the first lattice left large errors;
:func:`sharpen_worst` lowers the vertex weights nearest the worst points; and
:func:`tighten_hausdorff` grows the face count, steered by the worst errors seen so far, until a
Hausdorff bound is met.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.spatial import cKDTree

from lattice_core.convert.candidate import (
    SEARCH_SAMPLES,
    Candidate,
    Search,
    measure_distance,
    within_bounds,
)
from lattice_core.distance import ClosestPointQuery, SurfaceDistance
from lattice_core.fit import FIT_TESSELLATION, ProgressFn, fit_to_dense
from lattice_core.mesh import LatticeMesh
from lattice_core.simplify import QemHistory, simplify
from lattice_core.surface import round_mesh

# Second pass: quadrics of dense vertices scaled by 1 + (error / rms)^4 (see :func:`refine`);
# on the mandible, calcaneus and vertebra (F = 400) it cut Hausdorff by 6-35 % at equal RMS.
IMPORTANCE_POWER = 4.0
# With a Hausdorff bound: grow the face count, re-running the collapses with importance from
# every lattice tried so far (on the mandible, 432 -> 655 faces took the Hausdorff distance
# from 0.69 % to 0.39 % of the diagonal). Each step predicts the count from the distance still
# to go, taking it to fall as 1 / faces (fit-feasibility.md: F^-1 on the dense references),
# between HAUSDORFF_GROWTH and HAUSDORFF_MAX_GROWTH per step; the last step is the cap itself.
HAUSDORFF_GROWTH = 1.15
HAUSDORFF_MAX_GROWTH = 2.0
HAUSDORFF_STEPS = 12
HAUSDORFF_BISECTIONS = 2  # back from the first count within the bound
# With a Hausdorff bound, before (and with) more faces: the vertex nearest the worst point is
# sharpened one step down SHARPEN_LADDER (its vertex weight; the surface then passes closer to
# it) and the lattice refitted, kept when the Hausdorff distance falls. On the vertebra's 0.1 %
# lattice (257 vertices), four sharpened vertices took it from 0.72 % to 0.48 % of the diagonal
# for 20 bytes; more faces needed 1.9x the vertices for 0.43 %. Weight 0 (a corner) was worse.
SHARPEN_LADDER = {1.0: 0.5, 0.5: 0.25}
SHARPEN_TRIALS = 12
SHARPEN_GROWTH_TRIALS = 4  # per lattice of the Hausdorff growth (bisections and the last get all)
# Sharpening gains 10-35 % (see above): a lattice further than this from the bound grows first.
SHARPEN_REACH = 1.3
SHARPEN_REJECTS = 3  # consecutive rejected trials end the search
SHARPEN_ITERATIONS = 4
SHARPEN_CANDIDATES = 400  # worst points whose nearest vertices may be tried


def refine(best: Candidate, history: QemHistory, search: Search) -> Candidate:
    """Error-driven second pass: re-run the collapses with quadrics scaled up where the first
    lattice left large errors, so that ridges and process tips keep more vertices."""
    v, f = search.v, search.f
    importance = error_importance(best.mesh, v)
    again = simplify(
        history.vertices, history.faces, best.tri_faces, quadric_mesh=(v, f), importance=importance
    )
    return search.candidate(again, best.tri_faces)


def error_importance(mesh: LatticeMesh, v: np.ndarray) -> np.ndarray:
    """1 + (error / RMS)^IMPORTANCE_POWER per dense vertex, against the mesh's surface."""
    tess = round_mesh(mesh).tessellate(FIT_TESSELLATION + 1)
    error = ClosestPointQuery(tess.vertices, tess.faces)(v)[2]
    rms = max(float(np.sqrt(np.mean(error**2))), 1e-300)
    return 1.0 + (error / rms) ** IMPORTANCE_POWER


def tighten_hausdorff(
    best: Candidate,
    history: QemHistory,
    search: Search,
    hausdorff: float,
    cap: int,
    report: ProgressFn,
    tries: list[tuple[int, float, float]],
) -> tuple[Candidate, bool]:
    """More faces, spent where the worst errors are, until the Hausdorff bound is met.

    Each step grows the face count (see HAUSDORFF_GROWTH) and re-runs the collapses with
    quadrics scaled by the largest importance any lattice tried so far gave each dense vertex
    (a fresh map alone lets a fixed region fall back); each new lattice gets
    SHARPEN_GROWTH_TRIALS sharpening trials (:func:`sharpen_worst`) before it is judged. The
    first count within the bound (and the RMS tolerance) may overshoot, so up to
    HAUSDORFF_BISECTIONS counts halfway back (geometrically) are tried with full sharpening, and
    kept when within the bounds in fewer bytes.

    Returns:
        (the first candidate within the bounds, True), or, when ``cap`` faces or
        HAUSDORFF_STEPS steps did not reach them, (the one with the smallest Hausdorff
        distance, False).
    """
    v, f, tolerance = search.v, search.f, search.tolerance
    importance = np.ones(len(v))

    def collapsed_to(n: int, trials: int | None = SHARPEN_GROWTH_TRIALS) -> Candidate:
        nonlocal history
        if n > history.max_faces:
            history = simplify(v, f, n, intermediate_faces=6 * n)
        again = simplify(
            history.vertices, history.faces, n, quadric_mesh=(v, f), importance=importance
        )
        candidate = search.candidate(again, n)
        candidate = sharpen_worst(candidate, search, hausdorff, trials)
        tries.append((n, candidate.distance.rel_rms, candidate.distance.rel_hausdorff))
        return candidate

    def within(candidate: Candidate) -> bool:
        return within_bounds(candidate.distance, tolerance, hausdorff)

    candidate, closest = best, best
    failed = n = best.tri_faces
    for step in range(HAUSDORFF_STEPS):
        to_go = candidate.distance.rel_hausdorff / hausdorff
        growth = min(max(1.05 * to_go, HAUSDORFF_GROWTH), HAUSDORFF_MAX_GROWTH)
        n = min(int(n * growth), cap)
        if n <= failed:
            break  # at the cap already
        report("hausdorff", step / HAUSDORFF_STEPS)
        importance = np.maximum(importance, error_importance(candidate.mesh, v))
        candidate = collapsed_to(n)
        if candidate.distance.rel_hausdorff < closest.distance.rel_hausdorff:
            closest = candidate
        if within(candidate):
            # Bisect back toward the last count that missed, with full sharpening (which
            # growth steps only had a few trials of), while the bracket is wide.
            low = failed
            for _ in range(HAUSDORFF_BISECTIONS):
                middle = int(math.sqrt(low * candidate.tri_faces))
                if not low < middle < candidate.tri_faces or candidate.tri_faces < 1.1 * low:
                    break
                trial = collapsed_to(middle, None)
                if within(trial) and len(trial.data) < len(candidate.data):
                    candidate = trial
                else:
                    low = middle
            report("hausdorff", 1.0)
            return candidate, True
        failed = n
    # The closest lattice had a few sharpening trials as a growth step: give it the rest.
    closest = sharpen_worst(closest, search, hausdorff)
    report("hausdorff", 1.0)
    return closest, within(closest)


def sharpen_worst(
    best: Candidate, search: Search, hausdorff: float, trials: int | None = None
) -> Candidate:
    """Sharpen the vertices nearest the worst points while that lowers the Hausdorff distance.

    Smooth surfaces round off process tips and ridge corners, and a least-squares fit cannot
    pull them out without bulging the neighbourhood. A lower vertex weight shrinks that
    vertex's V-face, so the surface passes closer to the vertex and the fit can reach the tip
    locally. Each trial steps one vertex down SHARPEN_LADDER (the nearest to the worst point
    whose weight was not tried yet) and refits; it is kept when the Hausdorff distance falls
    and the RMS stays within the tolerance (without one, within 1.1x the start's). Stops within
    the bound, after ``trials`` trials (default SHARPEN_TRIALS) or after SHARPEN_REJECTS
    rejections in a row. The kept
    lattice is encoded once, at the end. A weight costs about two bytes in the ``.lat`` file.

    Trials are measured as the search measures (n = 4, SEARCH_SAMPLES samples per side) but on
    samples of another seed (they are kept on the lowest measurement, so they would fit the
    samples they are judged on); the returned candidate carries that measurement.
    """
    dense = search.dense

    def judge(mesh: LatticeMesh) -> SurfaceDistance:
        return measure_distance(mesh, dense, FIT_TESSELLATION + 1, SEARCH_SAMPLES, search.seed + 1)

    fitted, distance = best.fitted, judge(best.mesh)
    start = distance
    tried, rejects = set(), 0
    # Without a tolerance (a fixed face count) the RMS may grow by at most 10 %.
    rms_cap = search.tolerance or 1.1 * distance.rel_rms
    for _ in range(SHARPEN_TRIALS if trials is None else trials):
        if distance.rel_hausdorff <= hausdorff or rejects >= SHARPEN_REJECTS:
            break
        tess = round_mesh(fitted).tessellate(FIT_TESSELLATION + 1)
        points = np.vstack([dense.vertices, tess.vertices])
        errors = np.r_[
            ClosestPointQuery(tess.vertices, tess.faces)(dense.vertices)[2],
            dense.query(tess.vertices)[2],
        ]
        worst = points[np.argsort(-errors)[:SHARPEN_CANDIDATES]]
        nearest = cKDTree(fitted.vertices).query(worst)[1]
        weights = np.array(fitted.vertex_weights)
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
        trial, _ = fit_to_dense(
            fitted.with_weights(vertex_weights=weights), dense, iterations=SHARPEN_ITERATIONS
        )
        measured = judge(trial)
        if measured.rel_hausdorff < distance.rel_hausdorff and measured.rel_rms <= rms_cap:
            # Sharpening one vertex changes which of its neighbours pays off: retry them all.
            fitted, distance, rejects = trial, measured, 0
            tried.clear()
        else:
            rejects += 1
    if distance is start:
        return dataclasses.replace(best, distance=start)
    return search.encoded(best.tri_faces, fitted, judge)
