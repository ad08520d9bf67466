"""Volume store: parsed CT/MR volumes by sha256 in the data dir, and the jobs that fill it.

A volume is parsed once, in a job process (:func:`parse_volume`: the readers of
:mod:`lattice_core.volume` with their ``max_bytes`` limit), into two files:

- ``DATA/volumes/ab/<sha256>.vol``: the samples, index ``i`` fastest, then ``j``, then ``k``,
  in the dtype of :attr:`VolumeEntry.dtype` (little-endian); the server maps it into memory to
  cut slices and never sends it;
- ``DATA/volumes/ab/<sha256>.json``: its :class:`VolumeEntry` (geometry, modality, default
  window, value range, the sessions it was uploaded for).

The sha256 is taken over the geometry header and the samples, so the same scan parsed twice is
stored once. The entry is written first and the ``.vol`` file is the commit point (a ``.json``
without it is removed at start, as for models). Files are 0600 and folders 0700: patient data.
Methods block on the disk: the server calls them in worker threads, except the memoised
:meth:`VolumeStore.entry`, which op stamping calls on the event loop.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from lattice_core.atomic import TEMP_PREFIX, atomic_write, fsync_folder, remove_stale_temporaries
from lattice_core.volume.data import Volume, VolumeError
from session.fields import float_pair, float_triple, int_triple
from session.models import FILE_MODE, is_sha256, private_folder

#: Sample types a stored volume may have (what the readers produce).
DTYPES = ("|i1", "|u1", "<i2", "<u2", "<i4", "<u4", "<f4", "<f8")
_OPEN_VOLUMES = 8  # memory maps kept open

Progress = Callable[[str, float], None]


@dataclass(frozen=True, slots=True)
class VolumeEntry:
    """A stored volume.

    shape: (I, J, K) samples. dtype: numpy dtype string of the samples. affine: row-major 4x4
    index -> world (mm). index_axes: the index axis the axial, coronal and sagittal slices are
    normal to. window: default (width, level). value_range: (min, max) sample. size: bytes of
    the .vol file. sessions: sessions it was uploaded for (they may read it before it is in
    their scene).
    """

    sha256: str
    shape: tuple[int, int, int]
    dtype: str
    affine: tuple[float, ...]
    modality: str
    space: str | None
    spacing: tuple[float, float, float]
    index_axes: tuple[int, int, int]
    window: tuple[float, float]
    value_range: tuple[float, float]
    size: int
    sessions: tuple[str, ...] = ()

    def info(self) -> dict:
        """The ``volume_info`` the server stamps into ``volume.add`` ops."""
        return {
            "shape": list(self.shape),
            "affine": list(self.affine),
            "index_axes": list(self.index_axes),
            "modality": self.modality,
            "window": list(self.window),
        }

    def to_json(self) -> dict:
        """What ``GET /api/volumes/{sha256}`` answers (no session list)."""
        out = asdict(self)
        del out["sessions"], out["dtype"]
        out["url"] = f"/api/volumes/{self.sha256}"
        return out

    @classmethod
    def from_json(cls, data: dict) -> VolumeEntry:
        entry = cls(
            sha256=str(data["sha256"]),
            shape=int_triple(data["shape"]),
            dtype=str(data["dtype"]),
            affine=tuple(float(x) for x in data["affine"]),
            modality=str(data["modality"]),
            space=None if data["space"] is None else str(data["space"]),
            spacing=float_triple(data["spacing"]),
            index_axes=int_triple(data["index_axes"]),
            window=float_pair(data["window"]),
            value_range=float_pair(data["value_range"]),
            size=int(data["size"]),
            sessions=tuple(data.get("sessions", ())),
        )
        if entry.dtype not in DTYPES or len(entry.shape) != 3 or len(entry.affine) != 16:
            raise ValueError(f"volume entry {entry.sha256} is malformed")
        return entry


class VolumeStore:
    """Parsed volumes under ``root`` (normally ``DATA/volumes``); see the module docstring."""

    def __init__(self, root: str | Path) -> None:
        self.root = private_folder(Path(root))
        self._entries: dict[str, VolumeEntry] = {}
        self._open: OrderedDict[str, Volume] = OrderedDict()

    def _path(self, sha256: str, suffix: str) -> Path:
        return self.root / sha256[:2] / f"{sha256}{suffix}"

    def temp_path(self) -> Path:
        """A fresh temporary file name in the store (removed at start if a crash leaves it)."""
        return self.root / f"{TEMP_PREFIX}parse-{os.urandom(8).hex()}.vol"

    def entry(self, sha256: str) -> VolumeEntry | None:
        """The stored volume's entry, or None (memoised; only its session list changes)."""
        entry = self._entries.get(sha256)
        if entry is not None:
            return entry
        if not is_sha256(sha256) or not self._path(sha256, ".vol").is_file():
            return None
        try:
            entry = VolumeEntry.from_json(json.loads(self._path(sha256, ".json").read_text()))
        except FileNotFoundError:
            return None
        self._entries[sha256] = entry
        return entry

    def info(self, sha256: str) -> dict | None:
        """The ``volume_info`` of a stored volume (the ``resource("volume", sha)`` lookup)."""
        entry = self.entry(sha256)
        return None if entry is None else entry.info()

    def commit(self, parsed: Path, entry: VolumeEntry, session: str | None) -> VolumeEntry:
        """Move a parsed ``.vol`` file (from :func:`parse_volume`) into the store under its
        entry, or drop it when the volume is already there; ``session`` may read it from now
        on. Returns the stored entry."""
        known = self.entry(entry.sha256)
        sessions = set() if known is None else set(known.sessions)
        if session is not None:
            sessions.add(session)
        stored = VolumeEntry(**{**asdict(known or entry), "sessions": tuple(sorted(sessions))})
        folder = private_folder(self._path(entry.sha256, "").parent)
        if known is None or stored != known:
            data = json.dumps(asdict(stored)).encode()
            atomic_write(folder / f"{entry.sha256}.json", data, mode=FILE_MODE)
        if known is None:
            os.chmod(parsed, FILE_MODE)
            os.replace(parsed, folder / f"{entry.sha256}.vol")  # the commit point
            fsync_folder(folder)
        else:
            parsed.unlink(missing_ok=True)
        self._entries[entry.sha256] = stored
        return stored

    def open(self, sha256: str) -> Volume | None:
        """The stored volume with its samples mapped from disk (read-only), or None."""
        volume = self._open.get(sha256)
        if volume is not None:
            self._open.move_to_end(sha256)
            return volume
        entry = self.entry(sha256)
        if entry is None:
            return None
        volume = load_volume(self._path(sha256, ".vol"), entry)
        self._open[sha256] = volume
        while len(self._open) > _OPEN_VOLUMES:
            self._open.popitem(last=False)
        return volume

    def path(self, sha256: str) -> Path | None:
        """The ``.vol`` file of a stored volume, or None."""
        return self._path(sha256, ".vol") if self.entry(sha256) is not None else None

    def recover(self) -> int:
        """Clean up after a crash (call at start): interrupted parses and entries whose
        ``.vol`` never landed; returns how many files were removed."""
        removed = remove_stale_temporaries(self.root)
        for folder in self.root.iterdir():
            if folder.is_dir():
                removed += remove_stale_temporaries(folder)
                for meta in folder.glob("*.json"):
                    if not meta.with_suffix(".vol").is_file():
                        meta.unlink(missing_ok=True)
                        removed += 1
        return removed


