"""The core's data errors, in a leaf module that every reader and writer may import.

:class:`LatticeMeshError` is raised for an invalid mesh or input; :class:`MeshFileError` is one
that names the file (and line or byte offset). The codec's :class:`~lattice_core.codec.CodecError`
is another subclass, kept with the codec's limits.
"""

from __future__ import annotations

import os


class LatticeMeshError(ValueError):
    """A Lattice mesh (or its input) is invalid; the message names the element at fault."""


class MeshFileError(LatticeMeshError):
    """A mesh file cannot be read or written; the message names the file, where and what."""

    def __init__(self, path: str | os.PathLike, message: str, line: int | None = None) -> None:
        self.path = str(path)
        self.line = line
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")
