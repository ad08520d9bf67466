"""One face count of a conversion: a lattice collapsed, fitted, quantised, decoded and measured.

:class:`Search` holds what every candidate lattice of one conversion is fitted to and encoded
with; :class:`Candidate` is one such lattice, as the ``.lat`` file holds it and as the search
measured it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from lattice_core import codec
from lattice_core.codec.lat import MAX_POSITION_BITS, MIN_POSITION_BITS
from lattice_core.distance import SurfaceDistance, surface_distance
from lattice_core.features import SharpEdges, crease_weights, merge_quads
from lattice_core.fit import FIT_TESSELLATION, DenseTarget, ProgressFn, fit_to_dense
from lattice_core.inverse import inverse_round
from lattice_core.mesh import LatticeMesh
from lattice_core.simplify import QemHistory
from lattice_core.surface import round_mesh
from lattice_core.topology import LatticeMeshError

REPORT_TESSELLATION = 8  # tessellation number of the report's measurement
SEARCH_SAMPLES = 30_000  # samples per side of the search's measurement
MIN_QUANTISATION_RMS = 2e-5  # relative to the diagonal
QUANTISATION_SHARE = 0.35  # of the wanted RMS given to quantisation (RMS displacement)


@dataclass(frozen=True)
class Candidate:
    """One encoded lattice: ``fitted`` before quantisation (in the codec's canonical order),
    ``mesh`` as decoded from ``data``, and its distances as the search measures them (once
    through :func:`sharpen_worst`, as it judges them)."""

    tri_faces: int
    fitted: LatticeMesh
    mesh: LatticeMesh
    data: bytes
    bits: int
    distance: SurfaceDistance


def within_bounds(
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
class Search:
    """What every candidate lattice of one conversion is fitted to and encoded with."""

    v: np.ndarray
    f: np.ndarray
    dense: DenseTarget
    sharp: SharpEdges | None
    quads: bool
    iterations: int
    tolerance: float | None
    header: dict  # codec.encode's metadata and units
    seed: int

    def candidate(
        self, history: QemHistory, n_faces: int, progress: ProgressFn | None = None
    ) -> Candidate:
        """The lattice of ``n_faces`` collapsed triangles, fitted, then encoded with the fewest
        bits its error budget allows, decoded and measured (what a .lat reader gets)."""
        fitted = fitted_lattice(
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
    ) -> Candidate:
        """``fitted`` encoded with the fewest bits its error budget allows, decoded, and
        measured by ``measure`` (default: the search's measurement)."""
        budget = quantisation_budget(self.tolerance, fit_rms(fitted, self.dense, self.seed))
        canonical = codec.canonical_order(fitted)
        max_moved = budget * self.dense.diagonal
        data, bits, decoded = encode_fewest_bits(canonical, max_moved, self.header)
        distance = (measure or self.measure)(decoded)
        return Candidate(n_faces, canonical, decoded, data, bits, distance)

    def measure(self, mesh: LatticeMesh) -> SurfaceDistance:
        return measure_distance(mesh, self.dense, FIT_TESSELLATION + 1, SEARCH_SAMPLES, self.seed)

    def on_grid(self, candidate: Candidate, max_error: float) -> Candidate | None:
        """``candidate``'s lattice on the grid whose vertex error is ``max_error`` (model
        units), measured; None where the grid snaps a thin control face flat."""
        data = codec.encode(candidate.fitted, tolerance=max_error, **self.header)
        try:
            decoded, info = codec.decode_with_info(data)
        except codec.CodecError:
            return None
        return dataclasses.replace(
            candidate, mesh=decoded, data=data, bits=info.position_bits,
            distance=self.measure(decoded),
        )  # fmt: skip


def fitted_lattice(
    history: QemHistory,
    n_faces: int,
    dense: DenseTarget,
    sharp: SharpEdges | None,
    *,
    quads: bool,
    iterations: int,
    progress: ProgressFn | None,
) -> LatticeMesh:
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


def quantisation_budget(tolerance: float | None, fit_rms: float) -> float:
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


def encode_fewest_bits(
    canonical: LatticeMesh, max_moved: float, header: dict
) -> tuple[bytes, int, LatticeMesh]:
    """Fewest position bits whose quantisation moves the surface by <= ``max_moved`` (RMS).

    The mesh is in the codec's canonical order (no permutation is stored), so the decoded mesh
    has the same numbering and the surface displacement is measured vertex by vertex on the
    tessellation (an upper bound of the change in distance to the data). A grid can snap a thin
    control face flat, and the decoder rejects the stream: that grid is skipped.

    Args:
        canonical: the lattice, in canonical order.
        max_moved: RMS displacement allowed, in model units.
        header: keyword arguments of :func:`lattice_core.codec.encode` (metadata, units).

    Returns:
        (the bytes, their position bits, the mesh they decode to). Without a grid within
        ``max_moved``, the decodable grid that moves the surface least (the finest, usually).

    Raises:
        LatticeMeshError when no grid of 8..24 bits gives a stream that decodes.
    """
    T = round_mesh(canonical).tessellation_matrix(FIT_TESSELLATION)
    reference = T @ canonical.vertices
    best: tuple[float, bytes, int, LatticeMesh] | None = None
    for bits in range(MIN_POSITION_BITS, MAX_POSITION_BITS + 1):
        data = codec.encode(canonical, position_bits=bits, **header)
        try:
            decoded = codec.decode(data)
        except codec.CodecError:
            continue
        moved = float(np.sqrt(np.mean(np.sum((T @ decoded.vertices - reference) ** 2, axis=1))))
        if moved <= max_moved:
            return data, bits, decoded
        if best is None or moved < best[0]:
            best = (moved, data, bits, decoded)
    if best is None:
        raise LatticeMeshError(
            f"no quantisation grid of {MIN_POSITION_BITS}..{MAX_POSITION_BITS} bits "
            f"keeps the lattice's {canonical.n_faces} control faces valid: every one snaps a "
            "thin face flat"
        )
    return best[1], best[2], best[3]


def measure_distance(
    mesh: LatticeMesh, dense: DenseTarget, n: int, n_samples: int, seed: int
) -> SurfaceDistance:
    """METRO distance between ``mesh``'s surface tessellated at ``n`` and the dense mesh."""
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


def fit_rms(mesh: LatticeMesh, dense: DenseTarget, seed: int) -> float:
    """A quick relative RMS distance (n = 4, 10,000 samples): what quantisation budgets from."""
    return measure_distance(mesh, dense, FIT_TESSELLATION + 1, 10_000, seed).rel_rms
