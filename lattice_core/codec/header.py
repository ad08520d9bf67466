"""Byte-level reading and writing of the .lat header fields (varints, floats, metadata)."""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping

from lattice_core.codec.errors import (
    MAX_METADATA_ENTRIES,
    MAX_METADATA_KEY_BYTES,
    MAX_METADATA_VALUE_BYTES,
    CodecError,
)

MetadataValue = str | int | float
META_STR, META_INT, META_FLOAT = 0, 1, 2
_INT_MIN, _INT_MAX = -(1 << 63), (1 << 63) - 1


def write_varint(out: bytearray, n: int) -> None:
    """Unsigned LEB128: 7 bits per byte, least significant first, high bit = more follows."""
    while True:
        byte = n & 0x7F
        n >>= 7
        if n:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return


def _zigzag(n: int) -> int:
    return (n << 1) ^ (n >> 63)


def _unzigzag(z: int) -> int:
    return (z >> 1) ^ -(z & 1)


def check_metadata(
    metadata: Mapping[str, MetadataValue] | None,
) -> list[tuple[bytes, MetadataValue]]:
    """Validate a metadata map; returns (UTF-8 key, value) pairs sorted by key bytes.

    Raises ValueError naming the entry at fault.
    """
    if metadata is None:
        return []
    if not isinstance(metadata, Mapping):
        raise ValueError(f"metadata must be a mapping, got {type(metadata).__name__}")
    if len(metadata) > MAX_METADATA_ENTRIES:
        raise ValueError(f"metadata has {len(metadata)} entries; limit {MAX_METADATA_ENTRIES}")
    items = []
    for key, value in metadata.items():
        if not isinstance(key, str):
            raise ValueError(f"metadata key {key!r} is not a str")
        raw = key.encode("utf-8")
        if not 1 <= len(raw) <= MAX_METADATA_KEY_BYTES:
            raise ValueError(
                f"metadata key {key!r} is {len(raw)} UTF-8 bytes; need 1..{MAX_METADATA_KEY_BYTES}"
            )
        if isinstance(value, bool) or not isinstance(value, str | int | float):
            raise ValueError(
                f"metadata[{key!r}]={value!r} (type={type(value).__name__}) "
                "is not str, int or float"
            )
        if isinstance(value, str) and len(value.encode("utf-8")) > MAX_METADATA_VALUE_BYTES:
            raise ValueError(
                f"metadata[{key!r}] is {len(value.encode('utf-8'))} UTF-8 bytes; "
                f"limit {MAX_METADATA_VALUE_BYTES}"
            )
        if isinstance(value, int) and not _INT_MIN <= value <= _INT_MAX:
            raise ValueError(f"metadata[{key!r}]={value} does not fit in a signed 64-bit integer")
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"metadata[{key!r}]={value} is not finite")
        items.append((raw, value))
    return sorted(items)


def write_metadata(out: bytearray, items: list[tuple[bytes, MetadataValue]]) -> None:
    out.append(len(items))
    for raw, value in items:
        out.append(len(raw))
        out += raw
        if isinstance(value, str):
            data = value.encode("utf-8")
            out.append(META_STR)
            write_varint(out, len(data))
            out += data
        elif isinstance(value, int):
            out.append(META_INT)
            write_varint(out, _zigzag(value))
        else:
            out.append(META_FLOAT)
            out += struct.pack("<d", value)


class Reader:
    """Bounds-checked cursor over the stream; every failure is a CodecError at the cursor."""

    def __init__(self, data: bytes, end: int) -> None:
        self.data = data
        self.pos = 0
        self.end = end

    def fail(self, field: str, reason: str, offset: int | None = None) -> CodecError:
        return CodecError(self.pos if offset is None else offset, field, reason)

    def take(self, n: int, field: str) -> bytes:
        if n > self.end - self.pos:
            raise self.fail(field, f"needs {n} bytes, only {max(self.end - self.pos, 0)} left")
        chunk = self.data[self.pos : self.pos + n]
        self.pos += n
        return chunk

    def u8(self, field: str) -> int:
        return self.take(1, field)[0]

    def varint(self, field: str, limit: int, minimum: int = 0) -> int:
        start, value, shift = self.pos, 0, 0
        while True:
            byte = self.u8(field)
            value |= (byte & 0x7F) << shift
            shift += 7
            if not byte & 0x80:
                break
            if shift >= 70:
                raise self.fail(field, "varint longer than 10 bytes", start)
        if shift > 7 and byte == 0:
            raise self.fail(field, "varint has a redundant trailing zero byte", start)
        if value > limit:
            raise self.fail(field, f"{value} exceeds limit {limit}", start)
        if value < minimum:
            raise self.fail(field, f"{value} is below minimum {minimum}", start)
        return value

    def floats(self, count: int, wide: bool, field: str) -> tuple[float, ...]:
        fmt = f"<{count}{'d' if wide else 'f'}"
        return struct.unpack(fmt, self.take(struct.calcsize(fmt), field))

    def utf8(self, n: int, field: str) -> str:
        start = self.pos
        raw = self.take(n, field)
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise self.fail(field, f"not valid UTF-8 ({exc.reason})", start) from None

    def metadata(self) -> dict[str, MetadataValue]:
        start = self.pos
        count = self.u8("metadata_count")
        if not 1 <= count <= MAX_METADATA_ENTRIES:
            raise self.fail("metadata_count", f"{count} outside 1..{MAX_METADATA_ENTRIES}", start)
        out: dict[str, MetadataValue] = {}
        previous = b""
        for index in range(count):
            key_start = self.pos
            n = self.u8(f"metadata[{index}].key_length")
            if not 1 <= n <= MAX_METADATA_KEY_BYTES:
                raise self.fail(
                    f"metadata[{index}].key_length",
                    f"{n} outside 1..{MAX_METADATA_KEY_BYTES}",
                    key_start,
                )
            raw_start = self.pos
            key = self.utf8(n, f"metadata[{index}].key")
            raw = key.encode("utf-8")
            if raw <= previous:
                raise self.fail(
                    f"metadata[{index}].key",
                    f"{key!r} is not after {previous.decode('utf-8')!r} "
                    "(keys must be sorted and unique)",
                    raw_start,
                )
            previous = raw
            kind_start = self.pos
            kind = self.u8(f"metadata[{key}].type")
            if kind == META_STR:
                length = self.varint(f"metadata[{key}].length", MAX_METADATA_VALUE_BYTES)
                out[key] = self.utf8(length, f"metadata[{key}].value")
            elif kind == META_INT:
                out[key] = _unzigzag(self.varint(f"metadata[{key}].value", (1 << 64) - 1))
            elif kind == META_FLOAT:
                value = self.floats(1, True, f"metadata[{key}].value")[0]
                if not math.isfinite(value):
                    raise self.fail(
                        f"metadata[{key}].value", f"{value} is not finite", kind_start + 1
                    )
                out[key] = value
            else:
                raise self.fail(f"metadata[{key}].type", f"unknown type {kind}", kind_start)
        return out
