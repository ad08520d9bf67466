"""The conversion's entry points and its search over face counts (see :mod:`lattice_core.convert`).

With a ``tolerance`` (wanted symmetric RMS distance relative to the input's bounding-box
diagonal) the face count is searched: start coarse, predict the next count from the measured
error (RMS falls about as 1/F on dense references), and stop at the first count that meets it.
An error-driven second QEM pass then keeps more vertices where the first lattice was worst
(:mod:`lattice_core.convert.hausdorff` also handles a Hausdorff bound). Last, the quantisation
grid coarsens while the measured distances stay within the bounds (:func:`coarsest_grid`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np

from lattice_core import codec
from lattice_core.clean import CleanReport, clean_mesh
from lattice_core.convert.candidate import (
    REPORT_TESSELLATION,
    Candidate,
    Search,
    measure_distance,
    within_bounds,
)
from lattice_core.convert.hausdorff import (
    SHARPEN_REACH,
    refine,
    sharpen_worst,
    tighten_hausdorff,
)
from lattice_core.dense import check_dense
from lattice_core.distance import SurfaceDistance
from lattice_core.features import sharp_edges
from lattice_core.fit import DenseTarget, ProgressFn
from lattice_core.mesh import LatticeMesh
from lattice_core.simplify import QemHistory, simplify
from lattice_core.topology import LatticeMeshError
from lattice_core.units import DEFAULT_UNITS, unknown_units

DEFAULT_TOLERANCE = 1e-3
MIN_FACES = 24
MAX_TRIES = 12  # face counts per RMS search (the cap usually ends it first)
REPORT_RETRIES = 2  # searches aimed lower when the report's measurement misses a bound
SEARCH_CAP = 10_000  # largest lattice triangle count the tolerance search tries
SMALL_INPUT = 2_000  # inputs up to this many faces may keep all of them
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

    ``rms``/``hausdorff``/``mean``/``diagonal`` are in ``units`` (the input's, which the
    ``.lat`` header records), ``rel_*`` relative to the input's bounding-box diagonal.
    ``tries`` lists (triangle faces before quad merging, relative RMS, relative Hausdorff
    distance, as the search measured them) of the face counts the search fitted. ``creases``
    counts edges of weight 0, ``sharpened`` vertices of weight below 1. ``bytes`` is the
    encoded ``.lat`` size. ``reached`` is true when the RMS tolerance and the Hausdorff bound
    (if any) were both met, as this report measures them; otherwise ``reason`` says what
    stopped the search (and the mesh is the closest it found).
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
    tries: tuple[tuple[int, float, float], ...]
    clean: CleanReport = field(repr=False)
    hausdorff_bound: float | None = None
    units: str = DEFAULT_UNITS
    reason: str = ""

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
            f"RMS {self.rel_rms * 100:.4f} % of diagonal ({self.rms:.4g} {self.units}), "
            f"Hausdorff {self.rel_hausdorff * 100:.4f} % ({self.hausdorff:.4g} {self.units}), "
            f"diagonal {self.diagonal:.4g} {self.units}\n"
            f"{self.seconds:.1f} s"
        )


@dataclass(frozen=True)
class ConversionResult:
    """The converted (decoded) Lattice mesh, its ``.lat`` bytes and the report."""

    mesh: LatticeMesh
    data: bytes
    report: ConversionReport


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
    units: str = DEFAULT_UNITS,
) -> ConversionResult:
    """Convert a dense triangle mesh into a Lattice mesh and measure the result.

    Args:
        vertices: (V, 3) dense positions, in ``units``.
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
        units: length unit of the positions (one of :data:`lattice_core.units.UNIT_TO_METRES`):
            the ``.lat`` header records it and the report's distances are in it.

    Returns:
        A :class:`ConversionResult`: the decoded mesh (what a ``.lat`` reader gets), its bytes and
        the :class:`ConversionReport`.

    Raises:
        LatticeMeshError for empty or non-finite input, coordinates beyond
        :data:`lattice_core.dense.MAX_COORDINATE`, bad indices, a non-orientable mesh, a
        tolerance or Hausdorff bound outside (0, 1), or ``max_faces`` < 24.
    """
    t0 = time.perf_counter()
    if tolerance is not None and not 0 < tolerance < 1:
        raise LatticeMeshError(f"tolerance must be in (0, 1) (relative RMS), got {tolerance}")
    if hausdorff is not None and not 0 < hausdorff < 1:
        raise LatticeMeshError(f"hausdorff must be in (0, 1) (relative maximum), got {hausdorff}")
    if max_faces is not None and max_faces < MIN_FACES:
        raise LatticeMeshError(f"max_faces must be >= {MIN_FACES}, got {max_faces}")
    if unknown_units(units):
        raise LatticeMeshError(unknown_units(units))
    if tolerance is None and max_faces is None:
        tolerance = DEFAULT_TOLERANCE
    report = progress or (lambda stage, fraction: None)

    vertices, faces = check_dense(vertices, faces, "input mesh")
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
        cap = start = min(int(max_faces or 0), len(f))
        cap_reason = f"the face count is fixed at {cap} (max_faces without a tolerance)"
    else:
        start = int(np.clip(RMS_TIMES_FACES / tolerance / 2, MIN_FACES, cap))
        if max_faces is not None and cap == max_faces:
            why = "max_faces"
        elif cap == SEARCH_CAP:
            why = f"at most {SEARCH_CAP}"
        elif len(f) <= SMALL_INPUT:
            why = f"all of the input's {len(f)} faces"
        else:
            why = f"half the input's {len(f)} faces, at least {SMALL_INPUT}"
        cap_reason = f"the search's cap of {cap} lattice triangles ({why})"
    history = simplify(
        v, f, min(start, len(f)), intermediate_faces=max(6 * start, 2000), progress=progress
    )
    header = {"metadata": metadata, "units": units}
    search = Search(v, f, dense, sharp, quads, iterations, tolerance, header, seed)
    tries: list[tuple[int, float, float]] = []
    faces = _FaceSearch(search, history, start, cap, report, progress, tries)
    aim_rms, aim_hausdorff = tolerance, hausdorff
    for _ in range(1 + REPORT_RETRIES):
        best, stop = faces.run(aim_rms, aim_hausdorff)
        final, best = _finish(best, search, faces.aimed(aim_rms), aim_hausdorff, n_samples, report)
        if within_bounds(final, tolerance, hausdorff) or stop:
            break
        # The report's measurement (finer tessellation, more samples) misses a bound that the
        # search's met: aim below it by the margin it missed by, and search again.
        if tolerance is not None and final.rel_rms > tolerance:
            aim_rms = aim_rms * 0.98 * tolerance / final.rel_rms
        if hausdorff is not None and final.rel_hausdorff > hausdorff:
            aim_hausdorff = aim_hausdorff * 0.98 * hausdorff / final.rel_hausdorff
    reached = within_bounds(final, tolerance, hausdorff)
    reason = ""
    if not reached:
        reason = (
            f"{stop}: {cap_reason}"
            if stop
            else f"the report's measurement (n = {REPORT_TESSELLATION}, {n_samples} samples per "
            f"side) stayed outside the bounds after {1 + REPORT_RETRIES} searches aimed below them"
        )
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
        reached=reached,
        tries=tuple(tries),
        clean=cleaned.report,
        hausdorff_bound=hausdorff,
        units=units,
        reason=reason,
    )
    return ConversionResult(mesh, best.data, rep)


@dataclass(eq=False)
class _FaceSearch:
    """The search over face counts of one conversion; ``history`` grows as counts do."""

    search: Search
    history: QemHistory
    start: int
    cap: int
    report: ProgressFn
    progress: ProgressFn | None
    tries: list[tuple[int, float, float]]

    def aimed(self, tolerance: float | None) -> Search:
        """The search's settings with the RMS aimed at ``tolerance``."""
        return dataclasses.replace(self.search, tolerance=tolerance)

    def attempt(self, search: Search, n: int) -> Candidate:
        if n > self.history.max_faces:
            v, f = search.v, search.f
            self.history = simplify(
                v, f, self.start, intermediate_faces=6 * n, progress=self.progress
            )
        self.report(f"faces {n}", 0.0)
        candidate = search.candidate(self.history, n, self.progress)
        self.tries.append((n, candidate.distance.rel_rms, candidate.distance.rel_hausdorff))
        return candidate

    def run(self, tolerance: float | None, hausdorff: float | None) -> tuple[Candidate, str]:
        """The smallest lattice found within the bounds (the search's measurement); returns
        (it, "") or (the closest one, what stopped the search short of the bounds)."""
        search = self.aimed(tolerance)
        best, stop = self._rms(search, hausdorff) if tolerance is not None else (None, "")
        if best is None:
            best = self.attempt(search, self.start)
        refined = refine(best, self.history, search)
        if (
            refined.distance.rel_hausdorff < best.distance.rel_hausdorff
            and refined.distance.rel_rms
            <= (tolerance if tolerance is not None else 1.05 * best.distance.rel_rms)
        ):
            best = refined
        if hausdorff is not None and hausdorff < best.distance.rel_hausdorff <= (
            SHARPEN_REACH * hausdorff
        ):
            self.report("sharpen", 0.0)
            best = sharpen_worst(best, search, hausdorff)
            self.report("sharpen", 1.0)
        if hausdorff is not None and best.distance.rel_hausdorff > hausdorff and not stop:
            best, met = tighten_hausdorff(
                best, self.history, search, hausdorff, self.cap, self.report, self.tries
            )
            if not met:
                stop = (
                    f"Hausdorff distance {best.distance.rel_hausdorff:.4g} > {hausdorff:g} "
                    f"with sharpened vertices and up to {self.cap} faces"
                )
        return best, stop

    def _rms(self, search: Search, hausdorff: float | None) -> tuple[Candidate, str]:
        """Face counts from ``start`` up: the first within the tolerance, or the closest one
        at the cap (with why it stopped)."""
        tolerance = search.tolerance
        assert tolerance is not None
        best: Candidate | None = None
        closest: Candidate | None = None
        failed, n, bisected = 0, self.start, False
        for _ in range(MAX_TRIES):
            candidate = self.attempt(search, n)
            if candidate.distance.rel_rms <= tolerance:
                if best is None or len(candidate.data) < len(best.data):
                    best = candidate
                # One bisection toward the last failing count when the jump was large (but not
                # when the Hausdorff bound is missed already: fewer faces would miss it more).
                misses = hausdorff is not None and candidate.distance.rel_hausdorff > hausdorff
                if failed and not bisected and n > 1.3 * failed and not misses:
                    n, bisected = int(math.sqrt(failed * n)), True
                    continue
                return best, ""
            if closest is None or candidate.distance.rel_rms < closest.distance.rel_rms:
                closest = candidate
            failed = max(failed, n)
            if best is not None:
                return best, ""
            if n >= self.cap:
                return closest, f"RMS {closest.distance.rel_rms:.4g} > {tolerance:g}"
            ratio = candidate.distance.rel_rms / tolerance
            n = min(self.cap, int(n * min(max(1.1 * ratio**1.1, 1.25), 3.0)))
        assert closest is not None
        return best or closest, "" if best else (
            f"RMS {closest.distance.rel_rms:.4g} > {tolerance:g} after {MAX_TRIES} face counts"
        )


