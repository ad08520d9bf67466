"""The .lat codec: compact, versioned binary files for Lattice meshes (docs/format.md).

``encode(mesh, ...) -> bytes`` and ``decode(data) -> LatticeMesh`` are the entry points;
``save``/``load_lat`` wrap them for files. Every decoding failure is a :class:`CodecError`.
"""

from lattice_core.codec.errors import (
    MAX_CORNERS,
    MAX_FACE_SIZE,
    MAX_FACES,
    MAX_METADATA_ENTRIES,
    MAX_METADATA_KEY_BYTES,
    MAX_METADATA_VALUE_BYTES,
    MAX_UNITS_BYTES,
    MAX_VERTICES,
    CodecError,
)
from lattice_core.codec.lat import (
    DEFAULT_POSITION_BITS,
    MAGIC,
    VERSION,
    DecodeInfo,
    canonical_order,
    decode,
    decode_with_info,
    encode,
    load_lat,
    position_error,
    save,
)

__all__ = [
    "DEFAULT_POSITION_BITS",
    "MAGIC",
    "MAX_CORNERS",
    "MAX_FACES",
    "MAX_FACE_SIZE",
    "MAX_METADATA_ENTRIES",
    "MAX_METADATA_KEY_BYTES",
    "MAX_METADATA_VALUE_BYTES",
    "MAX_UNITS_BYTES",
    "MAX_VERTICES",
    "VERSION",
    "CodecError",
    "DecodeInfo",
    "canonical_order",
    "decode",
    "decode_with_info",
    "encode",
    "load_lat",
    "position_error",
    "save",
]
