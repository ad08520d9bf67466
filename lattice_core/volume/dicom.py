"""DICOM series reader: a folder, a zip or a single file of slices -> :class:`Volume` in HU.

Geometry comes from the patient coordinate system (LPS, mm): slices are ordered by their position
along the slice normal (ImagePositionPatient . normal), never by file name or InstanceNumber.

Privacy: only an allow list of technical attributes is read into the result; patient, study,
institution and UID attributes never reach the returned metadata, the messages raised here or any
log. Messages name files by the path the caller gave and series by their SeriesNumber.
"""

from __future__ import annotations

import contextlib
import functools
import io
import zipfile
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lattice_core.volume.bounded import MAX_VOLUME_BYTES, check_claim, check_max_bytes, format_bytes
from lattice_core.volume.data import Progress, Volume, VolumeError, report

# Relative tolerance on slice spacing: scanners round positions to 0.01 mm or so.
_SPACING_RTOL = 0.02
# Geometry attributes that must agree across the slices of one series.
_ORIENTATION_ATOL = 1e-4
# What pydicom raises when a crafted element's value does not convert (unknown VR, bad number).
_ATTRIBUTE_ERRORS = (NotImplementedError, ValueError, TypeError, AttributeError, KeyError,
                     IndexError, OverflowError)  # fmt: skip
#: Most slices one series may span (missing slices included): far beyond any scanner's stack, and
#: it keeps a single stray position (z = 1e12) from turning into billions of slots.
MAX_SLICES = 1 << 16


@dataclass(frozen=True)
class _Slice:
    name: str
    position: np.ndarray  # (3,) ImagePositionPatient, mm
    pixels: np.ndarray  # (rows, columns) stored values
    slope: float
    intercept: float


def read_dicom(
    source: str | Path,
    *,
    series: int | None = None,
    fill_missing: bool = False,
    progress: Progress | None = None,
    max_bytes: int = MAX_VOLUME_BYTES,
) -> Volume:
    """Read one DICOM image series as a volume in world (LPS) millimetres.

    Returns a Volume whose data are float32 values after RescaleSlope/RescaleIntercept (HU for CT),
    indexed ``[column, row, slice]``; metadata holds only technical fields.

    Args:
        source: a folder (searched recursively), a ``.zip`` archive, or a single DICOM file.
            Files that are not DICOM images (DICOMDIR, reports, text) are skipped and counted.
            Untrusted input is fine: every failure raises VolumeError.
        series: SeriesNumber to pick when the source holds several series; default None requires
            exactly one series.
        fill_missing: when slices are missing from an otherwise regular stack (a gap that is a
            whole multiple of the common spacing), interpolate them linearly along the slice axis
            and list their indices in ``metadata["interpolated_slices"]``. Default False raises.
        progress: optional ``progress(stage, fraction)`` callback.
        max_bytes: largest float32 volume to build, and most bytes of DICOM files to hold at
            once (default :data:`MAX_VOLUME_BYTES`). Rows x Columns x slices (x the span of the
            slice positions with ``fill_missing``) is checked before any pixel is decoded, zip
            members are checked by their declared size before they are inflated.

    Raises:
        VolumeError for: no DICOM image found; several series (the message lists their
        SeriesNumbers and file counts); slices disagreeing in size, pixel spacing or orientation;
        two slices at the same position; missing slices (unless ``fill_missing``); irregular spacing
        that is not a whole multiple; a stack spanning more than :data:`MAX_SLICES` slices or
        over ``max_bytes``; undecodable pixel data.
    """
    import pydicom
    from pydicom.config import disable_value_validation
    from pydicom.errors import BytesLengthException, InvalidDicomError

    source = Path(source)
    max_bytes = check_max_bytes(max_bytes)
    # Value validation off: pydicom would warn about odd values, and its warnings quote them
    # (names, UIDs); what this reader needs is checked here, the rest is never read.
    with disable_value_validation():
        datasets = []
        skipped = 0
        held = 0  # bytes of the DICOM files kept for assembly
        with contextlib.ExitStack() as stack:
            entries = list(_entries(source, stack, max_bytes))
            for n, (name, payload) in enumerate(entries):
                report(progress, "read DICOM", n / max(1, len(entries)))
                try:
                    raw = payload()
                except (zipfile.BadZipFile, zlib.error, OSError, EOFError) as exc:
                    raise VolumeError(f"{name}: cannot be read: {exc}") from exc
                try:
                    ds = pydicom.dcmread(io.BytesIO(raw), force=False)
                except (
                    InvalidDicomError,
                    BytesLengthException,
                    EOFError,
                    OSError,
                    *_ATTRIBUTE_ERRORS,
                ):
                    skipped += 1
                    continue
                if "PixelData" not in ds or "ImagePositionPatient" not in ds:
                    skipped += 1
                    continue
                held += len(raw)
                if held > max_bytes:
                    raise VolumeError(
                        f"{source}: its DICOM images hold more than {format_bytes(max_bytes)} "
                        "(max_bytes)"
                    )
                datasets.append((name, ds))
        if not datasets:
            raise VolumeError(f"{source}: no DICOM image with ImagePositionPatient found")

        try:
            groups: dict[str, list] = {}
            for name, ds in datasets:
                groups.setdefault(str(ds.get("SeriesInstanceUID", "")), []).append((name, ds))
            chosen = _choose_series(source, groups, series)
            volume = _assemble(source, chosen, fill_missing, skipped, progress, max_bytes)
        except VolumeError:
            raise
        except (*_ATTRIBUTE_ERRORS, BytesLengthException) as exc:  # pydicom converts on access
            raise VolumeError(f"{source}: a DICOM attribute cannot be read: {exc}") from exc
    report(progress, "read DICOM", 1.0)
    return volume


