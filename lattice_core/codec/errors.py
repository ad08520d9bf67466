"""The codec's single error type and its hard limits."""

from __future__ import annotations

from lattice_core.errors import LatticeMeshError

#: Hard limits a decoder enforces before allocating anything (docs/format.md, "Limits").
MAX_VERTICES = 2_000_000
MAX_FACES = 4_000_000
MAX_FACE_SIZE = 255
MAX_CORNERS = 12_000_000
MAX_UNITS_BYTES = 16
MAX_METADATA_ENTRIES = 64
MAX_METADATA_KEY_BYTES = 64
MAX_METADATA_VALUE_BYTES = 1024


class CodecError(LatticeMeshError):
    """A .lat stream is malformed, truncated, corrupted or over a limit.

    Attributes:
        offset: byte offset in the stream where the problem was found.
        field: name of the field being read (as in docs/format.md).
        reason: what is wrong, with the offending value.
    """

    def __init__(self, offset: int, field: str, reason: str) -> None:
        self.offset = offset
        self.field = field
        self.reason = reason
        super().__init__(f"offset {offset}: field '{field}': {reason}")
