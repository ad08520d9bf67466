"""Model blob store: .lat files by sha256 in the data dir, with their counts.

``DATA/models/ab/<sha256>.lat`` holds the bytes exactly as uploaded (they must decode with
``lattice_core.codec.decode``); ``<sha256>.json`` next to it holds :class:`ModelEntry` (counts,
and the sessions it was uploaded for, which may read it before any node uses it). Both are
written with :func:`lattice_core.atomic.atomic_write`, the entry first: the ``.lat`` file is the
commit point, and a model whose ``.lat`` is missing does not exist (a crash between the two
writes leaves an entry that :meth:`ModelStore.recover` removes at start). Files are 0600 and
folders 0700, whatever the umask and the data folder's mode: they are patient data. All methods
block (disk, decoding): the server calls them in a worker thread.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from lattice_core.atomic import atomic_write, remove_stale_temporaries
from lattice_core.mesh import LatticeMesh

DENSE_FORMATS = ("stl", "obj", "ply")
_SHA_RE = re.compile(r"[0-9a-f]{64}\Z")
FILE_MODE = 0o600
FOLDER_MODE = 0o700


#: Upload limits. Lattice models are coarse (hundreds to a few thousand faces); a checksum-valid
#: stream can still claim far more elements than its size suggests, and decoding costs about
#: 25 us and 1.5 kB per vertex, so the server refuses such claims before decoding them.
MAX_MODEL_VERTICES = 100_000
MAX_MODEL_FACES = 200_000


@dataclass(frozen=True, slots=True)
class ModelEntry:
    sha256: str
    n_vertices: int
    n_edges: int
    n_faces: int
    n_patches: int
    size: int  # bytes of the .lat file
    sessions: tuple[str, ...] = ()  # sessions it was uploaded for (sorted)

    def counts(self) -> dict:
        """The ``model_info`` the server stamps into node.add ops."""
        return {"n_vertices": self.n_vertices, "n_edges": self.n_edges, "n_patches": self.n_patches}


class ModelError(ValueError):
    """An uploaded model is not acceptable; the message says why."""


def is_sha256(text: str) -> bool:
    return bool(_SHA_RE.match(text))


def model_entry(mesh: LatticeMesh, sha256: str, size: int) -> ModelEntry:
    """Counts of a mesh; the patch count is the rounded surface's (sub-patches anchors refer to)."""
    from lattice_core import round_mesh

    return ModelEntry(
        sha256=sha256,
        n_vertices=mesh.n_vertices,
        n_edges=mesh.n_edges,
        n_faces=mesh.n_faces,
        n_patches=int(round_mesh(mesh).n_patches),
        size=size,
    )


def private_folder(path: Path) -> Path:
    """Create ``path`` (and missing parents) with mode 0700, or narrow an existing one to it."""
    path.mkdir(parents=True, exist_ok=True, mode=FOLDER_MODE)
    if path.stat().st_mode & 0o077:
        os.chmod(path, FOLDER_MODE)
    return path


def inspect_lat(
    data: bytes,
    max_bytes: int = 64 << 20,
    max_vertices: int = MAX_MODEL_VERTICES,
    max_faces: int = MAX_MODEL_FACES,
) -> ModelEntry:
    """Decode untrusted .lat bytes within the limits and return their entry (not stored).
    Blocking and CPU-bound: the server runs it in a worker process. Raises ModelError."""
    from lattice_core.codec import CodecError, decode

    if not data:
        raise ModelError("upload is empty")
    if len(data) > max_bytes:
        raise ModelError(f"upload is {len(data)} bytes; the limit is {max_bytes}")
    try:
        mesh = decode(data, max_vertices=max_vertices, max_faces=max_faces)
    except CodecError as exc:
        raise ModelError(f"not a valid .lat file: {exc}") from exc
    return model_entry(mesh, hashlib.sha256(data).hexdigest(), len(data))


