"""Volume -> dense surface -> Lattice mesh: the reconstruction pipeline of the seed (section 3).

:func:`reconstruct_surface` is the dense step (segmentation, marching cubes or contour tiling,
Taubin smoothing) and is usable on its own; :func:`reconstruct_surface_with_info` also says how
the surface was made. :func:`reconstruct` adds the conversion to a Lattice mesh with
:func:`lattice_core.convert.convert_with_report`, imported only when needed (it is heavy).
:func:`reconstruct_with_report` returns the conversion's result (mesh, ``.lat`` bytes, figures).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lattice_core.volume.contours import (
    character_point_contours,
    load_character_points,
    parse_axis,
    segmentation_contours,
)
from lattice_core.volume.data import Progress, Volume, VolumeError, report
from lattice_core.volume.segment import segment
from lattice_core.volume.surface import check_closed, marching_cubes_surface, taubin_smooth
from lattice_core.volume.tiling import tile_contour_stack

METHODS = ("marching_cubes", "contours")
#: Marching cubes needs at least this many samples along every axis ...
MIN_SLICES = 4
#: ... and slices at most this many times farther apart than the finest spacing; sparser stacks
#: give terraced slabs, and the contour method (or character points) suits them better.
MAX_ANISOTROPY = 10.0


@dataclass(frozen=True, eq=False)
class DenseSurface:
    """A reconstructed dense surface and how it was made.

    ``vertices`` (V, 3) float64 world mm, ``faces`` (F, 3) int64 outward-wound triangles;
    ``info`` holds JSON-ready facts (method, level, components, voxel counts, mesh checks).
    """

    vertices: np.ndarray
    faces: np.ndarray
    info: Mapping[str, Any] = field(default_factory=dict)


def check_sampling(volume: Volume, *, max_anisotropy: float = MAX_ANISOTROPY) -> None:
    """Raise VolumeError, saying why, when the grid is too coarse for marching cubes.

    The checks: at least :data:`MIN_SLICES` samples along every axis, and the largest spacing at
    most ``max_anisotropy`` times the smallest. The message names slice count, spacing and pixel
    size, and points to the contour method.
    """
    spacing = volume.spacing
    coarse = int(np.argmax(spacing))
    fine = float(spacing.min())
    ratio = float(spacing[coarse] / fine)
    problems = []
    few = [a for a in range(3) if volume.shape[a] < MIN_SLICES]
    if few:
        problems.append(
            f"only {volume.shape[few[0]]} slices along {'ijk'[few[0]]} (at least {MIN_SLICES} "
            "are needed)"
        )
    if ratio > max_anisotropy:
        problems.append(
            f"slices {ratio:.1f}x farther apart than the pixels (limit {max_anisotropy:g})"
        )
    if problems:
        raise VolumeError(
            "cannot reconstruct a surface with marching cubes: the volume has "
            f"{volume.shape[coarse]} slices {spacing[coarse]:.4g} mm apart along "
            f"{'ijk'[coarse]} with {fine:.4g} mm pixels: "
            + "; ".join(problems)
            + ". Use method='contours' (--method contours) to tile the slice contours, or "
            "character points (--contours), or a denser series"
        )


def reconstruct_surface(volume: Volume, **options: Any) -> tuple[np.ndarray, np.ndarray]:
    """Dense closed surface ``(vertices, faces)`` of a structure of ``volume``, in world mm.

    (V, 3) float64 vertices and (F, 3) int64 outward-wound triangles; the options are those of
    :func:`reconstruct_surface_with_info`.
    """
    surface = reconstruct_surface_with_info(volume, **options)
    return surface.vertices, surface.faces


def reconstruct_surface_with_info(
    volume: Volume,
    *,
    threshold: float | None = None,
    preset: str | None = None,
    contours: dict | str | Path | None = None,
    seed: tuple[float, float, float] | None = None,
    largest: bool = True,
    fill_cavities: bool = False,
    method: str = "marching_cubes",
    axis: str | int = "z",
    smoothing: int | None = None,
    step: int = 1,
    max_anisotropy: float = MAX_ANISOTROPY,
    progress: Progress | None = None,
) -> DenseSurface:
    """Dense closed surface of a structure of ``volume``, in world mm, with facts about it.

    Returns a :class:`DenseSurface`.

    Args:
        volume: the volume (see :func:`lattice_core.volume.read_volume`).
        threshold: iso level in volume units (HU for CT) ...
        preset: ... or ``"bone"`` / ``"skin"`` (see :mod:`lattice_core.volume.segment`).
        contours: character points instead of a threshold: a parsed JSON object or a path to
            one (see :mod:`lattice_core.volume.contours`). Exclusive with threshold/preset.
        seed: world point (mm) in the wanted component; default keeps the largest.
        largest: with no seed, keep the largest component (True) or all components (False).
        fill_cavities: drop enclosed inner surfaces (see :func:`segment`).
        method: ``"marching_cubes"`` (default) or ``"contours"``: marching squares per slice
            along ``axis`` tiled into a surface (for sparse slice stacks). Character points
            always use contour tiling.
        axis: stacking axis for ``method="contours"``.
        smoothing: Taubin lambda/mu iterations (0 = none); keeps the size (no shrinking).
            Default 10 for marching cubes (removes voxel terracing) and 0 for contour tiling,
            whose long slab triangles and flat caps the umbrella Laplacian would crumple.
        step: marching-cubes step in voxels.
        max_anisotropy: marching-cubes refusal limit, see :func:`check_sampling`.
        progress: optional ``progress(stage, fraction)``.

    Raises:
        VolumeError for inconsistent options (none or several of threshold/preset/contours, an
        unknown method), a grid too coarse for marching cubes, and the segmentation and contour
        errors of the steps.
    """
    given = [name for name, v in (("threshold", threshold), ("preset", preset),
                                  ("contours", contours)) if v is not None]  # fmt: skip
    if len(given) != 1:
        raise VolumeError(
            "give exactly one of threshold, preset and contours"
            + (f" (got {', '.join(given)})" if given else "")
        )
    if method not in METHODS:
        raise VolumeError(f"method={method!r} is not one of {METHODS}")
    info: dict[str, Any] = {}
    fixed = None
    if contours is not None:
        if seed is not None or fill_cavities:
            raise VolumeError("seed and fill_cavities apply to thresholds, not to character points")
        spec = contours if isinstance(contours, dict) else load_character_points(contours)
        stack = character_point_contours(spec, volume)
        vertices, faces = tile_contour_stack(stack, progress=progress)
        info.update(method="character_points", slices=len(stack.slices), loops=stack.n_loops)
    else:
        if method == "marching_cubes":
            check_sampling(volume, max_anisotropy=max_anisotropy)
        seg = segment(
            volume,
            threshold=threshold,
            preset=preset,
            seed=seed,
            largest=largest,
            fill_cavities=fill_cavities,
            progress=progress,
        )
        info.update(
            level=seg.level,
            components_found=seg.n_components,
            kept=seg.kept,
            voxels=seg.voxel_count,
            filled_voxels=seg.filled_voxels,
        )
        if method == "marching_cubes":
            vertices, faces = marching_cubes_surface(volume, seg, step=step, progress=progress)
            info["method"] = "marching_cubes"
            # Vertices beyond the outermost samples lie on the caps that close a structure cut
            # by the border: they stay put, so smoothing cannot bulge the caps out of the field.
            ijk = volume.world_to_index(vertices)
            fixed = ((ijk < 0) | (ijk > np.array(volume.shape) - 1)).any(axis=1)
            info["cap_vertices"] = int(fixed.sum())
        else:
            stack = segmentation_contours(volume, seg, axis=parse_axis(axis), progress=progress)
            vertices, faces = tile_contour_stack(stack, progress=progress)
            info.update(method="contours", slices=len(stack.slices), loops=stack.n_loops)
    if smoothing is None:
        smoothing = 10 if info["method"] == "marching_cubes" else 0
    if smoothing:
        report(progress, "smooth", 0.0)
        vertices = taubin_smooth(vertices, faces, iterations=smoothing, fixed=fixed)
        report(progress, "smooth", 1.0)
    info["mesh"] = check_closed(vertices, faces)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    info["bounds_mm"] = [lo.tolist(), hi.tolist()]
    return DenseSurface(vertices, faces, info)


def lat_metadata(volume: Volume, surface: DenseSurface) -> dict[str, str | int | float]:
    """Technical facts for the ``.lat`` metadata map (never patient data)."""
    out: dict[str, str | int | float] = {
        "source": "volume",
        "source_format": str(volume.metadata.get("format", "unknown")),
        "modality": volume.modality,
        "method": str(surface.info.get("method", "")),
    }
    if volume.metadata.get("space"):
        out["space"] = str(volume.metadata["space"])
    if "level" in surface.info:
        out["iso_level"] = float(surface.info["level"])
    return out


def reconstruct(
    volume: Volume,
    *,
    tolerance: float | None = None,
    max_faces: int | None = None,
    progress: Progress | None = None,
    **surface_options: Any,
):
    """Volume -> LatticeMesh: the dense surface converted by ``lattice_core.convert``.

    Arguments as :func:`reconstruct_with_report`; returns its ``.mesh``.
    """
    return reconstruct_with_report(
        volume, tolerance=tolerance, max_faces=max_faces, progress=progress, **surface_options
    ).mesh


def reconstruct_with_report(
    volume: Volume,
    *,
    tolerance: float | None = None,
    max_faces: int | None = None,
    progress: Progress | None = None,
    **surface_options: Any,
):
    """Volume -> Lattice mesh with the conversion's figures.

    Returns the ``ConversionResult`` of :func:`lattice_core.convert.convert_with_report`
    (``.mesh`` the LatticeMesh, ``.data`` its ``.lat`` bytes, ``.report`` the figures); the
    ``.lat`` metadata map records the volume's format, modality, space and iso level.

    Args:
        tolerance, max_faces: passed to the conversion (relative RMS target, face cap).
        progress: ``progress(stage, fraction)`` for both steps.
        surface_options: keyword arguments of :func:`reconstruct_surface_with_info`.

    Raises:
        VolumeError as :func:`reconstruct_surface_with_info`.
    """
    surface = reconstruct_surface_with_info(volume, progress=progress, **surface_options)
    return convert_surface(
        surface, volume, tolerance=tolerance, max_faces=max_faces, progress=progress
    )


def convert_surface(
    surface: DenseSurface,
    volume: Volume,
    *,
    tolerance: float | None = None,
    max_faces: int | None = None,
    progress: Progress | None = None,
):
    """Convert a dense surface made from ``volume`` (see :func:`reconstruct_with_report`)."""
    from lattice_core.convert import convert_with_report

    return convert_with_report(
        surface.vertices,
        surface.faces,
        tolerance,
        max_faces,
        progress=progress,
        metadata=lat_metadata(volume, surface),
        units="mm",  # volume positions are millimetres (lattice_core/volume/data.py)
    )
