"""Read a volume file of any supported format into a :class:`Volume` in world millimetres.

Every reader keeps the file's own world frame: DICOM patient coordinates (LPS), the NIfTI affine
(RAS by the NIfTI convention), the NRRD space, the MetaImage offset/direction. Slices and models
made from the same volume therefore line up. ``metadata["space"]`` names the frame when known.
"""

from __future__ import annotations

import re
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lattice_core.volume.data import Progress, Volume, VolumeError, spacing_affine
from lattice_core.volume.dicom import read_dicom
from lattice_core.volume.nrrd import read_nrrd

#: Suffixes read by :func:`read_volume` (besides folders and zip archives of DICOM files).
SUFFIXES = (".dcm", ".nii", ".nii.gz", ".hdr", ".img", ".nrrd", ".nhdr", ".mhd", ".mha", ".raw",
            ".npy")  # fmt: skip

# NIfTI xyzt_units spatial codes -> millimetres per unit (0 = unknown, read as mm).
_NIFTI_UNITS_MM = {"unknown": 1.0, "meter": 1000.0, "mm": 1.0, "micron": 1e-3}

_META_TYPES = {
    "MET_CHAR": np.int8, "MET_UCHAR": np.uint8, "MET_SHORT": np.int16, "MET_USHORT": np.uint16,
    "MET_INT": np.int32, "MET_UINT": np.uint32, "MET_LONG": np.int32, "MET_ULONG": np.uint32,
    "MET_LONG_LONG": np.int64, "MET_ULONG_LONG": np.uint64, "MET_FLOAT": np.float32,
    "MET_DOUBLE": np.float64,
}  # fmt: skip


def read_volume(
    path: str | Path,
    *,
    spacing: tuple[float, float, float] | None = None,
    modality: str | None = None,
    series: int | None = None,
    fill_missing: bool = False,
    shape: tuple[int, int, int] | None = None,
    dtype: str | None = None,
    progress: Progress | None = None,
) -> Volume:
    """Read ``path`` as a Volume, choosing the reader from what the path is.

    Returns a Volume in the file's world frame (mm); see the module docstring.

    Args:
        path: a DICOM folder, ``.zip`` of DICOM files or ``.dcm`` file; ``.nii``/``.nii.gz``
            (and Analyze ``.hdr``/``.img``); ``.nrrd``/``.nhdr``; ``.mhd``/``.mha``; ``.raw``
            (its ``.mhd`` sibling is used when present, else ``shape``, ``dtype`` and ``spacing``
            are required); ``.npy`` (needs ``spacing``). Untrusted files are fine: failures raise
            VolumeError.
        spacing: (3,) mm per sample along i, j, k for formats without geometry (``.npy``, bare
            ``.raw``); rejected for formats that carry their own.
        modality: ``"CT"`` or ``"MR"`` to override or supply the modality (DICOM provides it;
            the other formats read as ``"unknown"``).
        series: DICOM SeriesNumber to pick from a source holding several series.
        fill_missing: DICOM only: interpolate missing slices instead of raising.
        shape, dtype: bare ``.raw`` only: (I, J, K) with I fastest in the file, numpy dtype name.
        progress: optional ``progress(stage, fraction)`` callback.

    Raises:
        VolumeError naming the file and the problem (unknown suffix, missing geometry, bad header).
    """
    path = Path(path)
    name = path.name.lower()
    has_geometry = not (name.endswith(".npy") or name.endswith(".raw"))
    if spacing is not None and has_geometry:
        raise VolumeError(
            f"{path}: spacing is only for .npy and bare .raw files (this has its own)"
        )
    if modality is not None and modality not in ("CT", "MR"):
        raise VolumeError(f"modality={modality!r} must be 'CT' or 'MR'")
    if path.is_dir() or name.endswith(".dcm") or (path.is_file() and zipfile.is_zipfile(path)):
        volume = read_dicom(path, series=series, fill_missing=fill_missing, progress=progress)
    elif not path.exists():
        raise VolumeError(f"{path}: no such file or folder")
    elif name.endswith((".nii", ".nii.gz", ".hdr", ".img")):
        volume = read_nifti(path)
    elif name.endswith((".nrrd", ".nhdr")):
        volume = read_nrrd(path)
    elif name.endswith((".mhd", ".mha")):
        volume = read_metaimage(path)
    elif name.endswith(".raw"):
        sibling = path.with_suffix(".mhd")
        if sibling.exists() and shape is None:
            volume = read_metaimage(sibling)
        else:
            volume = read_raw(path, shape=shape, dtype=dtype, spacing=spacing)
    elif name.endswith(".npy"):
        volume = read_npy(path, spacing=spacing)
    elif _is_dicom_file(path):
        volume = read_dicom(path, series=series, fill_missing=fill_missing, progress=progress)
    else:
        raise VolumeError(f"{path}: unknown volume format; expected a DICOM folder/zip or one of "
                          f"{', '.join(SUFFIXES)}")  # fmt: skip
    if modality is not None and modality != volume.modality:
        volume = Volume(volume.data, volume.affine, modality, volume.metadata)
    return volume


