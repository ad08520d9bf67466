"""The least payload a .lat stream can have: counts that the bytes present cannot hold are refused
before any of the work they claim (docs/format.md, section 3, steps 5 and 6).

Why the bound is sound. Before each coded decision the range coder's ``range`` is at least 2^24,
and a decision narrows it by at least the factor 4096 / (4081 + 15 * 2^-12): a probability cell
never leaves 15..4081 (section 4), and truncating ``range >> 12`` adds at most 15 to the range
that is left. So every adaptive decision costs more than 1/189 bit, every direct bit costs one
bit, and each byte the coder reads widens the range by exactly 256. Counting from any point of
the stream (the range is below 2^32 and must end at 2^24 or more): ``D`` adaptive decisions and
``B`` direct bits still to come need more than ``(D / 189 + B) / 8 - 1`` more bytes. A stream
that decodes has at least the decisions :func:`header_floor` and :func:`remaining_floor` count,
so refusing streams that break :func:`check_room` never refuses a valid one; it only refuses
earlier what would fail later.

What the counts give, per element: every vertex three position residuals of at least one
decision; every face three decisions of its size; every face but the first of a component one
"not boundary" decision that opened it and at least one corner decision; at most
``vertex_count / 3`` components (each has a face of three new vertices), whose first faces bring
at most 255 vertices each, all other vertices needing a corner decision; weights one decision
per element, at least ``3 * face_count / 2`` edges; the order section its exact direct bits.
"""

from __future__ import annotations

from lattice_core.codec.errors import CodecError

#: ``DECISIONS_PER_BYTE`` adaptive decisions, or ``DECISIONS_PER_BYTE / DIRECT_BIT_DECISIONS``
#: direct bits, at most per payload byte (8 * 189: 1/189 bit is below the cost of a decision).
DECISIONS_PER_BYTE = 1512
DIRECT_BIT_DECISIONS = 189
#: Bytes of slack on top of the one byte the argument above allows (the coder's lookahead).
SLACK_BYTES = 2
_MAX_FIRST_FACE = 255  # corners of a face (a component's first face brings that many vertices)


def header_floor(
    n_vertices: int, n_faces: int, *, vertex_weights: bool, edge_weights: bool, order: bool
) -> tuple[int, int]:
    """(adaptive decisions, direct bits) that every decodable stream with these header counts and
    flags codes at least (the module docstring derives each term)."""
    components = min(n_faces, n_vertices // 3)
    later_faces = n_faces - components
    corners = max(later_faces, n_vertices - _MAX_FIRST_FACE * components)
    decisions = 3 * n_faces + later_faces + corners + 3 * n_vertices
    if vertex_weights:
        decisions += n_vertices
    if edge_weights:
        decisions += max(-(-3 * n_faces // 2), n_vertices - components)
    direct = 0
    if order:
        direct = n_vertices * _width(n_vertices) + n_faces * (_width(n_faces) + 2)
    return decisions, direct


def remaining_floor(
    n_vertices: int,
    face_sizes: list[int],
    n_edges: int,
    *,
    vertex_weights: bool,
    edge_weights: bool,
    order: bool,
) -> tuple[int, int]:
    """(adaptive decisions, direct bits) the sections after the connectivity still code at least,
    now that the faces (``face_sizes``) and the number of edges are known."""
    decisions = 3 * n_vertices
    if vertex_weights:
        decisions += n_vertices
    if edge_weights:
        decisions += n_edges
    direct = 0
    if order:
        n_faces = len(face_sizes)
        direct = n_vertices * _width(n_vertices) + n_faces * _width(n_faces)
        direct += sum((k - 1).bit_length() for k in face_sizes)
    return decisions, direct


def check_room(
    decisions: int, direct: int, available: int, *, offset: int, field: str, what: str
) -> None:
    """Raise CodecError(offset, field, ...) unless ``available`` more bytes can hold ``decisions``
    adaptive decisions and ``direct`` direct bits; the message says how many bytes they need."""
    need = decisions + DIRECT_BIT_DECISIONS * direct
    if need > DECISIONS_PER_BYTE * (available + SLACK_BYTES):
        least = -(-need // DECISIONS_PER_BYTE) - SLACK_BYTES
        raise CodecError(
            offset, field, f"{available} bytes cannot hold {what} (that needs {least} or more)"
        )


def _width(count: int) -> int:
    """Direct bits of one entry of a permutation of ``count`` elements (docs/format.md, 8)."""
    return max(1, (count - 1).bit_length())