def load_volume(path: str | os.PathLike, entry: VolumeEntry) -> Volume:
    """A stored ``.vol`` file as a Volume whose samples are mapped from disk (read-only)."""
    samples = np.memmap(path, dtype=np.dtype(entry.dtype), mode="r", shape=entry.shape[::-1])
    affine = np.array(entry.affine, dtype=np.float64).reshape(4, 4)
    return Volume(samples.transpose(2, 1, 0), affine, entry.modality, {"space": entry.space})


# -- jobs (run in a process of their own, session.jobs) ---------------------------------------


def parse_volume(
    source: str,
    out: str,
    max_bytes: int,
    modality: str | None = None,
    shown_as: str | None = None,
    *,
    progress: Progress | None = None,
) -> bytes:
    """Read a volume file and write its samples to ``out`` (a temporary file of the store);
    returns the JSON of its :class:`VolumeEntry` (no sessions).

    Args:
        source: a DICOM folder, ``.zip`` or ``.dcm``, ``.nii``/``.nii.gz``, ``.nrrd``/``.nhdr``,
            ``.mhd``/``.mha`` (untrusted content).
        out: where the samples go (``i`` fastest).
        max_bytes: largest sample array the reader may allocate (the readers check what a
            header claims against it before allocating).
        modality: ``"CT"`` or ``"MR"`` to override the file's.
        shown_as: how messages name ``source`` (an upload's spool file is none of the
            uploader's business); default its path.
        progress: ``progress(stage, fraction)``.

    Raises:
        VolumeError with the reader's message (the job reports it).
    """
    try:
        return _parse(source, out, max_bytes, modality, progress)
    except VolumeError as exc:
        if shown_as is None:
            raise
        raise VolumeError(str(exc).replace(source, shown_as)) from None


