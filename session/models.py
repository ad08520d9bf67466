"""Model blob store: .lat files by sha256 in the data dir, with their counts.

``DATA/models/ab/<sha256>.lat`` holds the bytes exactly as uploaded (they must decode with
``lattice_core.codec.decode``); ``<sha256>.json`` next to it holds :class:`ModelEntry`. Files are
written to a temporary name and renamed, so a crash never leaves a half-written model. All
methods block (disk, decoding): the server calls them in a worker thread.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import tempfile
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from lattice_core.mesh import LatticeMesh

DENSE_FORMATS = ("stl", "obj", "ply")
_SHA_RE = re.compile(r"[0-9a-f]{64}\Z")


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

    def counts(self) -> dict:
        """The ``model_info`` the server stamps into node.add ops."""
        return {"n_vertices": self.n_vertices, "n_edges": self.n_edges, "n_patches": self.n_patches}


class ModelError(ValueError):
    """An uploaded model is not acceptable; the message says why."""


class ConvertUnavailable(RuntimeError):
    """Dense-mesh conversion needs ``lattice_core.convert``, which is not installed/built."""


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


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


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
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.max_bytes = max_bytes
        self.max_vertices = max_vertices
        self.max_faces = max_faces

    def _path(self, sha256: str, suffix: str) -> Path:
        return self.root / sha256[:2] / f"{sha256}{suffix}"

    def put_lat(self, data: bytes) -> ModelEntry:
        """Validate (decode) and store .lat bytes; returns the entry (existing if already there).

        Raises ModelError for an empty, oversized or undecodable upload (the codec's message,
        with offset and field, is included).
        """
        from lattice_core.codec import CodecError, decode

        if not data:
            raise ModelError("upload is empty")
        if len(data) > self.max_bytes:
            raise ModelError(f"upload is {len(data)} bytes; the limit is {self.max_bytes}")
        sha = hashlib.sha256(data).hexdigest()
        known = self.entry(sha)
        if known is not None:
            return known
        try:
            mesh = decode(data, max_vertices=self.max_vertices, max_faces=self.max_faces)
        except CodecError as exc:
            raise ModelError(f"not a valid .lat file: {exc}") from exc
        entry = model_entry(mesh, sha, len(data))
        _atomic_write(self._path(sha, ".lat"), data)
        _atomic_write(self._path(sha, ".json"), json.dumps(asdict(entry)).encode())
        return entry

    def put_mesh(self, mesh: LatticeMesh) -> ModelEntry:
        """Encode a LatticeMesh with the codec and store it."""
        from lattice_core.codec import encode

        return self.put_lat(encode(mesh))

    def entry(self, sha256: str) -> ModelEntry | None:
        if not is_sha256(sha256):
            return None
        try:
            data = json.loads(self._path(sha256, ".json").read_text())
        except FileNotFoundError:
            return None
        return ModelEntry(**data)

    def path(self, sha256: str) -> Path | None:
        """Path of the stored .lat file, or None if unknown."""
        if not is_sha256(sha256):
            return None
        path = self._path(sha256, ".lat")
        return path if path.exists() else None

    def read(self, sha256: str) -> bytes | None:
        path = self.path(sha256)
        return None if path is None else path.read_bytes()


def convert_dense(
    data: bytes,
    fmt: str,
    *,
    tolerance: float | None = None,
    max_faces: int | None = None,
    progress: Callable[[str, float], None] | None = None,
) -> bytes:
    """Turn a dense triangle mesh (STL/OBJ/PLY bytes) into the bytes of a .lat file.

    Args:
        data: the file's bytes (untrusted).
        fmt: one of DENSE_FORMATS.
        tolerance, max_faces: passed to ``lattice_core.convert.convert_with_report`` (relative
            RMS wanted, cap on the lattice's triangle count; its defaults when None).
        progress: ``progress(stage, fraction)`` as conversion proceeds (called in this thread).

    Raises:
        ConvertUnavailable when ``lattice_core.convert`` cannot be imported; ModelError when the
        file does not parse or conversion rejects it.
    """
    try:
        from lattice_core.convert import convert_with_report
    except ImportError as exc:
        raise ConvertUnavailable(
            "dense mesh upload needs lattice_core.convert, which is not available in this build; "
            "upload a .lat file instead"
        ) from exc
    if fmt not in DENSE_FORMATS:
        raise ModelError(f"format {fmt!r} is not one of {', '.join(DENSE_FORMATS)}")
    import trimesh

    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=fmt, force="mesh", process=True)
        vertices = np.asarray(loaded.vertices, dtype=np.float64)
        faces = np.asarray(loaded.faces, dtype=np.int64)
    except Exception as exc:  # trimesh raises many types for bad files
        raise ModelError(f"{fmt.upper()} file does not parse: {exc}") from exc
    if len(faces) == 0:
        raise ModelError(f"{fmt.upper()} file holds no triangles")
    try:
        result = convert_with_report(vertices, faces, tolerance, max_faces, progress=progress)
    except ValueError as exc:  # LatticeMeshError included
        raise ModelError(f"conversion failed: {exc}") from exc
    return result.data