def _finish(
    best: Candidate,
    search: Search,
    aimed: Search,
    hausdorff: float | None,
    n_samples: int,
    report: ProgressFn,
) -> tuple[SurfaceDistance, Candidate]:
    """The coarsest grid within the bounds (with a tolerance), then the report's measurement:
    (its distance, the candidate it measured)."""
    report("grid", 0.0)
    coarser = best if aimed.tolerance is None else coarsest_grid(best, aimed, hausdorff)
    report("grid", 1.0)
    report("measure", 0.0)
    dense, seed = search.dense, search.seed
    final = measure_distance(best.mesh, dense, REPORT_TESSELLATION, n_samples, seed)
    if coarser is not best:
        # The report's measurement has the last word: keep the coarser grid only within bounds.
        on_coarser = measure_distance(coarser.mesh, dense, REPORT_TESSELLATION, n_samples, seed)
        cap = None if hausdorff is None else max(hausdorff, final.rel_hausdorff)
        if within_bounds(on_coarser, aimed.tolerance, cap):
            best, final = coarser, on_coarser
    report("measure", 1.0)
    return final, best


def coarsest_grid(best: Candidate, search: Search, hausdorff: float | None) -> Candidate:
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
        return within_bounds(distance, tolerance, cap, GRID_MARGIN)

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
