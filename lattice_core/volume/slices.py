"""Slice images with their placement in model (world) coordinates, for a CT-with-model view.

A slice is a plane of samples at one index along an axis. Its image has columns along the first
in-plane index axis and rows along the second (axes in increasing order); coronal and sagittal
images are flipped vertically when needed so that world +z (superior in LPS and RAS) is up.
:attr:`SliceImage.pixel_to_world` maps ``(column, row, 0, 1)`` at pixel centres to world mm, so
a viewer can place the PNG exactly where the model's surface cuts through it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lattice_core.atomic import atomic_write
from lattice_core.volume.contours import parse_axis
from lattice_core.volume.data import Volume, VolumeError

_AXIS_NAMES = ("x", "y", "z")


@dataclass(frozen=True, eq=False)
class SliceImage:
    """One slice rendered with a window.

    Attributes:
        pixels: (H, W) uint8 grey values after the window.
        values: (H, W) the raw samples in the same layout.
        axis: 0, 1, 2 (index axis normal to the slice); index: the slice index.
        position_mm: signed distance (mm) of the plane from the world origin along the unit
            direction of the axis.
        window: (center, width) in volume units.
        pixel_to_world: (4, 4) maps (column, row, 0, 1) at pixel centres to world mm; its third
            column is the unit plane normal.
        corners: (4, 3) world mm of the image's outer corners: top-left, top-right,
            bottom-right, bottom-left (half a pixel beyond the corner pixel centres).
    """

    pixels: np.ndarray
    values: np.ndarray
    axis: int
    index: int
    position_mm: float
    window: tuple[float, float]
    pixel_to_world: np.ndarray
    corners: np.ndarray

    def sidecar(self, image_name: str, volume: Volume) -> dict:
        """JSON-ready placement record for the PNG (technical fields only, no patient data)."""
        height, width = self.pixels.shape
        names = ("top_left", "top_right", "bottom_right", "bottom_left")
        return {
            "image": image_name,
            "axis": _AXIS_NAMES[self.axis],
            "index": self.index,
            "position_mm": self.position_mm,
            "width": width,
            "height": height,
            "pixel_spacing_mm": [
                float(np.linalg.norm(self.pixel_to_world[:3, 0])),
                float(np.linalg.norm(self.pixel_to_world[:3, 1])),
            ],
            "window": {"center": self.window[0], "width": self.window[1]},
            "pixel_to_world": self.pixel_to_world.tolist(),
            "corners_mm": {n: c.tolist() for n, c in zip(names, self.corners, strict=True)},
            "space": volume.metadata.get("space"),
            "modality": volume.modality,
        }


def default_window(volume: Volume) -> tuple[float, float]:
    """The file's window when it has one (DICOM), else the 0.5-99.5 % intensity range."""
    window = volume.metadata.get("window")
    if window:
        return float(window[0]), float(window[1])
    lo, hi = np.percentile(volume.data, [0.5, 99.5])
    width = float(hi - lo) if hi > lo else 1.0
    return float(lo + hi) / 2, width


def extract_slice(
    volume: Volume,
    *,
    axis: str | int = "z",
    index: int | None = None,
    position_mm: float | None = None,
    window: tuple[float, float] | None = None,
) -> SliceImage:
    """The slice at ``index`` (or nearest to ``position_mm``) along ``axis``, windowed.

    Args:
        axis: ``"x"|"y"|"z"`` (or ``i|j|k``): the index axis normal to the slice.
        index: slice index, 0 <= index < shape[axis]. Exactly one of index / position_mm.
        position_mm: plane position as the signed distance from the world origin along the
            axis' unit direction (for an axis-aligned volume, the world x/y/z coordinate); the
            nearest slice is taken; more than half a slice outside the volume raises.
        window: (center, width) in volume units, width > 0; default :func:`default_window`.
    """
    axis = parse_axis(axis)
    n = volume.shape[axis]
    step = volume.affine[:3, axis]
    unit = step / np.linalg.norm(step)
    if (index is None) == (position_mm is None):
        raise VolumeError("give exactly one of index and position_mm")
    if position_mm is not None:
        along = float(step @ unit)
        continuous = (float(position_mm) - float(volume.affine[:3, 3] @ unit)) / along
        if not -0.5 <= continuous <= n - 0.5:
            first = float(volume.affine[:3, 3] @ unit)
            raise VolumeError(
                f"position {position_mm} mm is outside the volume along {_AXIS_NAMES[axis]} "
                f"(slices from {first:.3f} to {first + (n - 1) * along:.3f} mm)"
            )
        index = int(np.clip(np.rint(continuous), 0, n - 1))
    assert index is not None  # given, or computed from position_mm above
    if int(index) != index or not 0 <= index < n:
        raise VolumeError(f"index={index} is outside 0..{n - 1} along {_AXIS_NAMES[axis]}")
    index = int(index)
    center, width = default_window(volume) if window is None else window
    if not (np.isfinite(center) and np.isfinite(width) and width > 0):
        raise VolumeError(f"window=({center}, {width}) needs a finite center and a width > 0")

    placement, flip = _placement(volume.affine, volume.shape, axis, index)
    # A view (np.take would copy the whole volume first); rows along v, columns along u.
    values = np.asarray(volume.data)[(slice(None),) * axis + (index,)].T
    if flip:
        values = values[::-1]
    corners = image_corners(placement, values.shape[1], values.shape[0])
    pixels = window_pixels(values, center, width)
    position = float(placement[:3, 3] @ unit)
    return SliceImage(
        pixels, values, axis, index, position, (float(center), float(width)), placement, corners
    )


