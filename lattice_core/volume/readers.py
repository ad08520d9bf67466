"""Read a volume file of any supported format into a :class:`Volume` in world millimetres.

Every reader keeps the file's own world frame: DICOM patient coordinates (LPS), the NIfTI affine
(RAS by the NIfTI convention), the NRRD space, the MetaImage offset/direction. Slices and models
made from the same volume therefore line up. ``metadata["space"]`` names the frame when known.
"""

from __future__ import annotations

import math
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lattice_core.volume.bounded import (
    MAX_VOLUME_BYTES,
    check_claim,
    check_max_bytes,
    format_bytes,
    read_into,
)
from lattice_core.volume.data import Progress, Volume, VolumeError, spacing_affine
from lattice_core.volume.dicom import read_dicom
from lattice_core.volume.metaimage import read_metaimage
from lattice_core.volume.nrrd import read_nrrd

#: Suffixes read by :func:`read_volume` (besides folders and zip archives of DICOM files).
SUFFIXES = (".dcm", ".nii", ".nii.gz", ".hdr", ".img", ".nrrd", ".nhdr", ".mhd", ".mha", ".raw",
            ".npy")  # fmt: skip

# NIfTI xyzt_units spatial codes -> millimetres per unit (0 = unknown, read as mm).
_NIFTI_UNITS_MM = {"unknown": 1.0, "meter": 1000.0, "mm": 1.0, "micron": 1e-3}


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
    max_bytes: int = MAX_VOLUME_BYTES,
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
        max_bytes: largest voxel array a reader allocates (default 2 GiB,
            :data:`~lattice_core.volume.bounded.MAX_VOLUME_BYTES`). What a header claims
            (dimensions x bytes per sample, slice counts, file lists) is checked against it
            before anything is allocated or decompressed; peak memory stays within about twice
            it.

    Raises:
        VolumeError naming the file and the problem (unknown suffix, missing geometry, bad header,
        a claim over ``max_bytes``).
    """
    path = Path(path)
    max_bytes = check_max_bytes(max_bytes)
    name = path.name.lower()
    has_geometry = not (name.endswith(".npy") or name.endswith(".raw"))
    if spacing is not None and has_geometry:
        raise VolumeError(
            f"{path}: spacing is only for .npy and bare .raw files (this has its own)"
        )
    if modality is not None and modality not in ("CT", "MR"):
        raise VolumeError(f"modality={modality!r} must be 'CT' or 'MR'")
    if path.is_dir() or name.endswith(".dcm") or (path.is_file() and zipfile.is_zipfile(path)):
        volume = read_dicom(
            path, series=series, fill_missing=fill_missing, progress=progress, max_bytes=max_bytes
        )
    elif not path.exists():
        raise VolumeError(f"{path}: no such file or folder")
    elif name.endswith((".nii", ".nii.gz", ".hdr", ".img")):
        volume = read_nifti(path, max_bytes=max_bytes)
    elif name.endswith((".nrrd", ".nhdr")):
        volume = read_nrrd(path, max_bytes=max_bytes)
    elif name.endswith((".mhd", ".mha")):
        volume = read_metaimage(path, max_bytes=max_bytes)
    elif name.endswith(".raw"):
        sibling = path.with_suffix(".mhd")
        if sibling.exists() and shape is None:
            volume = read_metaimage(sibling, max_bytes=max_bytes)
        else:
            volume = read_raw(path, shape=shape, dtype=dtype, spacing=spacing, max_bytes=max_bytes)
    elif name.endswith(".npy"):
        volume = read_npy(path, spacing=spacing, max_bytes=max_bytes)
    elif _is_dicom_file(path):
        volume = read_dicom(
            path, series=series, fill_missing=fill_missing, progress=progress, max_bytes=max_bytes
        )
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


def read_nifti(path: str | Path, *, max_bytes: int = MAX_VOLUME_BYTES) -> Volume:
    """Read a NIfTI-1/2 (or Analyze) image with nibabel; affine in mm, space RAS.

    The affine is nibabel's best affine (sform, else qform, else the voxel sizes), scaled to mm
    when ``xyzt_units`` says metres or microns. Data keep the stored type unless the header sets
    ``scl_slope``/``scl_inter``, which nibabel applies (float result). A 4D image with one volume
    is squeezed; more volumes raise VolumeError. The free-text ``descrip``/``aux_file`` fields are
    not read.

    Accepts untrusted input: the header is parsed first (:func:`_check_nifti_header`) and its
    data shape and extension sizes are checked against ``max_bytes`` before nibabel reads them.
    """
    import nibabel as nib

    path = Path(path)
    max_bytes = check_max_bytes(max_bytes)
    _check_nifti_header(path, max_bytes)
    try:
        # A NIfTI or Analyze image (nibabel types load() as its file-based base class).
        image: Any = nib.load(str(path))
        data = np.asanyarray(image.dataobj)
    except Exception as exc:  # nibabel raises ImageFileError, ValueError, OSError, zlib errors
        raise VolumeError(f"{path}: cannot read NIfTI/Analyze image: {exc}") from exc
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    affine = np.array(image.affine, dtype=np.float64)
    header = image.header
    metadata: dict = {"format": "NIfTI" if "nifti" in type(image).__name__.lower() else "Analyze"}
    if hasattr(header, "get_xyzt_units"):
        try:
            unit = header.get_xyzt_units()[0]
        except KeyError as exc:
            code = int(header["xyzt_units"])
            raise VolumeError(f"{path}: xyzt_units={code} is not a NIfTI unit code") from exc
        if unit not in _NIFTI_UNITS_MM:
            raise VolumeError(f"{path}: spatial unit {unit!r} is not supported")
        affine[:3, :] *= _NIFTI_UNITS_MM[unit]
        sform, qform = int(header["sform_code"]), int(header["qform_code"])
        metadata.update(space="RAS" if (sform or qform) else None, sform_code=sform,
                        qform_code=qform)  # fmt: skip
    return Volume(data, affine, "unknown", metadata)


def _check_nifti_header(path: Path, max_bytes: int) -> None:
    """Refuse a NIfTI/Analyze file whose header claims more than ``max_bytes`` of samples, is not
    a single 3D volume, or whose extensions (read whole by nibabel, even from a compressed
    stream) add up to more than ``max_bytes``. Reads the header's own bytes only."""
    import nibabel as nib
    from nibabel.openers import ImageOpener

    lower = path.name.lower()
    header_path = path.with_suffix(".hdr") if lower.endswith(".img") else path
    try:
        with ImageOpener(str(header_path), "rb") as handle:
            block = handle.read(540)
            size = int.from_bytes(block[:4], "little")
            if size not in (348, 540):
                size = int.from_bytes(block[:4], "big")
            if size not in (348, 540) or len(block) < size:
                raise VolumeError(f"{header_path}: not a NIfTI/Analyze header (sizeof_hdr={size})")
            magic = block[344:347] if size == 348 else block[4:7]
            klass: type[nib.AnalyzeHeader]
            if size == 540:
                klass = nib.Nifti2Header
            elif magic in (b"n+1", b"ni1"):
                klass = nib.Nifti1Header
            else:
                klass = nib.AnalyzeHeader
            header = klass(block[:size], check=False)
            shape = header.get_data_shape()
            itemsize = header.get_data_dtype().itemsize
            slope, inter = header.get_slope_inter()
            if slope not in (None, 1.0) or inter not in (None, 0.0):
                itemsize = max(itemsize, 8)  # nibabel returns scaled samples as floats
            if not (len(shape) == 3 or (len(shape) == 4 and shape[3] == 1)):
                raise VolumeError(f"{path}: image has shape {shape}; a single 3D volume is needed")
            check_claim(path, "the header", shape, itemsize, max_bytes)
            if klass is not nib.AnalyzeHeader:
                handle.seek(size)
                _check_nifti_extensions(path, handle, header, magic, size, max_bytes)
    except VolumeError:
        raise
    except Exception as exc:  # nibabel's HeaderDataError, OSError, gzip errors
        raise VolumeError(f"{path}: cannot read NIfTI/Analyze header: {exc}") from exc


