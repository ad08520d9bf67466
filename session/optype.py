"""The op registry: one record per durable op type and per ephemeral kind.

Everything the server knows about an op type is in its :class:`OpType` record: the fields a
client may send and their schema, the roles allowed, the owner-only rule, the server-derived
fields and the stamp hook that fills them, the apply function, and what its commit does to
connections. Validation (:func:`session.ops.validate`), authorisation
(:func:`session.scene.authorize`), stamping (``session.room``), ``apply`` and the permission
table the server sends to clients (:func:`permissions`) are all driven from these records, so a
new op type is one record in one module of :mod:`session.optypes`.

The same holds for the ephemeral lane (:class:`EphemeralKind`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from session.fields import ROLES
from session.state import Scene

ALL_ROLES = frozenset(ROLES)
CONTENT_ROLES = frozenset({"host", "presenter", "editor", "bot"})
STAGE_ROLES = frozenset({"host", "presenter", "bot"})
HOST_ROLES = frozenset({"host"})
SERVER_ONLY: frozenset[str] = frozenset()
#: Roles that may edit or remove only what they authored, where an op type has an owner.
OWN_ONLY_ROLES = frozenset({"editor", "bot"})


@dataclass(frozen=True, slots=True)
class StampContext:
    """What a stamp hook may read: the op's server time, the default lead of a play command,
    and the server's resources (``resource("model", sha256)`` -> model counts or None)."""

    ts: float
    play_lead: float
    resource: Callable[[str, str], Mapping[str, Any] | None]


Schema = Callable[[Mapping, bool], dict]
Apply = Callable[[Scene, Mapping], Scene]
Stamp = Callable[[dict, StampContext], None]
Owner = Callable[[Scene, Mapping], "str | None"]


@dataclass(frozen=True, slots=True)
class OpType:
    """One durable op type.

    name: the ``type`` string.
    fields: the fields a client may send besides ``type``, in record order.
    schema: ``schema(op, stamped)`` -> the op's own fields, normalised (defaults filled, floats
        float, tuples for lists), raising OpRejected naming the field at fault.
    apply: ``apply(scene, record)`` -> the new scene (pure; OpRejected when the op does not fit).
    roles: the roles that may send it; empty for server-only types.
    owner: ``owner(scene, op)`` -> who authored what the op targets (None if nobody or nothing);
        with it, the roles in OWN_ONLY_ROLES may target only what they authored.
    stamp: fills server-derived fields of the record (``server_fields``) before apply.
    server_fields: fields only the server sets; refused in a client's op.
    not_on_self: the op's ``participant`` may not be its sender.
    evicts: when the op commits, the connections of its ``participant`` close (kicked).
    """

    name: str
    fields: tuple[str, ...]
    schema: Schema
    apply: Apply
    roles: frozenset[str]
    owner: Owner | None = None
    stamp: Stamp | None = None
    server_fields: frozenset[str] = frozenset()
    not_on_self: bool = False
    evicts: bool = False

    @property
    def own_only(self) -> frozenset[str]:
        """Roles limited to what they authored (empty without an owner rule)."""
        return self.roles & OWN_ONLY_ROLES if self.owner is not None else frozenset()


@dataclass(frozen=True, slots=True)
class EphemeralKind:
    """One kind of ephemeral frame (never logged, coalesced per (sender, kind, key)).

    schema: ``schema(frame)`` -> the normalised payload fields (without ``kind``).
    check: ``check(scene, payload)`` raises OpRejected when the frame does not fit the scene.
    key: the payload field that, with sender and kind, identifies frames that replace each
        other in a send queue (None: one per sender and kind).
    sticky: the room keeps each sender's newest frame of this kind (while the sender is
        online) and sends it to every connection that joins; only for kinds without a key.
    """

    name: str
    fields: tuple[str, ...]
    schema: Callable[[Mapping], dict]
    roles: frozenset[str]
    check: Callable[[Scene, dict], None] | None = None
    key: str | None = None
    sticky: bool = False


OP_TYPES: dict[str, OpType] = {}
EPHEMERAL_KINDS: dict[str, EphemeralKind] = {}


def register(*records: OpType | EphemeralKind) -> None:
    """Add op types or ephemeral kinds; a name already registered is an error."""
    for record in records:
        table: dict[str, Any] = OP_TYPES if isinstance(record, OpType) else EPHEMERAL_KINDS
        if record.name in table:
            raise ValueError(f"{record.name!r} is already registered")
        table[record.name] = record


def unregister(name: str) -> None:
    """Remove an op type or ephemeral kind (tests that register their own)."""
    OP_TYPES.pop(name, None)
    EPHEMERAL_KINDS.pop(name, None)


def permissions() -> dict:
    """The permission table sent in ``welcome``: which roles may send each op type and
    ephemeral kind, which of them only on what they authored, and which op types may not target
    their sender (docs/protocol.md, section 4)."""
    return {
        "ops": {name: sorted(t.roles) for name, t in sorted(OP_TYPES.items())},
        "eph": {name: sorted(k.roles) for name, k in sorted(EPHEMERAL_KINDS.items())},
        "own_only": {
            name: sorted(t.own_only) for name, t in sorted(OP_TYPES.items()) if t.own_only
        },
        "not_on_self": sorted(name for name, t in OP_TYPES.items() if t.not_on_self),
    }