def _placement(
    affine: np.ndarray, shape: tuple[int, int, int], axis: int, index: int
) -> tuple[np.ndarray, bool]:
    """(pixel_to_world, flipped) of slice ``index`` along index ``axis``; see
    :func:`slice_placement`."""
    u, v = [a for a in range(3) if a != axis]
    origin_ijk = np.zeros(3)
    origin_ijk[axis] = index
    row_step = np.zeros(3)
    row_step[v] = 1.0
    flip = axis != 2 and float(affine[2, v]) > 0
    if flip:
        origin_ijk[v] = shape[v] - 1
        row_step[v] = -1.0
    col_step = np.zeros(3)
    col_step[u] = 1.0
    step = affine[:3, axis]
    placement = np.eye(4)
    placement[:3, 0] = affine[:3, :3] @ col_step
    placement[:3, 1] = affine[:3, :3] @ row_step
    placement[:3, 2] = step / np.linalg.norm(step)
    placement[:3, 3] = affine[:3, :3] @ origin_ijk + affine[:3, 3]
    return placement, flip


def slice_placement(
    affine: np.ndarray, shape: tuple[int, int, int], axis: int, index: int
) -> np.ndarray:
    """(4, 4) map from ``(column, row, 0, 1)`` at pixel centres of a slice image to world mm.

    The image of slice ``index`` along index axis ``axis`` (0, 1, 2) has its columns along the
    first other index axis ``u`` and its rows along the second, ``v``; the rows run backwards
    (the image is flipped vertically) when ``axis`` is not 2 and index axis ``v`` points to
    world +z, so that superior is up in coronal and sagittal images. The third column is the
    unit plane normal (along +axis). Clients placing a slice image in 3D follow the same rule
    (docs/protocol.md, section 14).

    Args:
        affine: (4, 4) index -> world matrix of the volume.
        shape: (I, J, K) samples of the volume.
        axis: index axis normal to the slice; index: slice index along it.
    """
    return _placement(np.asarray(affine, dtype=np.float64), shape, axis, index)[0]


def image_corners(placement: np.ndarray, width: int, height: int) -> np.ndarray:
    """(4, 3) world mm of the outer corners of a ``width`` x ``height`` slice image placed by
    ``placement`` (:func:`slice_placement`): top-left, top-right, bottom-right, bottom-left,
    half a pixel beyond the corner pixels' centres."""
    w, h = width - 0.5, height - 0.5
    pixels = np.array([[-0.5, -0.5], [w, -0.5], [w, h], [-0.5, h]])
    return pixels @ placement[:3, :2].T + placement[:3, 3]


def window_pixels(values: np.ndarray, level: float, width: float) -> np.ndarray:
    """Samples mapped to 8-bit grey by a window: ``level - width / 2`` and below is 0,
    ``level + width / 2`` and above 255, linear (rounded) in between."""
    scaled = (values.astype(np.float64) - (level - width / 2)) / width
    return np.clip(np.rint(scaled * 255), 0, 255).astype(np.uint8)


def anatomical_axes(affine: np.ndarray) -> tuple[int, int, int]:
    """The index axes (0, 1, 2) closest to world z, y and x: the axes the axial, coronal and
    sagittal slices of the volume are normal to (in LPS and RAS, z is superior, y anterior or
    posterior, x left or right).

    Each world axis takes the index axis whose unit direction is most along it, the largest
    cosines first, so an oblique volume still gets three distinct axes.
    """
    directions = np.asarray(affine, dtype=np.float64)[:3, :3]
    cosines = np.abs(directions / np.linalg.norm(directions, axis=0))  # [world, index]
    chosen: dict[int, int] = {}
    for flat in np.argsort(-cosines, axis=None, kind="stable"):
        world, index = divmod(int(flat), 3)
        if world not in chosen and index not in chosen.values():
            chosen[world] = index
    return chosen[2], chosen[1], chosen[0]


def write_slice_png(image: SliceImage, path: str | Path, volume: Volume) -> tuple[Path, Path]:
    """Write ``image`` as an 8-bit grey PNG and its placement as ``<name>.json`` beside it.

    Returns (png path, json path).
    """
    from PIL import Image

    path = Path(path)
    if path.suffix.lower() != ".png":
        raise VolumeError(f"{path}: slice images are written as .png")
    picture = Image.fromarray(np.ascontiguousarray(image.pixels))
    atomic_write(path, lambda fh: picture.save(fh, format="PNG"))
    sidecar = path.with_suffix(".json")
    atomic_write(sidecar, (json.dumps(image.sidecar(path.name, volume), indent=2) + "\n").encode())
    return path, sidecar