def _parse(
    source: str, out: str, max_bytes: int, modality: str | None, progress: Progress | None
) -> bytes:
    from lattice_core.volume.readers import read_volume
    from lattice_core.volume.slices import anatomical_axes

    def say(stage: str, fraction: float) -> None:
        if progress is not None:
            progress(stage, fraction)

    volume = read_volume(source, modality=modality, progress=progress, max_bytes=max_bytes)
    data = np.asarray(volume.data)
    dtype = data.dtype.newbyteorder("<") if data.dtype.itemsize > 1 else data.dtype
    if dtype.str not in DTYPES:
        raise VolumeError(f"{source}: samples of type {data.dtype} cannot be shown")
    if dtype.kind == "f" and not np.isfinite(data).all():
        raise VolumeError(f"{source}: the volume holds samples that are not finite numbers")
    affine = tuple(float(x) for x in volume.affine.ravel())
    header = json.dumps(
        {"shape": list(volume.shape), "dtype": dtype.str, "affine": affine,
         "modality": volume.modality}, sort_keys=True
    ).encode()  # fmt: skip
    digest = hashlib.sha256(header)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL
    with open(os.open(out, flags, FILE_MODE), "wb") as handle:
        count = volume.shape[2]
        for k in range(count):
            say("store samples", k / count)
            chunk = np.ascontiguousarray(data[:, :, k].T, dtype=dtype).tobytes()
            digest.update(chunk)
            handle.write(chunk)
        handle.flush()
        os.fsync(handle.fileno())
    say("store samples", 1.0)
    width, level = default_window(volume)
    entry = VolumeEntry(
        sha256=digest.hexdigest(),
        shape=volume.shape,
        dtype=dtype.str,
        affine=affine,
        modality=volume.modality,
        space=volume.metadata.get("space"),
        spacing=float_triple(round(float(s), 9) for s in volume.spacing),
        index_axes=anatomical_axes(volume.affine),
        window=(float(width), float(level)),
        value_range=(float(data.min()), float(data.max())),
        size=int(np.prod(volume.shape)) * dtype.itemsize,
    )
    return json.dumps(asdict(entry)).encode()


#: Samples the default window is estimated from (a regular subsample of larger volumes), so
#: that its percentiles do not copy a volume of gigabytes.
_WINDOW_SAMPLES = 1 << 22


def default_window(volume: Volume) -> tuple[float, float]:
    """(width, level): the file's window when it has one (DICOM), else the 0.5 to 99.5 %
    range of the samples (of a regular subsample of at most about 4 M of them)."""
    window = volume.metadata.get("window")
    if window:
        return float(window[1]), float(window[0])
    data = np.asarray(volume.data)
    step = max(1, round((data.size / _WINDOW_SAMPLES) ** (1 / 3)))
    lo, hi = np.percentile(data[::step, ::step, ::step], [0.5, 99.5])
    width = float(hi - lo) if hi > lo else 1.0
    return width, float(lo + hi) / 2


def reconstruct_volume(
    path: str,
    entry_json: str,
    options: dict,
    *,
    progress: Progress | None = None,
) -> bytes:
    """Reconstruct a structure of a stored volume as a Lattice model; returns the .lat bytes.

    Args:
        path: the volume's ``.vol`` file; entry_json: its entry.
        options: ``threshold`` or ``preset``, and optionally ``seed`` (world mm),
            ``tolerance``, ``max_faces`` (see :func:`lattice_core.volume.reconstruct`).

    Raises:
        VolumeError (a preset on a volume of unknown modality, an empty segmentation, ...).
    """
    from lattice_core.volume.reconstruct import reconstruct_with_report

    volume = load_volume(path, VolumeEntry.from_json(json.loads(entry_json)))
    result = reconstruct_with_report(
        volume,
        threshold=options.get("threshold"),
        preset=options.get("preset"),
        seed=options.get("seed"),
        tolerance=options.get("tolerance"),
        max_faces=options.get("max_faces"),
        progress=progress,
    )
    return result.data