class ModelStore:
    """Content-addressed .lat files under ``root``.

    Args:
        root: directory (created if missing), normally ``DATA/models``.
        max_bytes: largest accepted .lat upload.
    """

    def __init__(
        self,
        root: str | Path,
        *,
        max_bytes: int = 64 << 20,
        max_vertices: int = MAX_MODEL_VERTICES,
        max_faces: int = MAX_MODEL_FACES,
    ) -> None:
        self.root = private_folder(Path(root))
        self.max_bytes = max_bytes
        self.max_vertices = max_vertices
        self.max_faces = max_faces

    def _path(self, sha256: str, suffix: str) -> Path:
        return self.root / sha256[:2] / f"{sha256}{suffix}"

    def put_lat(
        self, data: bytes, session: str | None = None, inspected: ModelEntry | None = None
    ) -> ModelEntry:
        """Validate (decode) and store .lat bytes; returns the entry (existing if already there).

        ``session``: the session it is uploaded for (it may read the model from now on); None
        for models the operator or the server itself adds. ``inspected``: the entry
        :func:`inspect_lat` made of these bytes elsewhere (the server decodes uploads in worker
        processes), so that they are not decoded again here.

        Raises ModelError for an empty, oversized or undecodable upload (the codec's message,
        with offset and field, is included).
        """
        sha = hashlib.sha256(data).hexdigest()
        known = self.entry(sha)
        if known is None:
            entry = inspected or inspect_lat(
                data, self.max_bytes, self.max_vertices, self.max_faces
            )
        elif session is None or session in known.sessions:
            return known
        else:
            entry = known
        if session is not None:
            entry = ModelEntry(
                **{**asdict(entry), "sessions": tuple(sorted({*entry.sessions, session}))}
            )
        self._store(sha, json.dumps(asdict(entry)).encode(), None if known else data)
        return entry

    def _store(self, sha: str, entry: bytes, data: bytes | None) -> None:
        """Write an entry (and the model's bytes, unless already stored): the entry first, the
        .lat last, so that the .lat is the commit point."""
        folder = private_folder(self._path(sha, "").parent)
        atomic_write(folder / f"{sha}.json", entry, mode=FILE_MODE)
        if data is not None:
            atomic_write(folder / f"{sha}.lat", data, mode=FILE_MODE)

    def _load_entry(self, sha: str) -> bytes | None:
        if not self._path(sha, ".lat").is_file():
            return None
        try:
            return self._path(sha, ".json").read_bytes()
        except FileNotFoundError:
            return None

    def put_mesh(self, mesh: LatticeMesh, session: str | None = None) -> ModelEntry:
        """Encode a LatticeMesh with the codec and store it."""
        from lattice_core.codec import encode

        return self.put_lat(encode(mesh), session)

    def entry(self, sha256: str) -> ModelEntry | None:
        """The stored model's entry, or None (also for an entry whose .lat never landed)."""
        raw = self._load_entry(sha256) if is_sha256(sha256) else None
        if raw is None:
            return None
        data = json.loads(raw)
        data["sessions"] = tuple(data.get("sessions", ()))
        return ModelEntry(**data)

    def recover(self) -> int:
        """Clean up after a crash (call at start): remove interrupted writes and entries whose
        .lat never landed, and narrow old files to 0600; returns how many files were removed."""
        removed = remove_stale_temporaries(self.root)
        for meta in self.root.glob("*/*.json"):
            if not meta.with_suffix(".lat").is_file():
                meta.unlink(missing_ok=True)
                removed += 1
        for path in self.root.glob("*/*"):
            if path.is_file() and path.stat().st_mode & 0o077:
                os.chmod(path, FILE_MODE)
        for folder in self.root.iterdir():
            if folder.is_dir():
                private_folder(folder)
        return removed

    def read(self, sha256: str) -> bytes | None:
        """The stored .lat bytes, or None if unknown."""
        if not is_sha256(sha256):
            return None
        try:
            return self._path(sha256, ".lat").read_bytes()
        except FileNotFoundError:
            return None


class RedisModelStore(ModelStore):
    """The model store in Redis, so that every process of a cluster has every model: one hash
    per model (``P:model:<sha256>``: ``lat``, ``entry``), written in one command, so the model
    and its entry appear together. Blocking calls, like the file store's (worker threads)."""

    def __init__(
        self,
        client: Any,
        prefix: str,
        *,
        max_bytes: int = 64 << 20,
        max_vertices: int = MAX_MODEL_VERTICES,
        max_faces: int = MAX_MODEL_FACES,
    ) -> None:
        self.client = client  # a synchronous redis.Redis
        self.prefix = prefix
        self.max_bytes = max_bytes
        self.max_vertices = max_vertices
        self.max_faces = max_faces

    def _key(self, sha: str) -> str:
        return f"{self.prefix}:model:{sha}"

    def _store(self, sha: str, entry: bytes, data: bytes | None) -> None:
        fields = {"entry": entry} if data is None else {"entry": entry, "lat": data}
        self.client.hset(self._key(sha), mapping=fields)

    def _load_entry(self, sha: str) -> bytes | None:
        return self.client.hget(self._key(sha), "entry")

    def read(self, sha256: str) -> bytes | None:
        return self.client.hget(self._key(sha256), "lat") if is_sha256(sha256) else None

    def recover(self) -> int:
        return 0  # one HSET per write: nothing can be half-written


def convert_dense(
    path: str | os.PathLike,
    fmt: str,
    tolerance: float | None = None,
    max_faces: int | None = None,
    best_effort: bool = False,
    *,
    progress: Callable[[str, float], None] | None = None,
) -> bytes:
    """Turn a dense triangle mesh file (STL/OBJ/PLY) into the bytes of a .lat file.

    Runs as a job (session.jobs), in a process of its own. The file is read as ``lattice
    convert`` reads it (``lattice_core.dense.read_dense``).

    Args:
        path: the uploaded file (untrusted content).
        fmt: one of DENSE_FORMATS.
        tolerance, max_faces: passed to ``lattice_core.convert.convert_with_report`` (relative
            RMS wanted, cap on the lattice's triangle count; its defaults when None).
        best_effort: keep the closest lattice when the tolerance cannot be reached (else the
            job fails saying the best it reached and why).
        progress: ``progress(stage, fraction)`` as conversion proceeds.

    Raises:
        ModelError when the file does not parse, has no triangles, has coordinates that are not
        finite or too large, the tolerance is not reached (without ``best_effort``), or the
        conversion rejects it.
    """
    from lattice_core.convert import convert_with_report
    from lattice_core.dense import read_dense
    from lattice_core.errors import LatticeMeshError

    if fmt not in DENSE_FORMATS:
        raise ModelError(f"format {fmt!r} is not one of {', '.join(DENSE_FORMATS)}")
    name = f"the uploaded {fmt.upper()} file"
    try:
        dense = read_dense(path, fmt, name=name)
        result = convert_with_report(
            dense.vertices, dense.faces, tolerance, max_faces, progress=progress
        )
    except (LatticeMeshError, ValueError) as exc:
        raise ModelError(str(exc)) from exc
    if not result.report.reached and not best_effort:
        raise ModelError(f"conversion of {name} missed its bound: {result.report.reason}")
    return result.data
