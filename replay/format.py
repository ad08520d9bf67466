"""The .lrec recording file: a session's op log, keyframe snapshots and models in one file.

Layout (docs/format.md, "Recordings (.lrec)", is the specification):

    prelude   b"LREC", version u16 LE (1), flags u16 LE (0)
    frame*    kind u8 | length u32 LE | crc32 u32 LE | payload[length]

The CRC-32 (zlib) covers the kind byte, the length and the payload, so every record carries its
own checksum. Kinds: ``H`` header (first, exactly once), ``M`` model (a .lat blob by sha256),
``K`` keyframe (the canonical scene after a seq, zlib-compressed), ``O`` op (the record bytes
exactly as the server logged and broadcast them), ``X`` index (last: op timestamps and frame
offsets, so a reader finds its way without decoding a single op).

A reader (:meth:`Recording.from_bytes`) checks every frame's checksum. At the first problem
(truncation, a bad checksum, a frame out of place or over its size limit, no index) it stops:
everything before that point plays, and :attr:`Recording.damage` says where reading stopped and
why. Only a file whose beginning is unusable (prelude, header, or the start keyframe of a
recording that does not start at seq 0) raises :class:`RecordingError`. All of this accepts
untrusted input: every frame is size-checked before it is unpacked, every msgpack object is
unpacked within :class:`RecordingLimits`, and a keyframe's scene is inflated to at most
``scene_bytes`` and unpacked to at most ``scene_objects`` objects.
"""

from __future__ import annotations

import hashlib
import math
import re
import struct
import zlib
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, BinaryIO

import msgpack
import numpy as np

from session.scene import Scene, SceneDecodeError, encode_scene, scene_from_wire

MAGIC = b"LREC"
VERSION = 1
PRELUDE = struct.Struct("<4sHH")  # magic, version, flags (reserved, 0)
FRAME = struct.Struct("<BII")  # kind, payload length, crc32 of kind + length + payload

KIND_HEADER = 0x48  # "H"
KIND_MODEL = 0x4D  # "M"
KIND_KEYFRAME = 0x4B  # "K"
KIND_OP = 0x4F  # "O"
KIND_INDEX = 0x58  # "X"
KIND_NAMES = {
    KIND_HEADER: "header",
    KIND_MODEL: "model",
    KIND_KEYFRAME: "keyframe",
    KIND_OP: "op",
    KIND_INDEX: "index",
}

KEYFRAME_CACHE = 8  # decoded keyframe scenes kept per recording (Scene values are immutable)

_SHA_RE = re.compile(r"[0-9a-f]{64}\Z")


class RecordingError(ValueError):
    """A recording cannot be read at all, or a record in it does not apply.

    The message names the byte offset or seq and the reason, e.g. ``byte 8: header frame fails
    its checksum (stored 0x1234abcd, computed 0x0badf00d)``.
    """


@dataclass(frozen=True, slots=True)
class RecordingLimits:
    """What a reader accepts from a recording (docs/format.md, section 13.2, "Limits").

    Each field bounds the memory one part of an untrusted file can take; the defaults are the
    format's limits, which writers keep to. A server that reads uploads passes lower ones.

    scene_bytes: a keyframe's canonical scene, inflated (8 MiB: about 250,000 edited control
        vertices). The compressed scene may be at most this plus zlib's worst-case overhead.
    scene_objects: msgpack objects in that scene (4,000,000), counted as each map or array
        completes: its elements (a map entry is two) plus itself. Canonical scenes count one per
        2.75 bytes at most (rows of small-index weights), so every scene within
        ``scene_bytes`` passes; Python holds an object in 72 bytes or less, so a scene costs at
        most about ``72 * scene_objects`` bytes.
    op_bytes: one op record (1 MiB; protocol frames are at most 256 KiB), of at most
        ``op_bytes / 2`` msgpack objects.
    model_bytes: one embedded .lat model (64 MiB, the server's upload limit).
    header_bytes: the header frame (1 MiB).
    str_bytes, array_len, map_len: any msgpack string (bytes), array and map in any frame or
        scene (16 KiB, 2,000,000, 100,000).
    """

    scene_bytes: int = 8 << 20
    scene_objects: int = 4_000_000
    op_bytes: int = 1 << 20
    model_bytes: int = 64 << 20
    header_bytes: int = 1 << 20
    str_bytes: int = 16 << 10
    array_len: int = 2_000_000
    map_len: int = 100_000

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"RecordingLimits.{f.name}={value!r} must be an integer >= 1")

    @property
    def keyframe_bytes(self) -> int:
        """Largest keyframe frame payload: the compressed scene (zlib's worst case, RFC 1950
        stored blocks, is 5 bytes per 16 KiB plus 11) and the map around it."""
        return self.scene_bytes + self.scene_bytes // 1024 + 1024