Loader = Callable[[], bytes]


def _entries(
    source: Path, stack: contextlib.ExitStack, max_bytes: int
) -> Iterator[tuple[str, Loader]]:
    """(name, loader) pairs for every candidate file, in a stable order; ``stack`` closes the
    archive once the loaders have run. A zip member declaring more than ``max_bytes`` is refused
    before it is inflated (zipfile stops inflating at the declared size)."""
    if source.is_dir():
        for path in sorted(p for p in source.rglob("*") if p.is_file()):
            yield str(path), path.read_bytes
    elif source.is_file() and zipfile.is_zipfile(source):
        try:
            archive = stack.enter_context(zipfile.ZipFile(source))
        except zipfile.BadZipFile as exc:
            raise VolumeError(f"{source}: unreadable zip archive: {exc}") from exc
        for info in sorted(archive.infolist(), key=lambda i: i.filename):
            if info.is_dir():
                continue
            if info.file_size > max_bytes:
                raise VolumeError(
                    f"{source}: zip member {info.filename!r} declares "
                    f"{format_bytes(info.file_size)}; the limit is {format_bytes(max_bytes)} "
                    "(max_bytes)"
                )
            yield f"{source}:{info.filename}", functools.partial(archive.read, info)
    elif source.is_file():
        yield str(source), source.read_bytes
    else:
        raise VolumeError(f"{source}: no such file or folder")


def _choose_series(source: Path, groups: dict[str, list], series: int | None) -> list:
    def number(items: list) -> int | None:
        value = items[0][1].get("SeriesNumber")
        return None if value in (None, "") else int(value)

    if series is not None:
        matching = [items for items in groups.values() if number(items) == series]
        if len(matching) != 1:
            available = sorted(str(number(items)) for items in groups.values())
            raise VolumeError(
                f"{source}: {len(matching)} series with SeriesNumber {series}; "
                f"available SeriesNumbers: {', '.join(available)}"
            )
        return matching[0]
    if len(groups) > 1:
        listing = "; ".join(
            f"SeriesNumber {number(items)}: {len(items)} files"
            for items in sorted(groups.values(), key=lambda g: (number(g) is None, number(g) or 0))
        )
        raise VolumeError(
            f"{source}: mixed series, {len(groups)} image series found ({listing}); "
            "pass a folder or zip holding one series, or select one with series=NUMBER"
        )
    return next(iter(groups.values()))


