"""The pure function that applies one op to a scene, and who may send which op.

:func:`apply` is deterministic and never reads a clock: time comes from the op's server stamp
(``ts``, and ``at`` for playback). What each op type does is in its record
(:mod:`session.optypes`); the scene value and its canonical encoding are in :mod:`session.state`
(re-exported here). Time-dependent views (playback position, animated poses) are in
:mod:`session.timeline`.
"""

from __future__ import annotations

from collections.abc import Mapping

from session.fields import OpRejected
from session.ops import validate
from session.optype import OP_TYPES
from session.state import (
    EMPTY_SCENE,
    SCENE_VERSION,
    Annotation,
    ChatMessage,
    Incision,
    ModelInfo,
    Node,
    Participant,
    Playback,
    Scene,
    SceneDecodeError,
    Segment,
    Track,
    encode_scene,
    role_of,
    scene_from_wire,
    scene_hash,
    scene_to_wire,
)

__all__ = [
    "EMPTY_SCENE",
    "SCENE_VERSION",
    "Annotation",
    "ChatMessage",
    "Incision",
    "ModelInfo",
    "Node",
    "Participant",
    "Playback",
    "Scene",
    "SceneDecodeError",
    "Segment",
    "Track",
    "apply",
    "apply_validated",
    "authorize",
    "encode_scene",
    "role_of",
    "scene_from_wire",
    "scene_hash",
    "scene_to_wire",
]


def apply(scene: Scene, op: Mapping) -> Scene:
    """Return the scene after one stamped op; the input scene is not modified.

    Args:
        scene: the current scene.
        op: a sequenced log record (type, fields, and the stamp ``seq``, ``ts``, ``by``,
            ``client``, ``cseq``), untrusted: it is validated with ``ops.validate(stamped=True)``.

    Raises:
        OpRejected (code and message naming the field and value) when the op is malformed or
        does not fit the scene (unknown node, patch out of range, duplicate id, limit reached).
        Nothing is changed in that case.
    """
    return apply_validated(scene, validate(op, stamped=True))


def apply_validated(scene: Scene, op: Mapping) -> Scene:
    """:func:`apply` for an op already normalised by ``ops.validate(stamped=True)``."""
    return OP_TYPES[op["type"]].apply(scene, op)


def authorize(scene: Scene, participant: str, op: Mapping) -> None:
    """Raise OpRejected("forbidden", ...) unless ``participant`` may send ``op`` now.

    The role comes from the scene, so a grant, revoke or kick takes effect on the next op; a
    participant the scene does not know, or kicked, may send nothing. The op type's record says
    which roles may send it, which of them only on what they authored, and whether it may target
    the sender. ``op`` is a validated bare op. The server's own ops are not authorised here:
    they never come from outside.
    """
    role = role_of(scene, participant)
    kind = op["type"]
    if role is None:
        raise OpRejected("forbidden", f"participant {participant!r} is not in this session")
    op_type = OP_TYPES[kind]
    if role not in op_type.roles:
        raise OpRejected("forbidden", f"role {role} may not send {kind}")
    if role in op_type.own_only:
        assert op_type.owner is not None
        owner = op_type.owner(scene, op)
        if owner is not None and owner != participant:
            raise OpRejected(
                "forbidden", f"role {role} may only change its own {kind.split('.')[0]}s"
            )
    if op_type.not_on_self and op["participant"] == participant:
        raise OpRejected("forbidden", f"{kind} may not target yourself")