DEFAULT_LIMITS = RecordingLimits()


@dataclass(frozen=True, slots=True)
class Header:
    """The header frame. ``t0`` is the server time at recording position 0; ``start_seq`` is
    the seq of the scene the recording starts from (0: the empty scene)."""

    session: str
    created: float
    meta: Mapping[str, Any]
    t0: float
    start_seq: int
    recorder: str
    keyframe_ops: int
    keyframe_seconds: float
    version: int = VERSION

    def to_wire(self) -> dict:
        return {
            "v": self.version,
            "session": self.session,
            "created": self.created,
            "meta": dict(self.meta),
            "t0": self.t0,
            "start_seq": self.start_seq,
            "recorder": self.recorder,
            "keyframe_ops": self.keyframe_ops,
            "keyframe_seconds": self.keyframe_seconds,
        }


@dataclass(frozen=True, slots=True)
class Keyframe:
    """Where a keyframe frame is: the scene after ``seq`` (recorded at server time ``ts``)."""

    seq: int
    ts: float
    hash: str  # scene_hash of the scene
    offset: int  # byte offset of the frame
    compressed: bytes = field(repr=False, compare=False)  # zlib of the canonical scene bytes


@dataclass(frozen=True, slots=True)
class Damage:
    """Where reading stopped early and why; everything before ``offset`` plays."""

    offset: int  # byte offset of the frame (or the end of file) at fault
    reason: str
    ops: int  # valid ops before it
    last_seq: int  # seq of the last valid op (start_seq if none)
    position: float  # recording position (s) of the last valid op

    def __str__(self) -> str:
        return (
            f"recording stops at byte {self.offset}: {self.reason}; it plays {self.ops} ops, "
            f"up to seq {self.last_seq} ({self.position:.3f} s)"
        )


def crc_of_frame(kind: int, payload: bytes | memoryview) -> int:
    """The CRC-32 stored in a frame: over the kind byte, the u32 length and the payload."""
    head = struct.pack("<BI", kind, len(payload))
    return zlib.crc32(payload, zlib.crc32(head))


def encode_frame(kind: int, payload: bytes) -> bytes:
    """One frame: kind, length, checksum, payload."""
    if kind not in KIND_NAMES:
        raise ValueError(f"kind=0x{kind:02x} is not a frame kind")
    return FRAME.pack(kind, len(payload), crc_of_frame(kind, payload)) + payload


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _unpack(
    data: bytes | memoryview,
    limits: RecordingLimits,
    *,
    max_bin: int = 0,
    max_array: int | None = None,
    max_map: int | None = None,
    objects: _ObjectBudget | None = None,
) -> Any:
    """msgpack within ``limits`` (and the tighter bounds given); msgpack raises ValueError for
    a length over a bound (``... exceeds max_array_len(N)``), the budget for too many objects."""
    return msgpack.unpackb(
        data,
        raw=False,
        max_str_len=limits.str_bytes,
        max_bin_len=max_bin,
        max_array_len=limits.array_len if max_array is None else max_array,
        max_map_len=limits.map_len if max_map is None else max_map,
        max_ext_len=0,
        list_hook=objects,
        object_hook=objects,
    )


