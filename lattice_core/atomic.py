"""One way to write a file so that a crash never leaves a partial one: :func:`atomic_write`.

The bytes go to a fresh temporary name in the target's folder (same file system, so the rename
is atomic), are fsynced, and the temporary file is renamed over the target; then the folder is
fsynced so the rename itself survives a power cut. A reader sees the old file or the new one,
never a mix, and a failure removes the temporary file.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

#: Prefix of temporary files; :func:`remove_stale_temporaries` cleans them after a crash.
TEMP_PREFIX = ".tmp-"


def atomic_write(
    path: str | os.PathLike,
    data: bytes | Callable[[BinaryIO], object],
    *,
    mode: int | None = None,
) -> Path:
    """Write ``data`` to ``path`` atomically and durably; returns the path.

    Args:
        path: the target file; its folder must exist.
        data: the bytes, or a function that writes them to the binary file handle it is given
            (for writers that stream).
        mode: permission bits of the new file, applied whatever the umask (e.g. 0o600 for
            patient data); None gives the mode the umask gives (0o666 & ~umask), as ``open``.

    Raises:
        OSError when the file cannot be written; whatever ``data`` raises. The target is left
        as it was in either case.
    """
    path = Path(path)
    tmp = path.with_name(f"{TEMP_PREFIX}{path.name}.{secrets.token_hex(6)}")
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
    fd = os.open(tmp, flags, 0o666 if mode is None else mode)
    try:
        if mode is not None:
            os.fchmod(fd, mode)  # the umask may have cleared bits the caller asked for
        with os.fdopen(fd, "wb") as handle:
            if isinstance(data, bytes | bytearray | memoryview):
                handle.write(data)
            else:
                data(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_folder(path.parent)
    return path


def fsync_folder(folder: str | os.PathLike) -> None:
    """fsync a folder, so that entries created or renamed in it are durable (POSIX only)."""
    with contextlib.suppress(OSError):  # not supported on every platform or file system
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def remove_stale_temporaries(folder: str | os.PathLike) -> int:
    """Delete the temporary files that writes interrupted by a crash left under ``folder``
    (recursively); returns how many. Call it at start-up, before any write is in flight."""
    removed = 0
    root = Path(folder)
    if not root.is_dir():
        return 0
    for tmp in root.rglob(f"{TEMP_PREFIX}*"):
        if tmp.is_file():
            tmp.unlink(missing_ok=True)
            removed += 1
    return removed
