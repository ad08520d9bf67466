"""Validation of durable ops and ephemeral frames, driven by the op registry.

A durable op is a msgpack map with a ``type`` and the fields its :class:`~session.optype.OpType`
lists. Clients send the bare op; the server adds the *stamp* fields (:data:`STAMP_FIELDS`:
sequence number, server time, author, client id and client sequence) and, for some types,
server-derived fields (``node.add`` gets ``model_info``, playback commands get ``at``).
:func:`validate` checks either form and returns a normalised copy (floats are floats, tuples
instead of lists, defaults filled), so that the same op always produces the same scene bytes.

Every rejection raises :class:`OpRejected` with a stable ``code`` and a message naming the field
and the value, e.g. ``transform[3]=nan is not finite``. All functions here accept untrusted input.
The field readers and limits are in :mod:`session.fields` (re-exported here).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import session.optypes  # noqa: F401  (registers every op type and ephemeral kind)
from session.fields import (
    IDENTITY,
    MAX_LEAD,
    MAX_RATE,
    MIN_RATE,
    PLAY_LEAD,
    ROLES,
    SERVER_AUTHOR,
    STAMP_FIELDS,
    OpRejected,
    describe,
    field_of,
    read_float,
    read_id,
    read_int,
    wrong_type,
)
from session.optype import EPHEMERAL_KINDS, OP_TYPES

__all__ = [
    "IDENTITY",
    "MAX_LEAD",
    "MAX_RATE",
    "MIN_RATE",
    "PLAY_LEAD",
    "ROLES",
    "SERVER_AUTHOR",
    "OpRejected",
    "read_float",
    "read_id",
    "read_int",
    "validate",
    "validate_ephemeral",
]

# Keys every ephemeral frame may carry besides its kind's fields.
_EPHEMERAL_ENVELOPE = frozenset({"t", "kind", "ct"})


def validate(op: Any, *, stamped: bool) -> dict:
    """Check one durable op and return its normalised form.

    Args:
        op: a map as decoded from msgpack (untrusted).
        stamped: True for a sequenced log record (requires ``seq``, ``ts``, ``by``; ``client`` and
            ``cseq`` may be nil; server-derived fields are required), False for a client's bare op
            (any stamp or server-derived field is rejected).

    Returns:
        A new dict: ``type``, the type's fields in schema order with defaults filled, then (when
        stamped) the server-derived and stamp fields. Lists become tuples and numbers become
        floats where the schema says so, so equal ops produce equal scene bytes.

    Raises:
        OpRejected naming the field and value at fault.
    """
    if not isinstance(op, Mapping):
        raise wrong_type("op", op, "a map")
    kind = op.get("type")
    op_type = OP_TYPES.get(kind) if isinstance(kind, str) else None
    if op_type is None:
        raise OpRejected("unknown_type", f"type={describe(kind)} is not an op type")
    allowed = op_type.fields
    for key in op:
        if key == "type" or key in allowed:
            continue
        if key in STAMP_FIELDS or key in op_type.server_fields:
            if stamped:
                continue
            raise OpRejected("bad_field", f"field '{key}' is set by the server")
        raise OpRejected("unknown_field", f"{kind} has no field {describe(key)}")
    out = {"type": kind, **op_type.schema(op, stamped)}
    if stamped:
        out["seq"] = read_int(field_of(op, "seq"), "seq", 1)
        out["ts"] = read_float(field_of(op, "ts"), "ts")
        by = field_of(op, "by")
        out["by"] = by if by == SERVER_AUTHOR else read_id(by, "by")
        client = op.get("client")
        out["client"] = None if client is None else read_id(client, "client")
        cseq = op.get("cseq")
        out["cseq"] = None if cseq is None else read_int(cseq, "cseq", 1)
    return out


def validate_ephemeral(frame: Mapping) -> dict:
    """Check an ephemeral frame from a client (``t: "eph"``) and return its normalised payload
    (``kind`` and the kind's fields; docs/protocol.md section 5 lists them). Any kind may carry
    ``ct`` (the sender's clock, passed through for latency measurements; checked by the caller).
    Raises OpRejected naming the field."""
    name = frame.get("kind")
    kind = EPHEMERAL_KINDS.get(name) if isinstance(name, str) else None
    if kind is None:
        raise OpRejected("unknown_type", f"kind={describe(name)} is not an ephemeral kind")
    for key in frame:
        if key not in _EPHEMERAL_ENVELOPE and key not in kind.fields:
            raise OpRejected("unknown_field", f"ephemeral {name} has no field {describe(key)}")
    return {"kind": name, **kind.schema(frame)}