def _unpack_op(data: memoryview, limits: RecordingLimits, what: str) -> Any:
    """An op record: at most ``op_bytes / 2`` objects, counted as for scenes (ops count one
    per 3 bytes at most: 20,000 indices of a lattice edit)."""
    budget = _ObjectBudget(limits.op_bytes // 2, what)
    return _unpack(data, limits, max_bin=limits.op_bytes, objects=budget)


def _why(exc: BaseException) -> str:
    """An unpacking error as text (msgpack's StackError, nesting too deep, has none)."""
    return str(exc) or f"{type(exc).__name__} (nested too deep)"


class _ObjectBudget:
    """msgpack list/object hook counting every container and its elements; raises ValueError
    past ``limit`` (every scalar is an element of some container, so all objects are counted
    as soon as their container is complete, and each container is at most array_len long)."""

    def __init__(self, limit: int, what: str) -> None:
        self.left = limit
        self.limit = limit
        self.what = what

    def __call__(self, container):
        self.left -= (2 if isinstance(container, dict) else 1) * len(container) + 1
        if self.left < 0:
            raise ValueError(f"{self.what} holds more than {self.limit} msgpack objects")
        return container


class RecordingWriter:
    """Low-level writer of frames to a binary file (the :class:`replay.recorder.Recorder` decides
    what to write and when). Writes the prelude on construction; keeps what the index needs.

    Args:
        fh: a binary file opened for writing, positioned at its start.
    """

    def __init__(self, fh: BinaryIO) -> None:
        self._fh = fh
        self.offset = 0
        self._op_ts: list[float] = []
        self._op_offsets: list[int] = []
        self._keyframes: list[list] = []
        self._models: list[list] = []
        self._first_seq: int | None = None
        self._last_seq: int | None = None
        self.closed = False
        self._write(PRELUDE.pack(MAGIC, VERSION, 0))

    def _write(self, data: bytes) -> int:
        at = self.offset
        self._fh.write(data)
        self.offset += len(data)
        return at

    def header(self, header: Header) -> None:
        if self.offset != PRELUDE.size:
            raise RuntimeError("the header must be the first frame")
        self._write(encode_frame(KIND_HEADER, _pack(header.to_wire())))

    def model(self, sha256: str, lat: bytes) -> None:
        at = self._write(encode_frame(KIND_MODEL, _pack({"sha256": sha256, "lat": lat})))
        self._models.append([sha256, at])

    def keyframe(self, seq: int, ts: float, scene: Scene) -> str:
        """Write the scene after ``seq``; returns its hash. Raises RecordingError for a scene
        over the format's ``scene_bytes`` (readers would refuse the keyframe)."""
        canonical = encode_scene(scene)
        if len(canonical) > DEFAULT_LIMITS.scene_bytes:
            raise RecordingError(
                f"the scene after seq {seq} is {len(canonical)} bytes; a keyframe holds at most "
                f"{DEFAULT_LIMITS.scene_bytes} (scene_bytes)"
            )
        digest = hashlib.sha256(canonical).hexdigest()
        payload = {"seq": seq, "ts": ts, "hash": digest, "scene": zlib.compress(canonical, 6)}
        at = self._write(encode_frame(KIND_KEYFRAME, _pack(payload)))
        self._keyframes.append([seq, ts, at])
        return digest

    def op(self, seq: int, ts: float, data: bytes) -> None:
        """Write one record's bytes as logged (``seq`` and ``ts`` are the record's own)."""
        at = self._write(encode_frame(KIND_OP, data))
        if self._first_seq is None:
            self._first_seq = seq
        self._last_seq = seq
        self._op_ts.append(ts)
        self._op_offsets.append(at)

    def index(self) -> None:
        """Write the index frame; the file is complete after it."""
        index = {
            "ops": len(self._op_ts),
            "first_seq": self._first_seq,
            "last_seq": self._last_seq,
            "op_ts": np.asarray(self._op_ts, dtype="<f8").tobytes(),
            "op_offsets": np.asarray(self._op_offsets, dtype="<u8").tobytes(),
            "keyframes": self._keyframes,
            "models": self._models,
        }
        self._write(encode_frame(KIND_INDEX, _pack(index)))
        self.closed = True

    def flush(self) -> None:
        self._fh.flush()


# -- reading ----------------------------------------------------------------------------------


class _Stop(Exception):
    """Internal: reading stops at ``offset`` for ``reason`` (becomes a Damage)."""

    def __init__(self, offset: int, reason: str) -> None:
        self.offset = offset
        self.reason = reason


def _field(obj: Mapping, name: str, kinds: type | tuple[type, ...], where: str) -> Any:
    value = obj.get(name)
    if isinstance(value, bool) or not isinstance(value, kinds):
        names = kinds.__name__ if isinstance(kinds, type) else "/".join(k.__name__ for k in kinds)
        raise ValueError(f"{where} field {name!r}={value!r:.40} is not {names}")
    return value


def _parse_header(payload: memoryview, limits: RecordingLimits) -> Header:
    obj = _unpack(payload, limits)
    if not isinstance(obj, dict):
        raise ValueError(f"header is a {type(obj).__name__}, not a map")
    version = _field(obj, "v", int, "header")
    if version != VERSION:
        raise ValueError(f"header says version {version}; this reader reads {VERSION}")
    meta = obj.get("meta")
    if not isinstance(meta, dict):
        raise ValueError(f"header field 'meta'={meta!r:.40} is not a map")
    header = Header(
        session=_field(obj, "session", str, "header"),
        created=float(_field(obj, "created", (int, float), "header")),
        meta=meta,
        t0=float(_field(obj, "t0", (int, float), "header")),
        start_seq=_field(obj, "start_seq", int, "header"),
        recorder=_field(obj, "recorder", str, "header"),
        keyframe_ops=_field(obj, "keyframe_ops", int, "header"),
        keyframe_seconds=float(_field(obj, "keyframe_seconds", (int, float), "header")),
    )
    if header.start_seq < 0:
        raise ValueError(f"header field 'start_seq'={header.start_seq} is negative")
    if not math.isfinite(header.t0):
        raise ValueError(f"header field 't0'={header.t0} is not finite")
    return header


@dataclass
class _Scan:
    """What the frame scan found before it stopped."""

    header: Header | None = None
    op_frames: list[int] = field(default_factory=list)  # frame offsets (payload at + 9)
    op_ends: list[int] = field(default_factory=list)  # payload ends
    keyframes: list[Keyframe] = field(default_factory=list)
    models: dict[str, bytes] = field(default_factory=dict)
    model_offsets: list[list] = field(default_factory=list)
    index: dict | None = None
    index_offset: int = -1
    stop: _Stop | None = None


def _scan(data: bytes, limits: RecordingLimits) -> _Scan:
    """Walk the frames, checking each checksum and size limit; stop at the first problem."""
    scan = _Scan()
    view = memoryview(data)
    end = len(data)
    pos = PRELUDE.size
    unpack_frame = FRAME.unpack_from
    crc32 = zlib.crc32
    op_frames = scan.op_frames
    op_ends = scan.op_ends
    ops_allowed = False  # after the header, and after the start keyframe if there is one
    op_limit = limits.op_bytes
    size_limits = {
        KIND_HEADER: ("header_bytes", limits.header_bytes),
        KIND_OP: ("op_bytes", limits.op_bytes),
        KIND_KEYFRAME: ("scene_bytes", limits.keyframe_bytes),
        KIND_MODEL: ("model_bytes", limits.model_bytes + 1024),
    }
    try:
        while pos < end:
            if end - pos < FRAME.size:
                raise _Stop(pos, f"truncated: {end - pos} of the {FRAME.size} frame-header bytes")
            kind, length, stored = unpack_frame(data, pos)
            start = pos + FRAME.size
            stop = start + length
            if stop > end or crc32(view[start:stop], crc32(view[pos : pos + 5])) != stored:
                raise _Stop(pos, _frame_fault(view, pos, kind, length, stored))
            if kind == KIND_OP and ops_allowed and length <= op_limit:  # the hot path
                op_frames.append(pos)
                op_ends.append(stop)
                pos = stop
                continue
            name = KIND_NAMES.get(kind, f"0x{kind:02x}")
            limit_name, limit = size_limits.get(kind, ("", length))
            if length > limit:
                raise _Stop(
                    pos,
                    f"{name} frame of {length} bytes is over the {limit}-byte limit ({limit_name})",
                )
            if scan.header is None:
                if kind != KIND_HEADER:
                    raise _Stop(pos, f"the first frame is a {name} frame, not the header")
                try:
                    scan.header = _parse_header(view[start:stop], limits)
                except (ValueError, TypeError, msgpack.UnpackException) as exc:
                    raise _Stop(pos, f"header frame is malformed: {exc}") from None
                ops_allowed = scan.header.start_seq == 0
            elif kind == KIND_OP:
                raise _Stop(pos, "op frame before the start keyframe")
            elif kind == KIND_KEYFRAME:
                scan.keyframes.append(_parse_keyframe(scan, view, pos, start, stop, limits))
                ops_allowed = True
            elif kind == KIND_MODEL:
                _read_model(scan, view, pos, start, stop, limits)
            elif kind == KIND_INDEX:
                try:  # an index holds no more entries than the frames it describes
                    index = _unpack(
                        view[start:stop],
                        limits,
                        max_bin=8 * len(op_frames),
                        max_array=max(len(scan.keyframes), len(scan.model_offsets), 3),
                        max_map=16,
                    )
                except (ValueError, TypeError, msgpack.UnpackException) as exc:
                    raise _Stop(pos, f"index frame is malformed: {exc}") from None
                scan.index, scan.index_offset = index, pos
                if stop != end:
                    raise _Stop(stop, f"{end - stop} unexpected bytes after the index")
                return scan
            elif kind == KIND_HEADER:
                raise _Stop(pos, "a second header frame")
            else:
                raise _Stop(pos, f"unknown frame kind {name}")
            pos = stop
        raise _Stop(end, "the file ends without an index (the recording was not closed)")
    except _Stop as stop_here:
        scan.stop = stop_here
    return scan


def _frame_fault(view: memoryview, pos: int, kind: int, length: int, stored: int) -> str:
    """Why the frame at ``pos`` is unusable (it is cut short or fails its checksum)."""
    name = KIND_NAMES.get(kind)
    what = f"{name} frame" if name is not None else f"frame of unknown kind 0x{kind:02x}"
    start = pos + FRAME.size
    if start + length > len(view):
        return f"truncated {what}: needs {length} bytes, {len(view) - start} left"
    computed = zlib.crc32(view[start : start + length], zlib.crc32(view[pos : pos + 5]))
    return f"{what} fails its checksum (stored 0x{stored:08x}, computed 0x{computed:08x})"


def _parse_keyframe(
    scan: _Scan, view: memoryview, pos: int, start: int, stop: int, limits: RecordingLimits
) -> Keyframe:
    try:
        obj = _unpack(view[start:stop], limits, max_bin=limits.keyframe_bytes, max_map=16)
        if not isinstance(obj, dict):
            raise ValueError("not a map")
        seq = _field(obj, "seq", int, "keyframe")
        ts = float(_field(obj, "ts", (int, float), "keyframe"))
        digest = _field(obj, "hash", str, "keyframe")
        scene = obj.get("scene")
        if not isinstance(scene, bytes):
            raise ValueError("keyframe field 'scene' is not bin")
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise _Stop(pos, f"keyframe frame is malformed: {exc}") from None
    assert scan.header is not None
    expected = scan.header.start_seq + len(scan.op_frames)
    if seq != expected:
        raise _Stop(pos, f"keyframe says seq {seq} but follows seq {expected}")
    return Keyframe(seq, ts, digest, pos, scene)


def _read_model(
    scan: _Scan, view: memoryview, pos: int, start: int, stop: int, limits: RecordingLimits
) -> None:
    try:
        obj = _unpack(view[start:stop], limits, max_bin=limits.model_bytes, max_map=16)
        sha = _field(obj, "sha256", str, "model") if isinstance(obj, dict) else None
        lat = obj.get("lat") if isinstance(obj, dict) else None
        if sha is None or not isinstance(lat, bytes):
            raise ValueError("a model frame is a map {sha256: str, lat: bin}")
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise _Stop(pos, f"model frame is malformed: {exc}") from None
    if not _SHA_RE.match(sha) or hashlib.sha256(lat).hexdigest() != sha:
        raise _Stop(pos, f"model frame {sha[:16]}...: its bytes do not hash to its sha256")
    scan.models[sha] = lat
    scan.model_offsets.append([sha, pos])


def _index_matches(scan: _Scan) -> np.ndarray | None:
    """The op timestamps from the index when it agrees with the frames; None if it does not."""
    index = scan.index
    if not isinstance(index, dict):
        return None
    n = len(scan.op_frames)
    op_ts, offsets = index.get("op_ts"), index.get("op_offsets")
    if index.get("ops") != n or not isinstance(op_ts, bytes) or not isinstance(offsets, bytes):
        return None
    if len(op_ts) != 8 * n or len(offsets) != 8 * n:
        return None
    if not np.array_equal(np.frombuffer(offsets, dtype="<u8"), np.asarray(scan.op_frames)):
        return None
    expected_keyframes = [[k.seq, k.ts, k.offset] for k in scan.keyframes]
    if index.get("keyframes") != expected_keyframes or index.get("models") != scan.model_offsets:
        return None
    assert scan.header is not None
    first = scan.header.start_seq + 1
    if n and (index.get("first_seq") != first or index.get("last_seq") != first + n - 1):
        return None
    return np.frombuffer(op_ts, dtype="<f8").astype(np.float64)


class Recording:
    """A parsed .lrec file: header, models, keyframes and ops, up to its first damage.

    Build with :meth:`read` or :meth:`from_bytes`. Ops are kept as bytes and decoded on use;
    op ``i`` (0-based) has seq ``start_seq + 1 + i`` and timestamp ``op_ts[i]``.

    Attributes:
        header: the :class:`Header`.
        models: sha256 -> .lat bytes embedded in the file.
        keyframes: :class:`Keyframe` entries in seq order.
        op_ts: (n_ops,) float64 server timestamps, non-decreasing, read-only.
        damage: where reading stopped early (None for an intact file).
        size: bytes in the file.
    """

    def __init__(
        self,
        data: bytes,
        header: Header,
        op_frames: np.ndarray,
        op_ends: np.ndarray,
        op_ts: np.ndarray,
        keyframes: list[Keyframe],
        models: dict[str, bytes],
        damage: Damage | None,
        limits: RecordingLimits = DEFAULT_LIMITS,
    ) -> None:
        self._data = data
        self.limits = limits
        self._view = memoryview(data)
        self.header = header
        # Arrays, not lists: 200,000 small int objects would slow every GC pass.
        self._op_starts = op_frames + FRAME.size
        self._op_ends = op_ends
        op_ts.flags.writeable = False
        self.op_ts = op_ts
        self.keyframes = tuple(keyframes)
        self.models = models
        self.damage = damage
        self.size = len(data)
        self._scene_cache: OrderedDict[int, Scene] = OrderedDict()
        self.keyframes_decoded = 0

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def read(cls, path: str | Path, *, limits: RecordingLimits = DEFAULT_LIMITS) -> Recording:
        """Read and check a .lrec file. Raises RecordingError (or OSError) if unusable."""
        return cls.from_bytes(Path(path).read_bytes(), limits=limits)

    @classmethod
    def from_bytes(cls, data: bytes, *, limits: RecordingLimits = DEFAULT_LIMITS) -> Recording:
        """Parse a recording (untrusted input). Raises RecordingError if its beginning is
        unusable; later damage is reported in :attr:`damage` and the rest plays.

        ``limits`` bounds what any part of the file may make the reader allocate, here and
        later (:meth:`op`, :meth:`keyframe_scene`); a frame over them is damage, a keyframe
        scene over them raises RecordingError when it is used."""
        if not isinstance(data, bytes | bytearray | memoryview):
            raise RecordingError(f"expected bytes, got {type(data).__name__}")
        data = bytes(data)
        if len(data) < PRELUDE.size:
            raise RecordingError(
                f"file is {len(data)} bytes; a .lrec file starts with an {PRELUDE.size}-byte "
                "prelude"
            )
        magic, version, flags = PRELUDE.unpack_from(data)
        if magic != MAGIC:
            raise RecordingError(f"not a .lrec file: it starts with {magic!r}, not {MAGIC!r}")
        if version != VERSION:
            raise RecordingError(
                f"byte 4: format version {version}; this reader reads version {VERSION}"
            )
        if flags != 0:
            raise RecordingError(f"byte 6: reserved flags 0x{flags:04x} are set")
        scan = _scan(data, limits)
        if scan.header is None:
            stop = scan.stop
            assert stop is not None
            raise RecordingError(f"byte {stop.offset}: no usable header ({stop.reason})")
        header = scan.header
        if header.start_seq and not scan.keyframes:
            stop = scan.stop
            why = f" ({stop.reason} at byte {stop.offset})" if stop is not None else ""
            raise RecordingError(
                f"the recording starts at seq {header.start_seq} and its start keyframe is "
                f"missing or damaged{why}"
            )
        op_ts = _index_matches(scan) if scan.stop is None else None
        stop = scan.stop
        if op_ts is None:
            if stop is None:  # an index that does not describe this file
                stop = _Stop(scan.index_offset, "the index does not match the frames")
            op_ts, stop = _timestamps_from_ops(data, scan, stop, limits)
        n = len(op_ts)
        damage = None
        if stop is not None:
            last = header.start_seq + n
            position = float(op_ts[-1] - header.t0) if n else 0.0
            damage = Damage(stop.offset, stop.reason, n, last, position)
        frames = np.asarray(scan.op_frames[:n], dtype=np.int64)
        ends = np.asarray(scan.op_ends[:n], dtype=np.int64)
        return cls(data, header, frames, ends, op_ts, scan.keyframes, scan.models, damage, limits)

    # -- contents -------------------------------------------------------------------------------
    @property
    def data(self) -> bytes:
        """The file's bytes (all of them, damaged part included)."""
        return self._data

    @property
    def n_ops(self) -> int:
        return len(self.op_ts)

    @property
    def start_seq(self) -> int:
        return self.header.start_seq

    @property
    def last_seq(self) -> int:
        """Seq of the last op (start_seq when there are none)."""
        return self.header.start_seq + self.n_ops

    @property
    def t0(self) -> float:
        return self.header.t0

    @property
    def duration(self) -> float:
        """Recording position (s) of the last op; 0 without ops."""
        return float(self.op_ts[-1] - self.header.t0) if self.n_ops else 0.0

    def op_bytes(self, i: int) -> bytes:
        """The logged record bytes of op ``i`` (0-based)."""
        return self._data[int(self._op_starts[i]) : int(self._op_ends[i])]

    def op(self, i: int) -> dict:
        """Op ``i`` decoded (a record map, §4.1 of docs/protocol.md). Raises RecordingError if it
        is not a map with the expected seq."""
        start, stop = int(self._op_starts[i]), int(self._op_ends[i])
        expected = self.header.start_seq + 1 + i
        try:
            record = _unpack_op(self._view[start:stop], self.limits, f"op seq {expected}")
        except (ValueError, TypeError, msgpack.UnpackException) as exc:
            raise RecordingError(
                f"op seq {expected} (byte {start}) is not msgpack within limits: {_why(exc)}"
            ) from exc
        if not isinstance(record, dict) or record.get("seq") != expected:
            got = record.get("seq") if isinstance(record, dict) else type(record).__name__
            raise RecordingError(f"op at byte {start} has seq {got!r}, expected {expected}")
        return record

    def keyframe_scene(self, keyframe: Keyframe) -> Scene:
        """The scene of a keyframe (decompressed, hash-checked, cached). Raises RecordingError."""
        cached = self._scene_cache.get(keyframe.offset)
        if cached is not None:
            self._scene_cache.move_to_end(keyframe.offset)
            return cached
        where = f"keyframe seq {keyframe.seq} (byte {keyframe.offset})"
        limit = self.limits.scene_bytes
        try:  # one byte more than allowed tells an oversized scene from one that fits exactly
            inflater = zlib.decompressobj()
            canonical = inflater.decompress(keyframe.compressed, limit + 1)
        except zlib.error as exc:
            raise RecordingError(f"{where}: the scene does not decompress: {exc}") from exc
        if len(canonical) > limit:
            raise RecordingError(
                f"{where}: the scene inflates to more than {limit} bytes (scene_bytes)"
            )
        if not inflater.eof:
            raise RecordingError(f"{where}: the compressed scene is cut short")
        if inflater.unused_data:
            raise RecordingError(
                f"{where}: {len(inflater.unused_data)} bytes follow the compressed scene"
            )
        digest = hashlib.sha256(canonical).hexdigest()
        if digest != keyframe.hash:
            raise RecordingError(f"{where}: the scene hashes to {digest}, not {keyframe.hash}")
        budget = _ObjectBudget(self.limits.scene_objects, "the scene")
        try:
            wire = _unpack(canonical, self.limits, objects=budget)
        except (ValueError, TypeError, msgpack.UnpackException) as exc:
            raise RecordingError(
                f"{where}: the scene is over a limit or malformed: {_why(exc)}"
            ) from exc
        del canonical
        try:
            scene = scene_from_wire(wire)
        except (SceneDecodeError, ValueError, TypeError) as exc:
            raise RecordingError(f"{where}: the scene is malformed: {exc}") from exc
        self.keyframes_decoded += 1
        self._scene_cache[keyframe.offset] = scene
        if len(self._scene_cache) > KEYFRAME_CACHE:
            self._scene_cache.popitem(last=False)
        return scene

    def keyframe_before(self, seq: int) -> Keyframe | None:
        """The last keyframe at or before ``seq`` (None if there is none)."""
        best = None
        lo, hi = 0, len(self.keyframes)
        while lo < hi:  # keyframes are in seq order
            mid = (lo + hi) // 2
            if self.keyframes[mid].seq <= seq:
                best = self.keyframes[mid]
                lo = mid + 1
            else:
                hi = mid
        return best


def _timestamps_from_ops(
    data: bytes, scan: _Scan, stop: _Stop | None, limits: RecordingLimits
) -> tuple[np.ndarray, _Stop | None]:
    """Op timestamps read from the records themselves (no usable index): each op must be a map
    with the next seq and a non-decreasing finite ts; reading stops at the first that is not."""
    assert scan.header is not None
    view = memoryview(data)
    ts: list[float] = []
    previous = -math.inf
    seq = scan.header.start_seq
    for frame, stop_at in zip(scan.op_frames, scan.op_ends, strict=True):
        start = frame + FRAME.size
        seq += 1
        try:
            record = _unpack_op(view[start:stop_at], limits, f"op seq {seq}")
        except (ValueError, TypeError, msgpack.UnpackException) as exc:
            return _cut(scan, ts, frame, f"op frame is not msgpack within limits: {_why(exc)}")
        if not isinstance(record, dict) or record.get("seq") != seq:
            got = record.get("seq") if isinstance(record, dict) else type(record).__name__
            return _cut(scan, ts, frame, f"op has seq {got!r}, expected {seq}")
        value = record.get("ts")
        if isinstance(value, bool) or not isinstance(value, int | float):
            return _cut(scan, ts, frame, f"op seq {seq} has ts={value!r:.40}, not a number")
        value = float(value)
        if not math.isfinite(value) or value < previous:
            return _cut(scan, ts, frame, f"op seq {seq} has ts={value}, before the previous op")
        ts.append(value)
        previous = value
    return np.asarray(ts, dtype=np.float64), stop


def _cut(scan: _Scan, ts: list[float], frame: int, reason: str) -> tuple[np.ndarray, _Stop]:
    """Stop at an op that is unusable: drop the frames from it on."""
    scan.keyframes = [k for k in scan.keyframes if k.offset < frame]
    return np.asarray(ts, dtype=np.float64), _Stop(frame, reason)
