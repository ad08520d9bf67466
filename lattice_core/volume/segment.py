"""Segmentation: threshold, component selection, cavity filling, and the padded iso-field.

The segmented structure is everything at or above an iso level (``data >= level``). Components
are 26-connected. Marching cubes does not run on the binary mask (that would give a staircase):
:func:`isosurface_field` keeps the real intensities on and next to the selected component and
pushes everything else below the level, so the surface keeps sub-voxel accuracy while other
structures and cavities drop out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from lattice_core.volume.data import Progress, Volume, VolumeError, report

#: CT presets in Hounsfield units: the iso level between the structure and what surrounds it.
CT_PRESETS = {"bone": 400.0, "skin": -400.0}
#: MR presets as fractions of the 99th intensity percentile (MR has no absolute scale; air is
#: dark). "bone" picks bright tissue: in MR cortical bone is dark, so check it against the image.
MR_PRESETS = {"bone": 0.5, "skin": 0.2}
PRESETS = tuple(CT_PRESETS)
_FULL = np.ones((3, 3, 3), dtype=bool)


@dataclass(frozen=True, eq=False)
class Segmentation:
    """A segmented structure of a volume.

    Attributes:
        mask: (I, J, K) bool, read-only: the selected component(s), cavities filled on request.
        level: iso level in volume units; the structure is where ``data >= level``.
        n_components: 26-connected components above the level before selection.
        kept: how the component was chosen: ``"seed"``, ``"largest"`` or ``"all"``.
        filled_voxels: cavity voxels added by ``fill_cavities``.
    """

    mask: np.ndarray
    level: float
    n_components: int
    kept: str
    filled_voxels: int

    @property
    def voxel_count(self) -> int:
        return int(self.mask.sum())


def preset_level(volume: Volume, preset: str) -> float:
    """Iso level for ``preset`` (``"bone"`` or ``"skin"``) on this volume's modality.

    Raises VolumeError for an unknown preset or a volume of unknown modality (give a threshold
    or the modality instead).
    """
    if preset not in PRESETS:
        raise VolumeError(f"preset={preset!r} is not one of {PRESETS}")
    if volume.modality == "CT":
        return CT_PRESETS[preset]
    if volume.modality == "MR":
        p99 = float(np.percentile(volume.data, 99))
        if p99 <= 0:
            raise VolumeError("MR volume has no positive intensities to scale the preset by")
        return MR_PRESETS[preset] * p99
    raise VolumeError(
        f"preset {preset!r} needs the modality (CT: HU levels, MR: percentiles) but the volume's "
        "modality is unknown; give a threshold, or the modality (modality='CT' / --modality CT)"
    )


def segment(
    volume: Volume,
    *,
    threshold: float | None = None,
    preset: str | None = None,
    seed: tuple[float, float, float] | None = None,
    largest: bool = True,
    fill_cavities: bool = False,
    progress: Progress | None = None,
) -> Segmentation:
    """Segment the structure at or above a level and pick its component.

    Returns a :class:`Segmentation`.

    Args:
        volume: the volume.
        threshold: iso level in volume units (HU for CT). Exactly one of ``threshold`` and
            ``preset`` is required.
        preset: ``"bone"`` or ``"skin"``; see :data:`CT_PRESETS` and :data:`MR_PRESETS`.
        seed: world point (mm) inside the wanted structure: keeps the component holding it
            (or the nearest component voxel within 2 voxels of it). Overrides ``largest``.
        largest: keep only the largest component (default); False keeps all components.
        fill_cavities: fill regions of the component enclosed on all sides (air in a sinus, the
            marrow of a bone), so only outer surfaces remain.
        progress: optional ``progress(stage, fraction)``.

    Raises:
        VolumeError when both or neither of threshold/preset are given, the threshold is not
        finite, nothing reaches the level, or the seed lies outside the volume or structure.
    """
    if (threshold is None) == (preset is None):
        raise VolumeError("give exactly one of threshold and preset")
    if threshold is not None:
        level = float(threshold)
    else:
        assert preset is not None  # exactly one of the two is given (checked above)
        level = preset_level(volume, preset)
    if not np.isfinite(level):
        raise VolumeError(f"threshold={threshold} is not finite")
    report(progress, "segment", 0.0)
    above = np.asarray(volume.data) >= level
    if not above.any():
        raise VolumeError(
            f"no voxel reaches the level {level:g} (data range {float(volume.data.min()):g} to "
            f"{float(volume.data.max()):g})"
        )
    labels, count = ndimage.label(above, structure=_FULL)
    report(progress, "segment", 0.4)
    if seed is not None:
        label = _seed_label(volume, labels, seed, level)
        mask, kept = labels == label, "seed"
    elif largest and count > 1:
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        mask, kept = labels == int(np.argmax(sizes)), "largest"
    else:
        mask, kept = above, "all"
    del labels
    voxels = int(mask.sum())
    filled = 0
    if fill_cavities:
        report(progress, "fill cavities", 0.6)
        mask = _fill_cavities(mask)
        filled = int(mask.sum()) - voxels
    mask.flags.writeable = False
    report(progress, "segment", 1.0)
    return Segmentation(mask, level, int(count), kept, filled)


def _fill_cavities(mask: np.ndarray) -> np.ndarray:
    """``mask`` plus every background region that does not reach the volume border.

    Background is 6-connected (the complement of 26-connected foreground). The padding makes the
    border one background region, so a structure cut open by the border keeps its opening.
    Labelling the background once is much faster than iterative hole filling on CT-sized grids.
    """
    background = ~np.pad(mask, 1)
    labels, _ = ndimage.label(background)
    outside = labels[0, 0, 0]
    return (labels[1:-1, 1:-1, 1:-1] != outside) | mask


def _seed_label(volume: Volume, labels: np.ndarray, seed, level: float) -> int:
    try:
        point = np.array(seed, dtype=np.float64).reshape(3)
    except ValueError as exc:
        raise VolumeError(f"seed={seed!r} must be three numbers (world mm)") from exc
    if not np.isfinite(point).all():
        raise VolumeError(f"seed={point.tolist()} is not finite")
    ijk = volume.world_to_index(point[None])[0]
    index = np.rint(ijk).astype(np.int64)
    if (index < 0).any() or (index >= np.array(labels.shape)).any():
        raise VolumeError(
            f"seed {point.tolist()} mm is outside the volume (index {np.round(ijk, 1).tolist()} "
            f"for shape {list(labels.shape)})"
        )
    lo = np.maximum(index - 2, 0)
    hi = np.minimum(index + 3, labels.shape)
    window = labels[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
    hits = np.argwhere(window > 0)
    if not len(hits):
        value = float(volume.data[tuple(index)])
        raise VolumeError(
            f"seed {point.tolist()} mm (voxel {index.tolist()}, value {value:g}) is not in the "
            f"structure: no voxel within 2 voxels reaches the level {level:g}"
        )
    nearest = hits[np.argmin(((hits + lo - ijk) ** 2).sum(axis=1))]
    return int(window[tuple(nearest)])


def marching_level(level: float) -> float:
    """The iso value given to marching cubes/squares for a segmentation ``level``.

    Just below the level, so samples equal to it (integer data, integer threshold) count as
    inside, as in the mask, and no vertex lands exactly on a sample: coincident vertices would
    make zero-area triangles, and dropping those opens holes.
    """
    return float(level) - max(1.0, abs(float(level))) * 2.0**-16


def isosurface_field(volume: Volume, segmentation: Segmentation) -> tuple[np.ndarray, np.ndarray]:
    """Float32 field whose ``level`` iso-surface is the segmentation's closed surface.

    Returns ``(field, affine)``: the field is cropped to the segmentation's bounding box plus one
    voxel of padding on every side (so border-touching structures close), and ``affine`` maps the
    field's indices to world mm.

    Inside the mask dilated by one voxel the real data are kept, so the surface sits where the
    intensities cross the level; everywhere else the field is below the level. Cavity voxels that
    ``fill_cavities`` added are raised above it. The padding mirrors the border values about
    :func:`marching_level`, which puts the cap of a cut-open structure exactly on the edge of the
    scanned field (half a voxel beyond the last sample).
    """
    mask = segmentation.mask
    level = segmentation.level
    where = (
        np.argwhere(mask.any(axis=(1, 2))),
        np.argwhere(mask.any(axis=(0, 2))),
        np.argwhere(mask.any(axis=(0, 1))),
    )
    lo = np.array([max(0, int(w.min()) - 1) for w in where])
    hi = np.array([min(n, int(w.max()) + 2) for w, n in zip(where, mask.shape, strict=True)])
    box = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    data = np.asarray(volume.data[box], dtype=np.float32)
    sub = mask[box]
    below = np.float32(min(float(data.min()), level) - 1.0)
    near = ndimage.binary_dilation(sub, structure=_FULL)
    field = np.where(near, data, below)
    # Cavity voxels (in the mask but below the level) must count as inside.
    raised = np.float32(max(float(data.max()), level) + 1.0)
    field = np.where(sub & (field < level), raised, field).astype(np.float32)
    padded = np.pad(field, 1, mode="edge")
    inner = tuple(slice(1, -1) for _ in range(3))
    border = np.ones(padded.shape, dtype=bool)
    border[inner] = False
    edge = padded[border]
    iso = np.float32(marching_level(level))
    padded[border] = np.where(edge > iso, 2 * iso - edge, below)
    affine = volume.affine.copy()
    affine[:3, 3] = volume.index_to_world((lo - 1)[None])[0]
    return padded, affine
