"""Field readers for ops and frames: each takes an untrusted value and a field name, returns the
normalised value or raises :class:`OpRejected` naming the field and the value.

Also the limits every op type shares: content sizes, and the bounds on coordinates and times
that keep a value that passes validation from blanking a model for everyone (a transform entry
of 1e200 is finite, but its determinant is not; a position of 1e308 is finite, but the frame
that shows it is empty).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from typing import Any

ROLES = ("host", "presenter", "editor", "viewer", "bot")
SERVER_AUTHOR = "@server"

# Size limits on content; the frame limit in protocol.py bounds the rest.
MAX_ID_LEN = 64
MAX_NAME_LEN = 200
MAX_TEXT_LEN = 2000
MAX_EDIT = 20_000  # control vertices or weights touched by one lattice op
MAX_KEYFRAMES = 2_000  # 2,000 poses * 8 floats * 9 bytes fits the 256 KB frame limit
MAX_POINTS = 2_000  # anchors in one incision polyline
MAX_LEAD = 60.0  # seconds: how far in the future a playback command may be scheduled
PLAY_LEAD = 0.15  # seconds: default lead of a play command, so every client can schedule it
MIN_RATE, MAX_RATE = 1.0 / 16.0, 16.0
QUATERNION_TOLERANCE = 1e-6
#: |value| bound, in model units (mm: a kilometre), of positions, cameras and every entry of a
#: transform (a scale of a million is far beyond any view); it also keeps determinants finite.
MAX_COORD = 1e6
#: Seconds: bound of track times, playback positions and schedule times relative to them
#: (about 11.6 days).
MAX_TIME = 1e6

STAMP_FIELDS = ("seq", "ts", "by", "client", "cseq")
IDENTITY = (1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)
DEFAULT_COLOR = (0.9, 0.85, 0.78)

# Ids from outside never start with "@": that prefix is reserved for the server ("@server").
_ID_RE = re.compile(r"[A-Za-z0-9_.:-][A-Za-z0-9_.:@-]{0,63}\Z")
_SHA_RE = re.compile(r"[0-9a-f]{64}\Z")


class OpRejected(ValueError):
    """An op (or ephemeral frame) is invalid or not allowed; nothing was changed.

    Attributes:
        code: stable machine-readable reason (see docs/protocol.md, "Error codes").
        message: human-readable text naming the field and value at fault.
    """

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


# -- field readers ----------------------------------------------------------------------------
# Each reader takes the op map and a field name, returns the normalised value or raises.

_MISSING = object()


def field_of(op: Mapping, field: str, default: Any = _MISSING) -> Any:
    """``op[field]``, or ``default``; OpRejected("missing_field") when absent without one."""
    value = op.get(field, _MISSING)
    if value is _MISSING:
        if default is _MISSING:
            raise OpRejected("missing_field", f"{type_of(op)} needs field '{field}'")
        return default
    return value


def type_of(op: Mapping) -> str:
    """The op's type for messages ("op" when it has none)."""
    value = op.get("type")
    return value if isinstance(value, str) else "op"


def describe(value: Any) -> str:
    """A short repr of an untrusted value for an error message."""
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def wrong_type(field: str, value: Any, expected: str) -> OpRejected:
    """The rejection of a value of the wrong type, naming field, value and type."""
    return OpRejected(
        "wrong_type", f"{field}={describe(value)} ({type(value).__name__}) is not {expected}"
    )


def read_id(value: Any, field: str) -> str:
    if not isinstance(value, str):
        raise wrong_type(field, value, "a string id")
    if not _ID_RE.match(value):
        raise OpRejected(
            "bad_value",
            f"{field}={describe(value)} is not an id (1-64 of A-Z a-z 0-9 _ . : @ -, "
            "not starting with @, which is reserved)",
        )
    return value


