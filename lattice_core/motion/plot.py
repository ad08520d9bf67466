"""The paths of points on a moving model, drawn as a clinician reads jaw tracings (PNG).

Three panels, each path shown as its displacement from where the point is at the track's start
(at rest, for a motion that starts with the teeth together), so every path starts at the origin
and the figures are the movement itself, in mm:

- the sagittal plane (seen from the side: anterior to the right, up is up), where the incisal
  path of opening and closing and the condyles' forward-and-down translation are read;
- the frontal plane (seen from the front: the model's lateral axis across, up is up), where the
  chewing cycle's sideways swing shows;
- each point's distance from rest over time (mm): the incisal opening, the condylar translation.

The planes come from the model's frame: ``anterior`` and ``up`` (defaults: the ArtiSynth jaw's
frame, which is DICOM's LPS, anterior -y and superior +z); lateral is ``up x anterior``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from lattice_core.atomic import atomic_write
from lattice_core.motion.rigid import apply_matrices, pose_matrices

#: Model-frame directions of the default planes (LPS: anterior is -y, superior +z).
ANTERIOR = (0.0, -1.0, 0.0)
UP = (0.0, 0.0, 1.0)
#: Samples of a path at most (a denser track is sampled uniformly).
MAX_SAMPLES = 4096


@dataclass(frozen=True)
class PointPath:
    """Where one point of a moving model is over time.

    name: its label ("Lower incisor").
    times: (M,) s.
    points: (M, 3) positions (mm, the frame the planes are given in).
    rest: (3,) where it is at rest: displacements are from there (mm, same frame).
    """

    name: str
    times: np.ndarray
    points: np.ndarray
    rest: np.ndarray

    @property
    def displacement(self) -> np.ndarray:
        """(M, 3) points minus the rest position."""
        return self.points - self.rest


def track_path(name: str, times: ArrayLike, poses: ArrayLike, point: ArrayLike) -> PointPath:
    """The path of model point ``point`` (3,) under a track's keyframes (times (K,), poses
    (K, 7)), sampled at the keyframes (uniformly when there are more than MAX_SAMPLES), as
    playback interpolates them; at rest where the track starts."""
    times = np.asarray(times, dtype=np.float64)
    at = times if len(times) <= MAX_SAMPLES else np.linspace(times[0], times[-1], MAX_SAMPLES)
    points = apply_matrices(pose_matrices(times, np.asarray(poses), at), np.asarray(point))
    return PointPath(name, at, points, points[0].copy())


def plot_paths(
    paths: list[PointPath],
    out: str | os.PathLike,
    *,
    title: str = "",
    anterior: tuple[float, float, float] = ANTERIOR,
    up: tuple[float, float, float] = UP,
) -> Path:
    """Write the three panels of the module docstring as a PNG; returns its path.

    Raises:
        ValueError when there is no path, or ``anterior`` and ``up`` are not perpendicular
        unit-able directions.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not paths:
        raise ValueError("no path to plot")
    front = np.asarray(anterior, dtype=np.float64)
    top = np.asarray(up, dtype=np.float64)
    if np.linalg.norm(front) == 0 or np.linalg.norm(top) == 0:
        raise ValueError("anterior and up must be non-zero directions")
    front, top = front / np.linalg.norm(front), top / np.linalg.norm(top)
    if abs(front @ top) > 1e-6:
        raise ValueError(f"anterior {anterior} and up {up} are not perpendicular")
    side = np.cross(top, front)

    fig, (sagittal, frontal, over_time) = plt.subplots(
        1, 3, figsize=(15, 5.2), gridspec_kw={"width_ratios": [1, 1, 1.25]}
    )
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, path in enumerate(paths):
        color = colors[k % len(colors)]
        d = path.displacement
        a, v, s = d @ front, d @ top, d @ side
        sagittal.plot(a, v, color=color, lw=1.6, label=path.name)
        frontal.plot(s, v, color=color, lw=1.6, label=path.name)
        distance = np.linalg.norm(d, axis=1)
        over_time.plot(path.times, distance, color=color, lw=1.6, label=path.name)
        far = int(np.argmax(distance))
        for axes, x in ((sagittal, a), (frontal, s)):
            axes.plot([x[far]], [v[far]], "o", color=color, ms=5)
        over_time.annotate(
            f"{distance[far]:.1f} mm",
            (path.times[far], distance[far]),
            textcoords="offset points",
            xytext=(4, 4),
            color=color,
            fontsize=9,
        )
    for axes, label in ((sagittal, "anterior (mm)"), (frontal, "lateral, model +x (mm)")):
        axes.plot([0], [0], "k+", ms=10, mew=1.5)
        axes.set_xlabel(label)
        axes.set_ylabel("up (mm)")
        axes.set_aspect("equal", adjustable="datalim")
        axes.grid(True, lw=0.4, alpha=0.6)
    sagittal.set_title("Sagittal plane (from the side)")
    frontal.set_title("Frontal plane (from the front)")
    over_time.set_title("Distance from rest")
    over_time.set_xlabel("time (s)")
    over_time.set_ylabel("translation (mm)")
    over_time.grid(True, lw=0.4, alpha=0.6)
    over_time.legend(loc="upper right", fontsize=9)
    sagittal.text(0.02, 0.02, "+ rest   o farthest", transform=sagittal.transAxes, fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path_out = Path(out)
    atomic_write(path_out, lambda handle: fig.savefig(handle, format="png", dpi=110))
    plt.close(fig)
    return path_out
