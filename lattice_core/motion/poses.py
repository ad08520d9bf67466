"""Reading rigid-body keyframes from text: the motion files of a jaw tracker or a simulation.

Three layouts, told apart by their columns (docs/scenes.md, "Importing motion"):

- whitespace ``.raw`` (the ArtiSynth ``jawPose.raw`` files): time, then the 16 entries of a 4x4
  pose matrix row by row, translation in mm; no header;
- CSV with a header and 17 columns: time, then the 16 matrix entries row by row;
- CSV with a header naming ``t`` (or ``time``), ``tx ty tz`` (or ``x y z``) and ``qw qx qy qz``, in
  any order: time, translation and a quaternion.

A matrix maps the model's rest coordinates to where the model is at that time. Rotations that are
not exactly orthonormal (files that print two decimals are off by up to 0.011) are replaced by the
nearest rotation, and the series says by how much at worst; quaternions are normalised likewise.

Every input is untrusted. The file's size is checked against ``max_bytes`` before it is read and
its line count against ``max_rows`` before the rows are allocated; then each row is checked, and
the first bad one is refused with a :class:`PoseFileError` naming its line: a wrong column count,
a value that is not a number or not finite, a time that does not increase, a last matrix row that
is not ``0 0 0 1``, a singular matrix, a reflection, a matrix too far from a rotation to be a
rigid pose, a zero quaternion, a translation beyond the protocol's coordinate bound.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lattice_core.errors import LatticeMeshError
from lattice_core.motion.rigid import nearest_rotation, orthonormality_error, rotation_matrices

#: Bytes of a motion file read at most (an hour of 1 kHz poses as .raw is about 550 MB: resample
#: such captures at the source, or raise the limit knowingly).
MAX_BYTES = 64 << 20
#: Keyframe rows at most (each costs 136 bytes parsed).
MAX_ROWS = 500_000
#: |R Rᵀ − I| above which a matrix is refused as not rigid (a scale, a shear, a wrong column).
MAX_ORTHONORMALITY_ERROR = 0.05
#: |det| below which a matrix is singular.
MIN_DETERMINANT = 1e-6
#: Tolerance on the last matrix row, 0 0 0 1.
LAST_ROW_TOLERANCE = 1e-6
#: Bound on translations (mm), the protocol's coordinate bound (session.fields.MAX_COORD).
MAX_TRANSLATION = 1e6
#: Lines parsed per numpy call (bounds the token lists held at once).
_CHUNK_LINES = 20_000

_TIME_NAMES = ("t", "time", "time_s", "seconds", "timestamp")
_TRANSLATION_NAMES = (("tx", "ty", "tz"), ("x", "y", "z"))
_QUATERNION_NAMES = ("qw", "qx", "qy", "qz")


class PoseFileError(LatticeMeshError):
    """A motion file cannot be read; the message names the file, the line and what is wrong."""

    def __init__(self, path: str | os.PathLike, message: str, line: int | None = None) -> None:
        self.path = str(path)
        self.line = line
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")


@dataclass(frozen=True)
class PoseSeries:
    """Rigid poses read from a file, in file order.

    times: (N,) s as in the file, strictly increasing.
    rotations: (N, 3, 3) rotations (re-orthonormalised).
    translations: (N, 3) mm.
    lines: (N,) the file line (1-based) of each row.
    layout: ``"raw"``, ``"csv-matrix"`` or ``"csv-quaternion"``.
    max_correction: largest change of a rotation entry made by re-orthonormalising (matrices)
        or largest |‖q‖ − 1| (quaternions); 0 when the input was exact.
    correction_line: the line of that largest correction (None for an empty correction).
    max_orthonormality_error: largest |R Rᵀ − I| entry of the input matrices (0 for
        quaternions).
    """

    times: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    lines: np.ndarray
    layout: str
    max_correction: float
    correction_line: int | None
    max_orthonormality_error: float

    @property
    def matrices(self) -> np.ndarray:
        """(N, 4, 4) pose matrices."""
        out = np.zeros((len(self.times), 4, 4))
        out[:, :3, :3] = self.rotations
        out[:, :3, 3] = self.translations
        out[:, 3, 3] = 1.0
        return out


def read_pose_file(
    path: str | os.PathLike, *, max_bytes: int = MAX_BYTES, max_rows: int = MAX_ROWS
) -> PoseSeries:
    """Read a motion file (layouts in the module docstring).

    Args:
        path: the file.
        max_bytes: refuse a larger file before reading it.
        max_rows: refuse a file with more lines than this before parsing them.

    Raises:
        PoseFileError naming the file and, for a bad row, its line; OSError when the file
        cannot be read.
    """
    path = Path(path)
    size = path.stat().st_size
    if size > max_bytes:
        raise PoseFileError(
            path, f"the file has {size} bytes; the limit is {max_bytes} (max_bytes)"
        )
    with open(path, "rb") as handle:
        data = handle.read(max_bytes + 1)
    if len(data) > max_bytes:  # grew while we looked
        raise PoseFileError(path, f"the file has more than {max_bytes} bytes (max_bytes)")
    if data.count(b"\n") > max_rows + 1:  # a header line, and a last line without a newline
        raise PoseFileError(path, f"the file has more than {max_rows} lines (max_rows)")
    lines = data.removeprefix(b"\xef\xbb\xbf").split(b"\n")  # a spreadsheet's BOM
    del data
    numbered = [
        (number, line.strip())
        for number, line in enumerate(lines, start=1)
        if line.strip() and not line.lstrip().startswith(b"#")
    ]
    del lines
    if not numbered:
        raise PoseFileError(path, "the file has no rows")
    comma = b"," in numbered[0][1]
    header = None if _is_numeric(numbered[0][1], comma) else numbered.pop(0)
    if not numbered:
        raise PoseFileError(path, "the file has a header and no rows")
    if header is None:
        columns = len(_split(numbered[0][1], comma))
        names = None
    else:
        names = [
            _clean(name)
            for name in header[1].decode("utf-8", "replace").split("," if comma else None)
        ]
        columns = len(names)
    layout, order = _layout(path, columns, names, header[0] if header else numbered[0][0], comma)
    values, line_numbers = _parse(path, numbered, columns, comma)
    if order is not None:
        values = values[:, order]
    return _checked(path, values, line_numbers, layout, names)


def _clean(name: str) -> str:
    """A header name without case, quotes or a unit suffix (``"tx (mm)"`` -> ``tx``)."""
    name = name.strip().strip("\"'").lower()
    return re.sub(r"\s*[\(\[].*[\)\]]\s*$", "", name).strip()


def _split(line: bytes, comma: bool) -> list[bytes]:
    return [token.strip() for token in line.split(b",")] if comma else line.split()


def _is_numeric(line: bytes, comma: bool) -> bool:
    try:
        [float(token) for token in _split(line, comma)]
    except ValueError:
        return False
    return True


def _layout(
    path: Path, columns: int, names: list[str] | None, line: int, comma: bool
) -> tuple[str, list[int] | None]:
    """The layout and, for quaternion files, the column order (time, tx, ty, tz, qw..qz)."""
    if columns == 17:
        return ("csv-matrix" if names is not None or comma else "raw"), None
    if columns == 8:
        if names is None:
            raise PoseFileError(
                path,
                "8 columns without a header: name them (t, tx, ty, tz, qw, qx, qy, qz in any "
                "order) so that the quaternion's order is known",
                line,
            )
        return "csv-quaternion", _quaternion_order(path, names, line)
    raise PoseFileError(
        path,
        f"{columns} columns; a pose file has 17 (time and a 4x4 matrix row by row) or 8 (time, "
        "translation tx ty tz, quaternion qw qx qy qz, with a header)",
        line,
    )


def _quaternion_order(path: Path, names: list[str], line: int) -> list[int]:
    def find(options: tuple[str, ...], what: str) -> int:
        for option in options:
            if option in names:
                return names.index(option)
        raise PoseFileError(
            path, f"the header {names} has no {what} column ({' or '.join(options)})", line
        )

    order = [find(_TIME_NAMES, "time")]
    translation = next(
        (group for group in _TRANSLATION_NAMES if all(n in names for n in group)), None
    )
    if translation is None:
        raise PoseFileError(
            path, f"the header {names} has no translation columns (tx ty tz, or x y z)", line
        )
    order += [names.index(n) for n in translation]
    return order + [find((n,), n) for n in _QUATERNION_NAMES]


def _parse(
    path: Path, numbered: list[tuple[int, bytes]], columns: int, comma: bool
) -> tuple[np.ndarray, np.ndarray]:
    """(rows, columns) float64 values and the line number of each row; a row with another
    column count or a token that is not a number is refused naming its line."""
    values = np.empty((len(numbered), columns))
    line_numbers = np.fromiter((n for n, _ in numbered), dtype=np.int64, count=len(numbered))
    for start in range(0, len(numbered), _CHUNK_LINES):
        chunk = numbered[start : start + _CHUNK_LINES]
        rows = [_split(line, comma) for _, line in chunk]
        for (number, _), tokens in zip(chunk, rows, strict=True):
            if len(tokens) != columns:
                raise PoseFileError(
                    path, f"{len(tokens)} columns where the file has {columns}", number
                )
        try:
            block = np.array([token for tokens in rows for token in tokens], dtype=np.float64)
        except ValueError:
            for (number, _), tokens in zip(chunk, rows, strict=True):
                for k, token in enumerate(tokens):
                    try:
                        float(token)
                    except ValueError:
                        shown = token.decode("utf-8", "replace")[:40]
                        raise PoseFileError(
                            path, f"column {k + 1} is {shown!r}, not a number", number
                        ) from None
            raise
        values[start : start + len(chunk)] = block.reshape(len(chunk), columns)
    return values, line_numbers


def _checked(
    path: Path, values: np.ndarray, lines: np.ndarray, layout: str, names: list[str] | None
) -> PoseSeries:
    """The series of parsed rows; the first row (in file order) that breaks a rule is refused."""
    times = values[:, 0]
    problems: list[tuple[np.ndarray, Callable[[int], str]]] = []  # (row mask, row -> message)

    def rule(mask: np.ndarray, message: Callable[[int], str]) -> None:
        problems.append((mask, message))

    def column(k: int) -> str:
        return f"column {k + 1}" + (f" ({names[k]})" if names is not None else "")

    finite = np.isfinite(values)
    safe = np.where(finite, values, 0.0)  # for the rules that follow; a non-finite row fails first
    rule(
        ~finite.all(axis=1),
        lambda r: (
            f"{column(int(np.argmin(finite[r])))} is {values[r, np.argmin(finite[r])]}, not finite"
        ),
    )
    later = np.zeros(len(times), dtype=bool)
    with np.errstate(invalid="ignore"):
        later[1:] = ~(times[1:] > times[:-1])
    rule(
        later,
        lambda r: (
            f"time {float(times[r])!r} is not after {float(times[r - 1])!r} (line {lines[r - 1]}); "
            "times must increase"
        ),
    )
    with np.errstate(invalid="ignore", over="ignore"):
        if layout == "csv-quaternion":
            translations = values[:, 1:4]
            quats = values[:, 4:8]
            norms = np.linalg.norm(quats, axis=1)
            rule(norms < MIN_DETERMINANT, lambda r: f"the quaternion {quats[r].tolist()} is zero")
            corrections = np.abs(norms - 1.0)
            rule(
                corrections > MAX_ORTHONORMALITY_ERROR,
                lambda r: (
                    f"the quaternion has norm {norms[r]:.4g}: more than "
                    f"{MAX_ORTHONORMALITY_ERROR} from 1, not a rotation (are its columns right?)"
                ),
            )
            matrices = None
            ortho_error = 0.0
        else:
            matrices = values[:, 1:].reshape(-1, 4, 4)
            translations = matrices[:, :3, 3]
            last = np.abs(matrices[:, 3] - (0.0, 0.0, 0.0, 1.0)).max(axis=1)
            rule(
                last > LAST_ROW_TOLERANCE,
                lambda r: f"the last matrix row is {matrices[r, 3].tolist()}, not 0 0 0 1",
            )
            rotations_in = safe[:, 1:].reshape(-1, 4, 4)[:, :3, :3]
            dets = np.linalg.det(rotations_in)
            rule(
                np.abs(dets) < MIN_DETERMINANT,
                lambda r: f"the rotation is singular (determinant {dets[r]:.3g})",
            )
            rule(
                dets <= -MIN_DETERMINANT,
                lambda r: f"the rotation is a reflection (determinant {dets[r]:.3g})",
            )
            errors = orthonormality_error(rotations_in)
            rule(
                errors > MAX_ORTHONORMALITY_ERROR,
                lambda r: (
                    f"the rotation is not rigid: |R Rᵀ − I| = {errors[r]:.3g} exceeds "
                    f"{MAX_ORTHONORMALITY_ERROR} (a scale, a shear or a misplaced column)"
                ),
            )
            ortho_error = float(errors.max())
        rule(
            np.abs(translations).max(axis=1) > MAX_TRANSLATION,
            lambda r: (
                f"the translation {translations[r].tolist()} is beyond +-{MAX_TRANSLATION:g} mm"
            ),
        )
    first = None
    for mask, message in problems:
        hits = np.flatnonzero(mask)
        if len(hits) and (first is None or hits[0] < first[0]):
            first = (int(hits[0]), message)
    if first is not None:
        row, message = first
        raise PoseFileError(path, message(row), int(lines[row]))
    if matrices is None:
        rotations = rotation_matrices(quats)
    else:
        rotations = nearest_rotation(matrices[:, :3, :3])
        corrections = np.abs(rotations - matrices[:, :3, :3]).max(axis=(1, 2))
    worst = int(np.argmax(corrections))
    return PoseSeries(
        times=times.copy(),
        rotations=rotations,
        translations=np.array(translations),
        lines=lines,
        layout=layout,
        max_correction=float(corrections[worst]),
        correction_line=int(lines[worst]) if corrections[worst] > 0 else None,
        max_orthonormality_error=ortho_error,
    )