def _is_dicom_file(path: Path) -> bool:
    with path.open("rb") as handle:
        head = handle.read(132)
    return head[128:132] == b"DICM"


def read_nifti(path: str | Path) -> Volume:
    """Read a NIfTI-1/2 (or Analyze) image with nibabel; affine in mm, space RAS.

    The affine is nibabel's best affine (sform, else qform, else the voxel sizes), scaled to mm
    when ``xyzt_units`` says metres or microns. Data keep the stored type unless the header sets
    ``scl_slope``/``scl_inter``, which nibabel applies (float result). A 4D image with one volume
    is squeezed; more volumes raise VolumeError. The free-text ``descrip``/``aux_file`` fields are
    not read.
    """
    import nibabel as nib

    path = Path(path)
    try:
        # A NIfTI or Analyze image (nibabel types load() as its file-based base class).
        image: Any = nib.load(str(path))
        data = np.asanyarray(image.dataobj)
    except Exception as exc:  # nibabel raises ImageFileError, ValueError, OSError, zlib errors
        raise VolumeError(f"{path}: cannot read NIfTI/Analyze image: {exc}") from exc
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise VolumeError(f"{path}: image has shape {data.shape}; a single 3D volume is needed")
    affine = np.array(image.affine, dtype=np.float64)
    header = image.header
    metadata: dict = {"format": "NIfTI" if "nifti" in type(image).__name__.lower() else "Analyze"}
    if hasattr(header, "get_xyzt_units"):
        unit = header.get_xyzt_units()[0]
        if unit not in _NIFTI_UNITS_MM:
            raise VolumeError(f"{path}: spatial unit {unit!r} is not supported")
        affine[:3, :] *= _NIFTI_UNITS_MM[unit]
        sform, qform = int(header["sform_code"]), int(header["qform_code"])
        metadata.update(space="RAS" if (sform or qform) else None, sform_code=sform,
                        qform_code=qform)  # fmt: skip
    return Volume(data, affine, "unknown", metadata)


def _meta_header(path: Path) -> tuple[dict[str, str], int]:
    """MetaImage header fields and the byte offset where the header ends."""
    raw = path.read_bytes()
    fields: dict[str, str] = {}
    offset = 0
    while offset < len(raw):
        end = raw.find(b"\n", offset)
        end = len(raw) if end < 0 else end
        line = raw[offset:end].decode("latin-1").strip()
        offset = end + 1
        key, sep, value = line.partition("=")
        if not sep:
            raise VolumeError(f"{path}: malformed MetaImage header line {line[:80]!r}")
        fields[key.strip()] = value.strip()
        if key.strip() == "ElementDataFile":
            break
    return fields, offset


