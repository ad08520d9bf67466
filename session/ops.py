"""Operation schemas: validation of durable ops and ephemeral frames, roles and permissions.

A durable op is a msgpack map with a ``type`` and the fields listed in :data:`OP_FIELDS`. Clients
send the bare op; the server adds the *stamp* fields (:data:`STAMP_FIELDS`: sequence number,
server time, author, client id and client sequence) and, for some types, server-derived fields
(``node.add`` gets ``model_info``, playback commands get ``at``). :func:`validate` checks either
form and returns a normalised copy (floats are floats, tuples instead of lists, defaults filled),
so that the same op always produces the same scene bytes.

Every rejection raises :class:`OpRejected` with a stable ``code`` and a message naming the field
and the value, e.g. ``transform[3]=nan is not finite``. All functions here accept untrusted input.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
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

STAMP_FIELDS = ("seq", "ts", "by", "client", "cseq")
IDENTITY = (1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)
DEFAULT_COLOR = (0.9, 0.85, 0.78)

_ID_RE = re.compile(r"[A-Za-z0-9_.:@-]{1,64}\Z")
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


def _get(op: Mapping, field: str, default: Any = _MISSING) -> Any:
    value = op.get(field, _MISSING)
    if value is _MISSING:
        if default is _MISSING:
            raise OpRejected("missing_field", f"{_type_of(op)} needs field '{field}'")
        return default
    return value


def _type_of(op: Mapping) -> str:
    value = op.get("type")
    return value if isinstance(value, str) else "op"


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _wrong(field: str, value: Any, expected: str) -> OpRejected:
    return OpRejected(
        "wrong_type", f"{field}={_describe(value)} ({type(value).__name__}) is not {expected}"
    )


def read_id(value: Any, field: str) -> str:
    if not isinstance(value, str):
        raise _wrong(field, value, "a string id")
    if not _ID_RE.match(value):
        raise OpRejected(
            "bad_value", f"{field}={_describe(value)} is not an id (1-64 of A-Z a-z 0-9 _ . : @ -)"
        )
    return value


def read_float(value: Any, field: str, lo: float | None = None, hi: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _wrong(field, value, "a number")
    number = float(value)
    if not math.isfinite(number):
        raise OpRejected("not_finite", f"{field}={number} is not finite")
    if (lo is not None and number < lo) or (hi is not None and number > hi):
        raise OpRejected("out_of_range", f"{field}={number} is outside [{lo}, {hi}]")
    return number


def read_int(value: Any, field: str, lo: int, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _wrong(field, value, "an integer")
    if value < lo or (hi is not None and value > hi):
        top = "inf" if hi is None else hi
        raise OpRejected("out_of_range", f"{field}={value} is outside [{lo}, {top}]")
    return value


def read_bool(value: Any, field: str) -> bool:
    if not isinstance(value, bool):
        raise _wrong(field, value, "a boolean")
    return value


def read_text(value: Any, field: str, max_len: int, *, allow_empty: bool = True) -> str:
    if not isinstance(value, str):
        raise _wrong(field, value, "a string")
    if len(value) > max_len:
        raise OpRejected("too_long", f"{field} has {len(value)} characters; the limit is {max_len}")
    if not allow_empty and not value.strip():
        raise OpRejected("bad_value", f"{field} is empty")
    return value


def read_list(value: Any, field: str, min_len: int, max_len: int) -> list | tuple:
    if not isinstance(value, list | tuple):
        raise _wrong(field, value, "a list")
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


def read_transform(value: Any, field: str = "transform") -> tuple[float, ...]:
    """A row-major 4x4 affine matrix: 16 finite floats, last row 0 0 0 1, non-singular."""
    m = read_floats(value, field, 16)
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
    if abs(det) < 1e-12:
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


def _read_at(op: Mapping, stamped: bool) -> dict:
    """Optional schedule time of a playback command; the server always fills it in."""
    at = op.get("at")
    if at is None:
        if stamped:
            raise OpRejected("missing_field", f"{_type_of(op)} needs field 'at' (server-stamped)")
        return {}
    return {"at": read_float(at, "at")}


# -- per-type schemas -------------------------------------------------------------------------
# Each returns the op's own fields, normalised; the stamp is handled by validate().


def _node_add(op: Mapping, stamped: bool) -> dict:
    model = _get(op, "model")
    if not isinstance(model, str) or not _SHA_RE.match(model):
        raise OpRejected("bad_value", f"model={_describe(model)} is not a lowercase sha256 hex")
    parent = op.get("parent")
    out = {
        "node": read_id(_get(op, "node"), "node"),
        "model": model,
        "name": read_text(op.get("name", ""), "name", MAX_NAME_LEN),
        "transform": read_transform(op.get("transform", IDENTITY)),
        "opacity": read_float(op.get("opacity", 1.0), "opacity", 0.0, 1.0),
        "visible": read_bool(op.get("visible", True), "visible"),
        "color": read_floats(op.get("color", DEFAULT_COLOR), "color", 3, 0.0, 1.0),
        "parent": None if parent is None else read_id(parent, "parent"),
    }
    if stamped:
        info = _get(op, "model_info")
        if not isinstance(info, Mapping):
            raise _wrong("model_info", info, "a map")
        out["model_info"] = {
            "n_vertices": read_int(_get(info, "n_vertices"), "model_info.n_vertices", 1),
            "n_edges": read_int(_get(info, "n_edges"), "model_info.n_edges", 1),
            "n_patches": read_int(_get(info, "n_patches"), "model_info.n_patches", 1),
        }
    return out


def _node_only(op: Mapping, stamped: bool) -> dict:
    return {"node": read_id(_get(op, "node"), "node")}


def _node_transform(op: Mapping, stamped: bool) -> dict:
    return {
        "node": read_id(_get(op, "node"), "node"),
        "transform": read_transform(_get(op, "transform")),
    }


def _node_opacity(op: Mapping, stamped: bool) -> dict:
    return {
        "node": read_id(_get(op, "node"), "node"),
        "opacity": read_float(_get(op, "opacity"), "opacity", 0.0, 1.0),
    }


def _node_visibility(op: Mapping, stamped: bool) -> dict:
    return {
        "node": read_id(_get(op, "node"), "node"),
        "visible": read_bool(_get(op, "visible"), "visible"),
    }


def _node_color(op: Mapping, stamped: bool) -> dict:
    return {
        "node": read_id(_get(op, "node"), "node"),
        "color": read_floats(_get(op, "color"), "color", 3, 0.0, 1.0),
    }


def _lattice_move(op: Mapping, stamped: bool) -> dict:
    indices = read_indices(_get(op, "indices"), "indices")
    positions = read_list(_get(op, "positions"), "positions", len(indices), len(indices))
    return {
        "node": read_id(_get(op, "node"), "node"),
        "indices": indices,
        "positions": tuple(read_floats(p, f"positions[{i}]", 3) for i, p in enumerate(positions)),
    }


def _lattice_weights(op: Mapping, stamped: bool) -> dict:
    target = _get(op, "target")
    if target not in ("vertex", "edge"):
        raise OpRejected("bad_value", f"target={_describe(target)} is not 'vertex' or 'edge'")
    indices = read_indices(_get(op, "indices"), "indices")
    weights = read_list(_get(op, "weights"), "weights", len(indices), len(indices))
    return {
        "node": read_id(_get(op, "node"), "node"),
        "target": target,
        "indices": indices,
        "weights": tuple(read_float(w, f"weights[{i}]", 0.0, 1.0) for i, w in enumerate(weights)),
    }


def _track_add(op: Mapping, stamped: bool) -> dict:
    times = read_list(_get(op, "times"), "times", 1, MAX_KEYFRAMES)
    times_out = tuple(read_float(t, f"times[{i}]", 0.0) for i, t in enumerate(times))
    for i in range(1, len(times_out)):
        if times_out[i] <= times_out[i - 1]:
            raise OpRejected(
                "bad_value",
                f"times[{i}]={times_out[i]} is not after times[{i - 1}]={times_out[i - 1]}",
            )
    poses = read_list(_get(op, "poses"), "poses", len(times_out), len(times_out))
    poses_out = []
    for i, pose in enumerate(poses):
        p = read_floats(pose, f"poses[{i}]", 7)
        norm = math.sqrt(p[3] * p[3] + p[4] * p[4] + p[5] * p[5] + p[6] * p[6])
        if abs(norm - 1.0) > QUATERNION_TOLERANCE:
            raise OpRejected(
                "bad_value", f"poses[{i}] quaternion has norm {norm}; rigid poses need a unit one"
            )
        poses_out.append(p)
    return {
        "track": read_id(_get(op, "track"), "track"),
        "node": read_id(_get(op, "node"), "node"),
        "times": times_out,
        "poses": tuple(poses_out),
    }


def _track_remove(op: Mapping, stamped: bool) -> dict:
    return {"track": read_id(_get(op, "track"), "track")}


def _play(op: Mapping, stamped: bool) -> dict:
    out = _read_at(op, stamped)
    if "loop" in op:
        out["loop"] = read_bool(op["loop"], "loop")
    return out


def _pause(op: Mapping, stamped: bool) -> dict:
    return _read_at(op, stamped)


def _seek(op: Mapping, stamped: bool) -> dict:
    return {"position": read_float(_get(op, "position"), "position", 0.0), **_read_at(op, stamped)}


def _rate(op: Mapping, stamped: bool) -> dict:
    return {
        "rate": read_float(_get(op, "rate"), "rate", MIN_RATE, MAX_RATE),
        **_read_at(op, stamped),
    }


def _annotation_add(op: Mapping, stamped: bool) -> dict:
    return {
        "annotation": read_id(_get(op, "annotation"), "annotation"),
        "anchor": read_anchor(_get(op, "anchor"), "anchor"),
        "text": read_text(_get(op, "text"), "text", MAX_TEXT_LEN),
    }


def _annotation_edit(op: Mapping, stamped: bool) -> dict:
    out: dict = {"annotation": read_id(_get(op, "annotation"), "annotation")}
    if "text" in op:
        out["text"] = read_text(op["text"], "text", MAX_TEXT_LEN)
    if "anchor" in op:
        out["anchor"] = read_anchor(op["anchor"], "anchor")
    if len(out) == 1:
        raise OpRejected("missing_field", "annotation.edit needs 'text' or 'anchor'")
    return out


def _annotation_remove(op: Mapping, stamped: bool) -> dict:
    return {"annotation": read_id(_get(op, "annotation"), "annotation")}


def _incision_add(op: Mapping, stamped: bool) -> dict:
    points = read_list(_get(op, "points"), "points", 2, MAX_POINTS)
    out_points = []
    for i, point in enumerate(points):
        items = read_list(point, f"points[{i}]", 3, 3)
        out_points.append(
            (
                read_int(items[0], f"points[{i}][0]", 0),
                read_float(items[1], f"points[{i}][1]", 0.0, 1.0),
                read_float(items[2], f"points[{i}][2]", 0.0, 1.0),
            )
        )
    return {
        "incision": read_id(_get(op, "incision"), "incision"),
        "node": read_id(_get(op, "node"), "node"),
        "points": tuple(out_points),
        "closed": read_bool(op.get("closed", False), "closed"),
    }


def _incision_remove(op: Mapping, stamped: bool) -> dict:
    return {"incision": read_id(_get(op, "incision"), "incision")}


def _chat_post(op: Mapping, stamped: bool) -> dict:
    return {"text": read_text(_get(op, "text"), "text", MAX_TEXT_LEN, allow_empty=False)}


def _read_role(value: Any) -> str:
    if value not in ROLES:
        raise OpRejected("bad_value", f"role={_describe(value)} is not one of {', '.join(ROLES)}")
    return value


def _role_grant(op: Mapping, stamped: bool) -> dict:
    return {
        "participant": read_id(_get(op, "participant"), "participant"),
        "role": _read_role(_get(op, "role")),
    }


def _participant_only(op: Mapping, stamped: bool) -> dict:
    return {"participant": read_id(_get(op, "participant"), "participant")}


def _participant_join(op: Mapping, stamped: bool) -> dict:
    return {
        "participant": read_id(_get(op, "participant"), "participant"),
        "name": read_text(_get(op, "name"), "name", MAX_NAME_LEN),
        "role": _read_role(_get(op, "role")),
    }


Schema = Callable[[Mapping, bool], dict]

OP_SCHEMAS: dict[str, Schema] = {
    "node.add": _node_add,
    "node.remove": _node_only,
    "node.transform": _node_transform,
    "node.opacity": _node_opacity,
    "node.visibility": _node_visibility,
    "node.color": _node_color,
    "lattice.move": _lattice_move,
    "lattice.weights": _lattice_weights,
    "track.add": _track_add,
    "track.remove": _track_remove,
    "playback.play": _play,
    "playback.pause": _pause,
    "playback.seek": _seek,
    "playback.rate": _rate,
    "annotation.add": _annotation_add,
    "annotation.edit": _annotation_edit,
    "annotation.remove": _annotation_remove,
    "incision.add": _incision_add,
    "incision.remove": _incision_remove,
    "chat.post": _chat_post,
    "role.grant": _role_grant,
    "role.revoke": _participant_only,
    "participant.kick": _participant_only,
    "participant.join": _participant_join,
    "participant.leave": _participant_only,
}

# Fields each type may carry besides "type" (the stamp is separate); unknown fields are rejected
# so that a typo ("opactiy") fails loudly instead of being ignored.
OP_FIELDS: dict[str, frozenset[str]] = {
    "node.add": frozenset(
        {"node", "model", "name", "transform", "opacity", "visible", "color", "parent"}
    ),
    "node.remove": frozenset({"node"}),
    "node.transform": frozenset({"node", "transform"}),
    "node.opacity": frozenset({"node", "opacity"}),
    "node.visibility": frozenset({"node", "visible"}),
    "node.color": frozenset({"node", "color"}),
    "lattice.move": frozenset({"node", "indices", "positions"}),
    "lattice.weights": frozenset({"node", "target", "indices", "weights"}),
    "track.add": frozenset({"track", "node", "times", "poses"}),
    "track.remove": frozenset({"track"}),
    "playback.play": frozenset({"at", "loop"}),
    "playback.pause": frozenset({"at"}),
    "playback.seek": frozenset({"position", "at"}),
    "playback.rate": frozenset({"rate", "at"}),
    "annotation.add": frozenset({"annotation", "anchor", "text"}),
    "annotation.edit": frozenset({"annotation", "anchor", "text"}),
    "annotation.remove": frozenset({"annotation"}),
    "incision.add": frozenset({"incision", "node", "points", "closed"}),
    "incision.remove": frozenset({"incision"}),
    "chat.post": frozenset({"text"}),
    "role.grant": frozenset({"participant", "role"}),
    "role.revoke": frozenset({"participant"}),
    "participant.kick": frozenset({"participant"}),
    "participant.join": frozenset({"participant", "name", "role"}),
    "participant.leave": frozenset({"participant"}),
}
_SERVER_FIELDS = {"node.add": frozenset({"model_info"})}

_ALL = frozenset(ROLES)
_CONTENT = frozenset({"host", "presenter", "editor", "bot"})
_STAGE = frozenset({"host", "presenter", "bot"})
_HOST = frozenset({"host"})

# Which roles may send each op type. The server alone sends participant.join/leave. Editors and
# bots may edit or remove only annotations and incisions they authored (checked in scene.authorize).
OP_ROLES: dict[str, frozenset[str]] = {
    "node.add": _STAGE,
    "node.remove": _STAGE,
    "node.transform": _CONTENT,
    "node.opacity": _CONTENT,
    "node.visibility": _CONTENT,
    "node.color": _CONTENT,
    "lattice.move": _CONTENT,
    "lattice.weights": _CONTENT,
    "track.add": _STAGE,
    "track.remove": _STAGE,
    "playback.play": _STAGE,
    "playback.pause": _STAGE,
    "playback.seek": _STAGE,
    "playback.rate": _STAGE,
    "annotation.add": _CONTENT,
    "annotation.edit": _CONTENT,
    "annotation.remove": _CONTENT,
    "incision.add": _CONTENT,
    "incision.remove": _CONTENT,
    "chat.post": _ALL,
    "role.grant": _HOST,
    "role.revoke": _HOST,
    "participant.kick": _HOST,
    "participant.join": frozenset(),
    "participant.leave": frozenset(),
}
OWNER_ONLY_ROLES = frozenset({"editor", "bot"})


def validate(op: Any, *, stamped: bool) -> dict:
    """Check one durable op and return its normalised form.

    Args:
        op: a map as decoded from msgpack (untrusted).
        stamped: True for a sequenced log record (requires ``seq``, ``ts``, ``by``; ``client`` and
            ``cseq`` may be nil; server-derived fields are required), False for a client's bare op
            (any stamp or server-derived field is rejected).

    Returns:
        A new dict: ``type``, the type's fields in schema order with defaults filled, then (when
        stamped) the stamp fields. Lists become tuples and numbers become floats where the schema
        says so, so equal ops produce equal scene bytes.

    Raises:
        OpRejected naming the field and value at fault.
    """
    if not isinstance(op, Mapping):
        raise _wrong("op", op, "a map")
    kind = op.get("type")
    schema = OP_SCHEMAS.get(kind) if isinstance(kind, str) else None
    if schema is None:
        raise OpRejected("unknown_type", f"type={_describe(kind)} is not an op type")
    allowed = OP_FIELDS[kind]
    server = _SERVER_FIELDS.get(kind, frozenset())
    for key in op:
        if key == "type" or key in allowed:
            continue
        if key in STAMP_FIELDS or key in server:
            if stamped:
                continue
            raise OpRejected("bad_field", f"field '{key}' is set by the server")
        raise OpRejected("unknown_field", f"{kind} has no field {_describe(key)}")
    out = {"type": kind, **schema(op, stamped)}
    if stamped:
        out["seq"] = read_int(_get(op, "seq"), "seq", 1)
        out["ts"] = read_float(_get(op, "ts"), "ts")
        by = _get(op, "by")
        out["by"] = by if by == SERVER_AUTHOR else read_id(by, "by")
        client = op.get("client")
        out["client"] = None if client is None else read_id(client, "client")
        cseq = op.get("cseq")
        out["cseq"] = None if cseq is None else read_int(cseq, "cseq", 1)
    return out


# -- ephemeral lane ---------------------------------------------------------------------------

EPHEMERAL_KINDS = ("pointer", "camera", "follow", "drag")
EPHEMERAL_ROLES: dict[str, frozenset[str]] = {
    "pointer": _ALL,
    "camera": _ALL,
    "follow": frozenset({"host", "presenter"}),
    "drag": OP_ROLES["node.transform"],
}


def validate_ephemeral(frame: Mapping) -> dict:
    """Check an ephemeral frame from a client (``t: "eph"``) and return its normalised payload.

    Kinds and fields: ``pointer`` {anchor: [node, patch, u, v] or nil}; ``camera`` {eye, target,
    up: 3 floats each, fov: degrees in (0, 180)}; ``follow`` {on: bool}; ``drag`` {node, transform:
    16 floats, end: bool (optional)}. Any kind may carry ``ct`` (the sender's clock, passed
    through for latency measurements; checked by the caller). Raises OpRejected naming the field.
    """
    kind = frame.get("kind")
    if kind not in EPHEMERAL_KINDS:
        raise OpRejected("unknown_type", f"kind={_describe(kind)} is not an ephemeral kind")
    allowed = {
        "pointer": {"anchor"},
        "camera": {"eye", "target", "up", "fov"},
        "follow": {"on"},
        "drag": {"node", "transform", "end"},
    }[kind]
    for key in frame:
        if key not in ("t", "kind", "ct") and key not in allowed:
            raise OpRejected("unknown_field", f"ephemeral {kind} has no field {_describe(key)}")
    out: dict = {"kind": kind}
    if kind == "pointer":
        anchor = frame.get("anchor")
        out["anchor"] = None if anchor is None else read_anchor(anchor, "anchor")
    elif kind == "camera":
        for field in ("eye", "target", "up"):
            out[field] = read_floats(_get(frame, field), field, 3)
        out["fov"] = read_float(_get(frame, "fov"), "fov", 1e-3, 179.0)
    elif kind == "follow":
        out["on"] = read_bool(_get(frame, "on"), "on")
    else:
        out["node"] = read_id(_get(frame, "node"), "node")
        out["transform"] = read_transform(_get(frame, "transform"))
        out["end"] = read_bool(frame.get("end", False), "end")
    return out
