"""Which point of a moving model a recorded path belongs to: the rest point that fits best.

A motion capture or a simulation often records, besides the model's poses, the path of one
landmark (the lower incisal point) as displacements from rest. With poses ``x(t) = R(t) p + T(t)``
the displacement of rest point ``p`` is ``d(t) = (R(t) - I) p + T(t)``, linear in ``p``, so the
rest point that reproduces a recorded path best is a 3x3 least-squares solve, and the best of a
set of candidates (a model's vertices) is one quadratic form per candidate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RestPointFit:
    """A rest point and how well its path reproduces the recorded one.

    point: (3,) rest coordinates (mm).
    rms: root-mean-square distance between its displacements and the recorded ones (mm).
    max: the largest such distance (mm).
    samples: the number of poses compared.
    candidate: the index of the point among the candidates, or None for the free fit.
    conditioning: smallest singular value over the largest of the stacked (R - I) system; near
        0 when the motion hardly constrains a direction (a pure hinge leaves the point's place
        along its axis free).
    """

    point: np.ndarray
    rms: float
    max: float
    samples: int
    candidate: int | None
    conditioning: float


def fit_rest_point(
    matrices: np.ndarray, displacements: np.ndarray, candidates: np.ndarray | None = None
) -> RestPointFit:
    """The rest point whose path under ``matrices`` best matches ``displacements``.

    Args:
        matrices: (N, 4, 4) poses of the model at the recorded times.
        displacements: (N, 3) the recorded displacements from rest at those times (mm).
        candidates: (C, 3) points to choose from (e.g. the model's vertices); None solves for
            the free least-squares point.

    Returns:
        The fit; ``rms`` and ``max`` are over the N samples.
    """
    a = matrices[:, :3, :3] - np.eye(3)  # (N, 3, 3)
    b = displacements - matrices[:, :3, 3]  # (N, 3): want a @ p == b
    stacked = a.reshape(-1, 3)
    singular = np.linalg.svd(stacked, compute_uv=False)
    conditioning = float(singular[-1] / singular[0]) if singular[0] > 0 else 0.0
    index: int | None = None
    if candidates is None:
        point = np.linalg.lstsq(stacked, b.reshape(-1), rcond=None)[0]
    else:
        # |A c - b|^2 summed over samples = c' G c - 2 c' h + k, for every candidate at once.
        gram = np.einsum("nij,nik->jk", a, a)
        h = np.einsum("nij,ni->j", a, b)
        cost = np.einsum("cj,jk,ck->c", candidates, gram, candidates) - 2 * candidates @ h
        index = int(np.argmin(cost))
        point = np.asarray(candidates[index], dtype=np.float64)
    residual = np.linalg.norm(np.einsum("nij,j->ni", a, point) - b, axis=1)
    return RestPointFit(
        point=np.asarray(point, dtype=np.float64),
        rms=float(np.sqrt(np.mean(residual**2))),
        max=float(residual.max()),
        samples=len(residual),
        candidate=index,
        conditioning=conditioning,
    )


def read_displacements(path, *, max_bytes: int = 16 << 20) -> tuple[np.ndarray, np.ndarray]:
    """(times (N,), displacements (N, 3)) of a whitespace displacement file (time x y z per
    line, mm, as ``incisorDisp.raw``); LatticeMeshError naming the line of a bad row, or the
    file when it is over ``max_bytes``."""
    import os

    from lattice_core.motion.poses import PoseFileError

    size = os.stat(path).st_size
    if size > max_bytes:
        raise PoseFileError(path, f"the file has {size} bytes; the limit is {max_bytes}")
    times, rows = [], []
    with open(path, "rb") as handle:
        for number, line in enumerate(handle, start=1):
            tokens = line.split()
            if not tokens or tokens[0].startswith(b"#"):
                continue
            if len(tokens) != 4:
                raise PoseFileError(path, f"{len(tokens)} columns; expected time x y z", number)
            try:
                values = [float(t) for t in tokens]
            except ValueError:
                raise PoseFileError(path, "a value is not a number", number) from None
            if not np.isfinite(values).all():
                raise PoseFileError(path, "a value is not finite", number)
            times.append(values[0])
            rows.append(values[1:])
    if not times:
        raise PoseFileError(path, "the file has no rows")
    return np.array(times), np.array(rows)