def read_metaimage(path: str | Path) -> Volume:
    """Read a MetaImage ``.mhd``/``.mha`` with VTK; geometry from its header.

    The header's TransformMatrix is read as ITK writes it: row ``r`` holds the world direction of
    index axis ``r`` (VTK's reader exposes it transposed). Offset is the world position of sample
    0; ElementSpacing scales each axis.
    """
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    path = Path(path)
    try:
        fields, _ = _meta_header(path)
    except OSError as exc:
        raise VolumeError(f"{path}: cannot read: {exc}") from exc
    ndims = int(fields.get("NDims", "0") or 0)
    if ndims != 3:
        raise VolumeError(f"{path}: NDims={ndims}; 3D volumes only")
    if int(fields.get("ElementNumberOfChannels", "1")) != 1:
        raise VolumeError(f"{path}: multi-channel images are not scalar volumes")
    if fields.get("ElementType") not in _META_TYPES:
        raise VolumeError(f"{path}: ElementType={fields.get('ElementType')} is not supported")
    dims = _meta_numbers(path, fields, "DimSize", 3, int)
    spacing = _meta_numbers(path, fields, "ElementSpacing", 3, float, default=[1.0] * 3)
    offset = _meta_numbers(path, fields, "Offset", 3, float,
                           default=_meta_numbers(path, fields, "Position", 3, float,
                                                 default=[0.0] * 3))  # fmt: skip
    matrix = _meta_numbers(path, fields, "TransformMatrix", 9, float,
                           default=_meta_numbers(path, fields, "Rotation", 9, float,
                                                 default=[1, 0, 0, 0, 1, 0, 0, 0, 1]))  # fmt: skip
    reader = vtk.vtkMetaImageReader()
    reader.SetFileName(str(path))
    reader.Update()
    image = reader.GetOutput()
    scalars = image.GetPointData().GetScalars() if image is not None else None
    if scalars is None or tuple(image.GetDimensions()) != tuple(dims):
        raise VolumeError(f"{path}: VTK could not read the image data (missing or short data file)")
    flat = vtk_to_numpy(scalars)
    data = flat.reshape(dims[::-1]).transpose(2, 1, 0).copy()
    affine = np.eye(4)
    directions = np.array(matrix, dtype=np.float64).reshape(3, 3)
    affine[:3, :3] = directions.T * np.array(spacing)
    affine[:3, 3] = offset
    orientation = fields.get("AnatomicalOrientation")
    space = orientation if orientation and re.fullmatch(r"[RLAPSI]{3}", orientation) else None
    return Volume(data, affine, "unknown", {"format": "MetaImage", "space": space})


def _meta_numbers(path: Path, fields, key: str, size: int, kind, default=None) -> list:
    if key not in fields:
        if default is None:
            raise VolumeError(f"{path}: MetaImage field {key} is missing")
        return list(default)
    try:
        values = [kind(float(v)) if kind is int else kind(v) for v in fields[key].split()]
    except ValueError as exc:
        raise VolumeError(f"{path}: {key} = {fields[key]!r} is not numeric") from exc
    if len(values) != size or not np.isfinite(values).all():
        raise VolumeError(f"{path}: {key} needs {size} finite values, got {fields[key]!r}")
    return values


def read_npy(path: str | Path, *, spacing: tuple[float, float, float] | None) -> Volume:
    """Read a 3D ``.npy`` array (axes i, j, k) with the given ``spacing`` (mm), origin 0."""
    path = Path(path)
    if spacing is None:
        raise VolumeError(f"{path}: .npy holds no geometry; give spacing=(si, sj, sk) in mm")
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise VolumeError(f"{path}: cannot read .npy: {exc}") from exc
    return Volume(data, spacing_affine(spacing), "unknown", {"format": "npy"})


def read_raw(
    path: str | Path,
    *,
    shape: Sequence[int] | None,
    dtype: str | None,
    spacing: tuple[float, float, float] | None,
) -> Volume:
    """Read headerless samples (I fastest, then J, then K) of ``dtype`` with ``spacing`` (mm)."""
    path = Path(path)
    if shape is None or dtype is None or spacing is None:
        raise VolumeError(
            f"{path}: a bare .raw file needs shape=(I, J, K), dtype and spacing (or a .mhd header)"
        )
    try:
        kind = np.dtype(dtype)
    except TypeError as exc:
        raise VolumeError(f"dtype={dtype!r} is not a numpy dtype") from exc
    shape = tuple(int(n) for n in shape)
    if len(shape) != 3 or min(shape) < 1:
        raise VolumeError(f"shape={shape} must be three positive sizes")
    count = int(np.prod(shape))
    data = np.fromfile(path, dtype=kind, count=count)
    if data.size != count:
        raise VolumeError(f"{path}: holds {data.size} samples of {kind}, shape needs {count}")
    volume = data.reshape(shape[::-1]).transpose(2, 1, 0)
    return Volume(volume, spacing_affine(spacing), "unknown", {"format": "raw"})
