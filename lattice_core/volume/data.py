"""The :class:`Volume` value: a 3D scalar grid placed in world millimetres.

Index convention: ``data[i, j, k]`` is the sample at continuous index ``(i, j, k)``; its world
position is ``affine @ (i, j, k, 1)``. For DICOM, ``i`` runs along a row (columns of the image),
``j`` down the rows and ``k`` across slices, so slice ``k`` is ``data[:, :, k]``. Samples are points
(voxel centres); the voxel extent reaches half a step beyond the first and last sample.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

#: ``progress(stage, fraction)``: ``stage`` names the step, ``fraction`` in [0, 1] is its progress.
Progress = Callable[[str, float], None]

MODALITIES = ("CT", "MR", "unknown")

# Metadata keys that would carry patient- or institution-identifying information. Readers only copy
# technical fields (an allow list); this deny list guards metadata that callers assemble themselves.
_IDENTIFYING_WORDS = (
    "patient",
    "physician",
    "operator",
    "institution",
    "accession",
    "birth",
    "referring",
    "uid",
    "address",
    "studyid",
    "study_id",
    "performing",
)


class VolumeError(ValueError):
    """A volume file, volume parameter or reconstruction request is unusable; the text says why."""


@dataclass(frozen=True, eq=False, repr=False)
class Volume:
    """A scalar volume with its index-to-world placement.

    Attributes:
        data: (I, J, K) real array, read-only. CT volumes read from DICOM hold Hounsfield units.
        affine: (4, 4) float64 index -> world (mm) matrix, read-only; last row ``[0, 0, 0, 1]``,
            upper 3x3 invertible (it may be oblique, sheared or mirrored).
        modality: ``"CT"``, ``"MR"`` or ``"unknown"``; selects the segmentation presets.
        metadata: technical, JSON-serialisable facts (format, space name, spacing, ...). Never holds
            patient-identifying fields: keys naming patients, physicians, institutions, UIDs and the
            like are rejected.

    Raises:
        VolumeError for a non-3D or non-numeric array, a non-finite or singular affine, an unknown
        modality, or identifying / non-JSON metadata.
    """

    data: np.ndarray
    affine: np.ndarray
    modality: str = "unknown"
    metadata: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        data = np.asarray(self.data)
        if data.ndim != 3:
            raise VolumeError(f"volume data must be 3D, got shape {data.shape}")
        if min(data.shape) < 1:
            raise VolumeError(f"volume data is empty: shape {data.shape}")
        if not (np.issubdtype(data.dtype, np.integer) or np.issubdtype(data.dtype, np.floating)):
            raise VolumeError(f"volume data must be integer or float, got dtype {data.dtype}")
        affine = np.array(self.affine, dtype=np.float64)
        if affine.shape != (4, 4):
            raise VolumeError(f"affine must be 4x4, got shape {affine.shape}")
        if not np.isfinite(affine).all():
            raise VolumeError("affine has non-finite entries")
        if not np.allclose(affine[3], [0, 0, 0, 1]):
            raise VolumeError(f"affine last row must be [0, 0, 0, 1], got {affine[3].tolist()}")
        det = float(np.linalg.det(affine[:3, :3]))
        if abs(det) < 1e-12 * max(1.0, float(np.abs(affine[:3, :3]).max()) ** 3):
            raise VolumeError(f"affine is singular (determinant {det:g})")
        if self.modality not in MODALITIES:
            raise VolumeError(f"modality={self.modality!r} is not one of {MODALITIES}")
        metadata = _check_metadata(self.metadata)
        if data.flags.writeable:
            data = data.view()
            data.flags.writeable = False
        affine.flags.writeable = False
        object.__setattr__(self, "data", data)
        object.__setattr__(self, "affine", affine)
        object.__setattr__(self, "metadata", MappingProxyType(metadata))

    # -- geometry ----------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.data.shape)  # type: ignore[return-value]

    @property
    def spacing(self) -> np.ndarray:
        """(3,) mm between neighbouring samples along i, j, k (column norms of the affine)."""
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    @property
    def origin(self) -> np.ndarray:
        """(3,) world position (mm) of sample (0, 0, 0)."""
        return self.affine[:3, 3].copy()

    @property
    def mirrored(self) -> bool:
        """True when the affine reverses orientation (negative determinant)."""
        return bool(np.linalg.det(self.affine[:3, :3]) < 0)

    def index_to_world(self, ijk: np.ndarray) -> np.ndarray:
        """(N, 3) world mm of (N, 3) continuous indices."""
        ijk = np.asarray(ijk, dtype=np.float64)
        return ijk @ self.affine[:3, :3].T + self.affine[:3, 3]

    def world_to_index(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 3) continuous indices of (N, 3) world points (mm)."""
        xyz = np.asarray(xyz, dtype=np.float64)
        return np.linalg.solve(self.affine[:3, :3], (xyz - self.affine[:3, 3]).T).T

    def world_bounds(self) -> np.ndarray:
        """(2, 3) min and max world corner of the sample grid (voxel centres)."""
        n = np.array(self.shape) - 1
        corners = np.array([[a, b, c] for a in (0, n[0]) for b in (0, n[1]) for c in (0, n[2])])
        world = self.index_to_world(corners)
        return np.stack([world.min(axis=0), world.max(axis=0)])

    def __repr__(self) -> str:
        spacing = ", ".join(f"{s:.4g}" for s in self.spacing)
        return (
            f"Volume(shape={self.shape}, dtype={self.data.dtype}, spacing=({spacing}) mm, "
            f"modality={self.modality}, format={self.metadata.get('format', '?')})"
        )