def read_float(value: Any, field: str, lo: float | None = None, hi: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise wrong_type(field, value, "a number")
    number = float(value)
    if not math.isfinite(number):
        raise OpRejected("not_finite", f"{field}={number} is not finite")
    if (lo is not None and number < lo) or (hi is not None and number > hi):
        raise OpRejected("out_of_range", f"{field}={number} is outside [{lo}, {hi}]")
    return number


def read_int(value: Any, field: str, lo: int, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise wrong_type(field, value, "an integer")
    if value < lo or (hi is not None and value > hi):
        top = "inf" if hi is None else hi
        raise OpRejected("out_of_range", f"{field}={value} is outside [{lo}, {top}]")
    return value


def read_bool(value: Any, field: str) -> bool:
    if not isinstance(value, bool):
        raise wrong_type(field, value, "a boolean")
    return value


def read_text(value: Any, field: str, max_len: int, *, allow_empty: bool = True) -> str:
    if not isinstance(value, str):
        raise wrong_type(field, value, "a string")
    if len(value) > max_len:
        raise OpRejected("too_long", f"{field} has {len(value)} characters; the limit is {max_len}")
    if not allow_empty and not value.strip():
        raise OpRejected("bad_value", f"{field} is empty")
    return value


def read_list(value: Any, field: str, min_len: int, max_len: int) -> list | tuple:
    if not isinstance(value, list | tuple):
        raise wrong_type(field, value, "a list")
    if not min_len <= len(value) <= max_len:
        raise OpRejected(
            "out_of_range", f"{field} has {len(value)} items; expected {min_len}..{max_len}"
        )
    return value


_NUMBER_TYPES = frozenset({float, int})


def read_floats(value: Any, field: str, n: int, lo: float | None = None, hi: float | None = None):
    """n finite numbers as a tuple of floats, each within [lo, hi] when given."""
    items = read_list(value, field, n, n)
    # Fast path for the common case (transforms at drag rate); any doubt takes the slow path,
    # which names the first offending element.
    if set(map(type, items)) <= _NUMBER_TYPES:
        try:
            out = tuple(map(float, items))
        except OverflowError:
            out = None
        if (
            out is not None
            and math.isfinite(sum(out))
            and (lo is None or min(out) >= lo)
            and (hi is None or max(out) <= hi)
        ):
            return out
    return tuple(read_float(x, f"{field}[{i}]", lo, hi) for i, x in enumerate(items))


def read_point(value: Any, field: str) -> tuple[float, float, float]:
    """3 finite floats within +-MAX_COORD (a position or a direction in model units)."""
    return read_floats(value, field, 3, -MAX_COORD, MAX_COORD)


def read_time(value: Any, field: str) -> float:
    """Seconds in [0, MAX_TIME] (a track time or a timeline position)."""
    return read_float(value, field, 0.0, MAX_TIME)


def read_transform(value: Any, field: str = "transform") -> tuple[float, ...]:
    """A row-major 4x4 affine matrix: 16 floats within +-MAX_COORD, last row 0 0 0 1,
    non-singular (|det of the 3x3| >= 1e-12; finite, since the entries are bounded)."""
    m = read_floats(value, field, 16, -MAX_COORD, MAX_COORD)
    for i, want in zip(range(12, 16), (0.0, 0.0, 0.0, 1.0), strict=True):
        if m[i] != want:
            raise OpRejected(
                "bad_value",
                f"{field}[{i}]={m[i]} must be {want} (last row of an affine transform is 0 0 0 1)",
            )
    det = (
        m[0] * (m[5] * m[10] - m[6] * m[9])
        - m[1] * (m[4] * m[10] - m[6] * m[8])
        + m[2] * (m[4] * m[9] - m[5] * m[8])
    )
    if not abs(det) >= 1e-12:  # also refuses a NaN, should a bound ever be raised
        raise OpRejected("bad_value", f"{field} is singular (determinant {det})")
    return m


def read_anchor(value: Any, field: str) -> tuple[str, int, float, float]:
    """A surface anchor (node, patch, u, v); patch is range-checked against the model in apply."""
    items = read_list(value, field, 4, 4)
    return (
        read_id(items[0], f"{field}[0]"),
        read_int(items[1], f"{field}[1]", 0),
        read_float(items[2], f"{field}[2]", 0.0, 1.0),
        read_float(items[3], f"{field}[3]", 0.0, 1.0),
    )


def read_indices(value: Any, field: str) -> tuple[int, ...]:
    items = read_list(value, field, 1, MAX_EDIT)
    out = tuple(read_int(x, f"{field}[{i}]", 0) for i, x in enumerate(items))
    if len(set(out)) != len(out):
        seen: set[int] = set()
        for i, x in enumerate(out):
            if x in seen:
                raise OpRejected("bad_value", f"{field}[{i}]={x} is repeated")
            seen.add(x)
    return out


def read_sha256(value: Any, field: str) -> str:
    if not isinstance(value, str) or not _SHA_RE.match(value):
        raise OpRejected("bad_value", f"{field}={describe(value)} is not a lowercase sha256 hex")
    return value


def read_role(value: Any, field: str = "role") -> str:
    if value not in ROLES:
        raise OpRejected("bad_value", f"{field}={describe(value)} is not one of {', '.join(ROLES)}")
    return value


def int_triple(values: Iterable) -> tuple[int, int, int]:
    """Three ints from stored or already validated data (ValueError if not three)."""
    a, b, c = values
    return int(a), int(b), int(c)


def float_triple(values: Iterable) -> tuple[float, float, float]:
    """Three floats from stored or already validated data (ValueError if not three)."""
    a, b, c = values
    return float(a), float(b), float(c)


def float_pair(values: Iterable) -> tuple[float, float]:
    """Two floats from stored or already validated data (ValueError if not two)."""
    a, b = values
    return float(a), float(b)