def _geometry_field(name: str, ds, keyword: str, size: int) -> np.ndarray:
    value = ds.get(keyword)
    if value is None:
        raise VolumeError(f"{name}: {keyword} is missing")
    try:
        array = np.array([float(v) for v in value], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise VolumeError(f"{name}: {keyword} is not numeric") from exc
    if array.shape != (size,) or not np.isfinite(array).all():
        raise VolumeError(f"{name}: {keyword} must hold {size} finite numbers")
    return array


def _assemble(
    source: Path, items: list, fill_missing: bool, skipped: int, progress, max_bytes: int
) -> Volume:
    first_name, first = items[0]
    orientation = _geometry_field(first_name, first, "ImageOrientationPatient", 6)
    pixel_spacing = _geometry_field(first_name, first, "PixelSpacing", 2)
    shape = (int(first.Rows), int(first.Columns))
    modality = str(first.get("Modality", "")).upper()
    check_claim(source, f"the series ({len(items)} slices of Columns x Rows)",
                (shape[1], shape[0], len(items)), 4, max_bytes)  # fmt: skip

    slices = []
    for n, (name, ds) in enumerate(items):
        report(progress, "decode DICOM pixels", n / len(items))
        if int(ds.get("NumberOfFrames", 1) or 1) != 1:
            raise VolumeError(f"{name}: multi-frame images are not supported")
        if int(ds.get("SamplesPerPixel", 1)) != 1:
            raise VolumeError(f"{name}: colour images (SamplesPerPixel>1) are not volumes")
        if (int(ds.Rows), int(ds.Columns)) != shape:
            raise VolumeError(
                f"mixed series: {name} is {int(ds.Rows)}x{int(ds.Columns)} pixels but "
                f"{first_name} is {shape[0]}x{shape[1]}"
            )
        if str(ds.get("Modality", "")).upper() != modality:
            raise VolumeError(f"mixed series: {name} has a different Modality from {first_name}")
        for keyword, ref, size in (
            ("ImageOrientationPatient", orientation, 6),
            ("PixelSpacing", pixel_spacing, 2),
        ):
            value = _geometry_field(name, ds, keyword, size)
            if not np.allclose(value, ref, atol=_ORIENTATION_ATOL, rtol=1e-4):
                raise VolumeError(
                    f"mixed series: {name} has {keyword} {value.tolist()} but {first_name} has "
                    f"{ref.tolist()}"
                )
        try:
            pixels = ds.pixel_array
        except Exception as exc:  # pydicom raises many types for unsupported codecs
            syntax = getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", "?")
            raise VolumeError(
                f"{name}: cannot decode pixel data (transfer syntax {syntax}): {exc}"
            ) from exc
        slices.append(
            _Slice(
                name=name,
                position=_geometry_field(name, ds, "ImagePositionPatient", 3),
                pixels=np.asarray(pixels),
                slope=float(ds.get("RescaleSlope", 1.0) or 1.0),
                intercept=float(ds.get("RescaleIntercept", 0.0) or 0.0),
            )
        )

    row_dir, col_dir = orientation[:3], orientation[3:]
    normal = np.cross(row_dir, col_dir)
    if np.linalg.norm(normal) < 0.5:
        raise VolumeError(f"{first_name}: ImageOrientationPatient rows and columns are parallel")
    normal /= np.linalg.norm(normal)
    with np.errstate(over="ignore", invalid="ignore"):
        depth = np.array([s.position @ normal for s in slices])
    if not np.isfinite(depth).all() or not np.isfinite(np.diff(np.sort(depth))).all():
        raise VolumeError(f"{source}: slice positions are too far apart to form a volume")
    order = np.argsort(depth, kind="stable")
    slices = [slices[i] for i in order]
    depth = depth[order]
    steps = np.diff(depth)
    duplicate = np.flatnonzero(steps < 1e-3)
    if len(duplicate):
        a, b = slices[duplicate[0]], slices[duplicate[0] + 1]
        raise VolumeError(
            f"{a.name} and {b.name} lie at the same slice position {depth[duplicate[0]]:.3f} mm "
            "(several echoes, phases or acquisitions in one series are not a volume)"
        )

    stack = np.empty((shape[1], shape[0], len(slices)), dtype=np.float32)
    for k, s in enumerate(slices):
        stack[:, :, k] = s.pixels.T.astype(np.float32) * s.slope + s.intercept
    metadata: dict = {}
    if len(slices) > 1:
        spacing, whole = _slot_steps(steps, slices)
        n_slots = int(whole.sum()) + 1  # slots of the regular grid, counted before any is built
        if n_slots != len(slices):
            gap = int(np.argmax(whole > 1))
            if not fill_missing:
                raise VolumeError(
                    f"{n_slots - len(slices)} slice(s) missing: gap of {steps[gap]:.3f} mm "
                    f"between {depth[gap]:.3f} and {depth[gap + 1]:.3f} mm along the slice "
                    f"normal where the other slices are {spacing:.3f} mm apart (first missing "
                    f"slice index {int(whole[:gap].sum()) + 1}); pass fill_missing=True to "
                    "interpolate them"
                )
            if n_slots > MAX_SLICES:
                raise VolumeError(
                    f"{source}: the slice positions span {n_slots} slices of {spacing:.3f} mm; "
                    f"at most {MAX_SLICES} are accepted"
                )
            check_claim(source, "the filled series (Columns x Rows x slices)",
                        (shape[1], shape[0], n_slots), 4, max_bytes)  # fmt: skip
        slot = np.concatenate([[0], np.cumsum(whole.astype(np.int64))])
        if n_slots != len(slices):
            stack = _fill_slots(stack, slot)
            metadata["interpolated_slices"] = np.setdiff1d(np.arange(n_slots), slot).tolist()
        step_vector = (slices[-1].position - slices[0].position) / slot[-1]
    else:
        spacing = float(first.get("SliceThickness", 0) or 0) or 1.0
        step_vector = normal * spacing

    affine = np.eye(4)
    affine[:3, 0] = row_dir * pixel_spacing[1]  # i steps along a row: column spacing
    affine[:3, 1] = col_dir * pixel_spacing[0]  # j steps down the rows: row spacing
    affine[:3, 2] = step_vector
    affine[:3, 3] = slices[0].position
    thickness = first.get("SliceThickness")
    metadata.update(
        format="DICOM",
        space="LPS",
        files=len(items),
        skipped_files=skipped,
        pixel_spacing_mm=[float(pixel_spacing[0]), float(pixel_spacing[1])],
        slice_spacing_mm=round(float(np.linalg.norm(step_vector)), 6),
        slice_thickness_mm=None if thickness in (None, "") else float(thickness),
        rescaled=any(s.slope != 1.0 or s.intercept != 0.0 for s in slices),
    )
    window = _window(first)
    if window is not None:
        metadata["window"] = window
    return Volume(stack, affine, modality if modality in ("CT", "MR") else "unknown", metadata)


def _slot_steps(steps: np.ndarray, slices: list) -> tuple[float, np.ndarray]:
    """Common spacing and, per step between neighbours, how many grid slots it spans (float:
    the caller checks the total before converting)."""
    spacing = float(np.median(steps))
    ratio = steps / spacing
    whole = np.rint(ratio)
    bad = np.flatnonzero(
        (whole < 1) | (np.abs(ratio - whole) > _SPACING_RTOL * np.maximum(1, whole))
    )
    if len(bad):
        b = bad[0]
        raise VolumeError(
            f"irregular slice spacing: {slices[b].name} and {slices[b + 1].name} are "
            f"{steps[b]:.3f} mm apart where the median spacing is {spacing:.3f} mm; "
            "variable-spacing series are not supported"
        )
    return spacing, whole


def _fill_slots(stack: np.ndarray, slot: np.ndarray) -> np.ndarray:
    """Regular stack over slots 0..slot[-1], interpolating slots no slice occupies."""
    full = np.empty((*stack.shape[:2], int(slot[-1]) + 1), dtype=stack.dtype)
    full[:, :, slot] = stack
    missing = np.setdiff1d(np.arange(full.shape[2]), slot)
    upper = np.searchsorted(slot, missing)
    lo, hi = slot[upper - 1], slot[upper]
    t = ((missing - lo) / (hi - lo)).astype(stack.dtype)
    full[:, :, missing] = full[:, :, lo] * (1 - t) + full[:, :, hi] * t
    return full


def _window(ds) -> list[float] | None:
    center, width = ds.get("WindowCenter"), ds.get("WindowWidth")
    if center is None or width is None:
        return None
    try:
        center = float(center[0] if hasattr(center, "__len__") else center)
        width = float(width[0] if hasattr(width, "__len__") else width)
    except (TypeError, ValueError, IndexError):
        return None
    return [center, width] if width > 0 else None