def _check_metadata(metadata: Mapping[str, Any]) -> dict[str, Any]:
    if not isinstance(metadata, Mapping):
        raise VolumeError(f"metadata must be a mapping, got {type(metadata).__name__}")
    out: dict[str, Any] = {}
    for key, value in metadata.items():
        if not isinstance(key, str):
            raise VolumeError(f"metadata key {key!r} is not a string")
        folded = key.lower().replace(" ", "")
        for word in _IDENTIFYING_WORDS:
            if word in folded:
                raise VolumeError(
                    f"metadata key {key!r} may identify a patient or institution ({word!r}); "
                    "volumes carry technical metadata only"
                )
        try:
            json.dumps(value, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise VolumeError(f"metadata[{key!r}] is not JSON-serialisable: {exc}") from exc
        out[key] = value
    return out


def spacing_affine(spacing: tuple[float, float, float] | np.ndarray, origin=(0.0, 0.0, 0.0)):
    """(4, 4) axis-aligned affine for positive ``spacing`` (mm) and ``origin`` (mm).

    Raises VolumeError naming the bad component when a spacing is not a positive finite number.
    """
    spacing = np.asarray(spacing, dtype=np.float64).reshape(-1)
    origin = np.asarray(origin, dtype=np.float64).reshape(-1)
    if spacing.shape != (3,):
        raise VolumeError(f"spacing must have 3 values (mm), got {spacing.tolist()}")
    for axis, s in enumerate(spacing):
        if not (math.isfinite(s) and s > 0):
            raise VolumeError(f"spacing[{axis}]={s} must be a positive number of mm")
    if origin.shape != (3,) or not np.isfinite(origin).all():
        raise VolumeError(f"origin must be 3 finite values (mm), got {origin.tolist()}")
    affine = np.eye(4)
    affine[:3, :3] = np.diag(spacing)
    affine[:3, 3] = origin
    return affine


def report(progress: Progress | None, stage: str, fraction: float) -> None:
    """Call ``progress`` when given; keeps call sites free of ``if progress`` noise."""
    if progress is not None:
        progress(stage, min(1.0, max(0.0, float(fraction))))