def _check_nifti_extensions(path, handle, header, magic: bytes, size: int, max_bytes: int) -> None:
    """Walk the extension headers as nibabel will read them (skipping their contents)."""
    status = handle.read(4)
    if len(status) < 4 or status[0] == 0:
        return
    single = magic in (b"n+1", b"n+2")
    remaining = int(header.get_data_offset()) - size - 4 if single else -1
    total = 0
    while remaining >= 16 or remaining < 0:
        head = handle.read(8)
        if len(head) < 8:
            return
        esize = int.from_bytes(head[:4], "little" if header.endianness == "<" else "big",
                               signed=True)  # fmt: skip
        if esize < 8:
            return  # nibabel refuses it
        total += esize
        if total > max_bytes:
            raise VolumeError(
                f"{path}: NIfTI extensions claim {format_bytes(total)} or more; the limit is "
                f"{format_bytes(max_bytes)} (max_bytes)"
            )
        handle.seek(esize - 8, 1)
        remaining -= esize


def read_npy(
    path: str | Path,
    *,
    spacing: tuple[float, float, float] | None,
    max_bytes: int = MAX_VOLUME_BYTES,
) -> Volume:
    """Read a 3D ``.npy`` array (axes i, j, k) with the given ``spacing`` (mm), origin 0.

    The header's shape and dtype are read first (``numpy.lib.format``) and checked against
    ``max_bytes`` and against the bytes the file holds; only then is the array read.
    """
    from numpy.lib import format as npy

    path = Path(path)
    max_bytes = check_max_bytes(max_bytes)
    if spacing is None:
        raise VolumeError(f"{path}: .npy holds no geometry; give spacing=(si, sj, sk) in mm")
    try:
        with path.open("rb") as handle:
            version = npy.read_magic(handle)
            if version == (1, 0):
                shape, fortran, dtype = npy.read_array_header_1_0(handle)
            elif version == (2, 0):
                shape, fortran, dtype = npy.read_array_header_2_0(handle)
            else:
                raise VolumeError(f"{path}: .npy format version {version} is not supported")
            if dtype.hasobject or dtype.fields is not None or dtype.subdtype is not None:
                raise VolumeError(f"{path}: .npy dtype {dtype} is not a plain number type")
            if len(shape) != 3:
                raise VolumeError(f"{path}: .npy holds shape {shape}; a 3D array is needed")
            nbytes = check_claim(path, "the .npy header", shape, dtype.itemsize, max_bytes)
            start = handle.tell()
            present = handle.seek(0, 2) - start
            if present < nbytes:
                raise VolumeError(
                    f"{path}: .npy header claims {format_bytes(nbytes)} but the file holds "
                    f"{format_bytes(present)} of data"
                )
            handle.seek(start)
            flat = np.empty(math.prod(shape), dtype=dtype)
            read_into(handle, flat.data.cast("B"))
    except VolumeError:
        raise
    except Exception as exc:  # numpy parses the header dict with ast: ValueError, SyntaxError,
        raise VolumeError(f"{path}: cannot read .npy: {exc}") from exc  # tokenize.TokenError...
    data = flat.reshape(shape, order="F" if fortran else "C")
    return Volume(data, spacing_affine(spacing), "unknown", {"format": "npy"})


def read_raw(
    path: str | Path,
    *,
    shape: Sequence[int] | None,
    dtype: str | None,
    spacing: tuple[float, float, float] | None,
    max_bytes: int = MAX_VOLUME_BYTES,
) -> Volume:
    """Read headerless samples (I fastest, then J, then K) of ``dtype`` with ``spacing`` (mm).

    ``shape`` x the dtype's size is checked against ``max_bytes`` before reading.
    """
    path = Path(path)
    max_bytes = check_max_bytes(max_bytes)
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
    check_claim(path, "shape", shape, kind.itemsize, max_bytes)
    count = math.prod(shape)
    data = np.fromfile(path, dtype=kind, count=count)
    if data.size != count:
        raise VolumeError(f"{path}: holds {data.size} samples of {kind}, shape needs {count}")
    volume = data.reshape(shape[::-1]).transpose(2, 1, 0)
    return Volume(volume, spacing_affine(spacing), "unknown", {"format": "raw"})
