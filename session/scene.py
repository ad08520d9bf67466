"""The scene of a session and the pure function that applies one op to it.

The scene is a value: frozen dataclasses whose container fields (dicts, tuples) are never
mutated once built. :func:`apply` returns a new scene that shares every untouched part with the
old one, so the cost of an op is proportional to what it changes. ``apply`` is deterministic and
never reads a clock: time comes from the op's server stamp (``ts``, and ``at`` for playback).

:func:`encode_scene` is the canonical encoding (msgpack, keys sorted, floats always float64; see
docs/protocol.md, "Canonical scene encoding"); :func:`scene_hash` is its sha256, which clients
compare to detect divergence. Time-dependent views (playback position, animated poses) are in
:mod:`session.timeline`.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import msgpack

from session.ops import (
    MAX_LEAD,
    OP_ROLES,
    OWNER_ONLY_ROLES,
    SERVER_AUTHOR,
    OpRejected,
    validate,
)

SCENE_VERSION = 1
MAX_NODES = 256
MAX_TRACKS = 64
MAX_ANNOTATIONS = 4096
MAX_INCISIONS = 1024
MAX_PARTICIPANTS = 10_000
CHAT_KEEP = 200  # the scene keeps the newest messages; the op log keeps all of them


@dataclass(frozen=True, slots=True)
class ModelInfo:
    """Counts of a registered model, enough to validate edits and anchors without its data."""

    n_vertices: int
    n_edges: int
    n_patches: int


@dataclass(frozen=True, slots=True)
class Node:
    """A placed Lattice model. ``transform`` is a row-major 4x4 affine matrix (16 floats).

    ``vertices``, ``vertex_weights`` and ``edge_weights`` are sparse overrides of the model's
    control vertices and rounding weights by index (lattice edits); the model itself is immutable.
    """

    model: str
    name: str
    transform: tuple[float, ...]
    opacity: float
    visible: bool
    color: tuple[float, float, float]
    parent: str | None
    vertices: Mapping[int, tuple[float, float, float]] = field(default_factory=dict)
    vertex_weights: Mapping[int, float] = field(default_factory=dict)
    edge_weights: Mapping[int, float] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Track:
    """Keyframes of one node: strictly increasing ``times`` (s) and rigid ``poses``.

    Each pose is (tx, ty, tz, qw, qx, qy, qz), applied in the node's model frame:
    world = parent_world @ node.transform @ pose(t).
    """

    node: str
    times: tuple[float, ...]
    poses: tuple[tuple[float, ...], ...]


class Segment(NamedTuple):
    """One linear piece of the playback position: position(t) = position + rate * (t - anchor)
    while playing, constant otherwise."""

    playing: bool
    position: float
    rate: float
    anchor: float


_STOPPED = Segment(False, 0.0, 1.0, 0.0)


@dataclass(frozen=True, slots=True)
class Playback:
    """Shared timeline of all tracks, in server time.

    ``current`` holds from ``current.anchor`` on; ``previous`` holds before it, so that a command
    scheduled a little in the future (a play with a lead) keeps the old motion until it starts.
    """

    current: Segment = _STOPPED
    previous: Segment | None = None
    loop: bool = False

    def segment_at(self, t: float) -> Segment:
        if t >= self.current.anchor or self.previous is None:
            return self.current
        return self.previous

    def raw_position(self, t: float) -> float:
        seg = self.segment_at(t)
        if not seg.playing:
            return seg.position
        return seg.position + seg.rate * max(0.0, t - seg.anchor)


@dataclass(frozen=True, slots=True)
class Annotation:
    anchor: tuple[str, int, float, float]
    text: str
    by: str
    created: float
    edited: float


@dataclass(frozen=True, slots=True)
class Incision:
    node: str
    points: tuple[tuple[int, float, float], ...]
    closed: bool
    by: str
    created: float


@dataclass(frozen=True, slots=True)
class ChatMessage:
    by: str
    text: str
    ts: float


@dataclass(frozen=True, slots=True)
class Participant:
    name: str
    role: str
    online: bool
    kicked: bool


@dataclass(frozen=True, slots=True)
class Scene:
    """The authoritative state of one session (see module docstring for the sharing rule)."""

    models: Mapping[str, ModelInfo] = field(default_factory=dict)
    nodes: Mapping[str, Node] = field(default_factory=dict)
    tracks: Mapping[str, Track] = field(default_factory=dict)
    playback: Playback = Playback()
    annotations: Mapping[str, Annotation] = field(default_factory=dict)
    incisions: Mapping[str, Incision] = field(default_factory=dict)
    chat: tuple[ChatMessage, ...] = ()
    chat_total: int = 0
    participants: Mapping[str, Participant] = field(default_factory=dict)


EMPTY_SCENE = Scene()


# -- apply ------------------------------------------------------------------------------------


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
    return _HANDLERS[op["type"]](scene, op)


def _replace(scene: Scene, **changes: Any) -> Scene:
    get = changes.get
    return Scene(
        get("models", scene.models),
        get("nodes", scene.nodes),
        get("tracks", scene.tracks),
        get("playback", scene.playback),
        get("annotations", scene.annotations),
        get("incisions", scene.incisions),
        get("chat", scene.chat),
        get("chat_total", scene.chat_total),
        get("participants", scene.participants),
    )


def _node(scene: Scene, node_id: str, field_name: str = "node") -> Node:
    node = scene.nodes.get(node_id)
    if node is None:
        raise OpRejected("not_found", f"{field_name}={node_id!r} is not a node of the scene")
    return node


def _with_node(scene: Scene, node_id: str, node: Node) -> Scene:
    nodes = dict(scene.nodes)
    nodes[node_id] = node
    return _replace(scene, nodes=nodes)


def _node_with(node: Node, **changes: Any) -> Node:
    get = changes.get
    return Node(
        get("model", node.model),
        get("name", node.name),
        get("transform", node.transform),
        get("opacity", node.opacity),
        get("visible", node.visible),
        get("color", node.color),
        get("parent", node.parent),
        get("vertices", node.vertices),
        get("vertex_weights", node.vertex_weights),
        get("edge_weights", node.edge_weights),
    )


def _set_node_field(scene: Scene, op: Mapping, name: str) -> Scene:
    return _with_node(scene, op["node"], _node_with(_node(scene, op["node"]), **{name: op[name]}))


def _check_patch(scene: Scene, node_id: str, patch: int, field_name: str) -> None:
    node = _node(scene, node_id, field_name)
    n_patches = scene.models[node.model].n_patches
    if patch >= n_patches:
        raise OpRejected(
            "out_of_range",
            f"{field_name} patch={patch} is outside 0..{n_patches - 1} for node {node_id!r}",
        )


def _node_add(scene: Scene, op: Mapping) -> Scene:
    node_id = op["node"]
    if node_id in scene.nodes:
        raise OpRejected("exists", f"node={node_id!r} already exists")
    if len(scene.nodes) >= MAX_NODES:
        raise OpRejected("limit", f"the scene already has {MAX_NODES} nodes")
    if op["parent"] is not None:
        _node(scene, op["parent"], "parent")
    info = ModelInfo(**op["model_info"])
    known = scene.models.get(op["model"])
    if known is not None and known != info:
        raise OpRejected(
            "conflict", f"model_info {info} differs from the registered {known} for this model"
        )
    node = Node(
        op["model"],
        op["name"],
        op["transform"],
        op["opacity"],
        op["visible"],
        op["color"],
        op["parent"],
    )
    models = scene.models
    if known is None:
        models = {**models, op["model"]: info}
    nodes = dict(scene.nodes)
    nodes[node_id] = node
    return _replace(scene, models=models, nodes=nodes)


def _node_remove(scene: Scene, op: Mapping) -> Scene:
    node_id = op["node"]
    _node(scene, node_id)
    children = sorted(k for k, n in scene.nodes.items() if n.parent == node_id)
    if children:
        raise OpRejected("conflict", f"node={node_id!r} has children {children}; remove them first")
    # Everything anchored on the node goes with it, so no anchor ever dangles.
    nodes = {k: n for k, n in scene.nodes.items() if k != node_id}
    tracks = {k: t for k, t in scene.tracks.items() if t.node != node_id}
    annotations = {k: a for k, a in scene.annotations.items() if a.anchor[0] != node_id}
    incisions = {k: i for k, i in scene.incisions.items() if i.node != node_id}
    return _replace(scene, nodes=nodes, tracks=tracks, annotations=annotations, incisions=incisions)


def _node_transform(scene: Scene, op: Mapping) -> Scene:
    return _set_node_field(scene, op, "transform")


def _node_opacity(scene: Scene, op: Mapping) -> Scene:
    return _set_node_field(scene, op, "opacity")


def _node_visibility(scene: Scene, op: Mapping) -> Scene:
    return _set_node_field(scene, op, "visible")


def _node_color(scene: Scene, op: Mapping) -> Scene:
    return _set_node_field(scene, op, "color")


def _check_indices(indices: tuple[int, ...], count: int, what: str, node_id: str) -> None:
    top = max(indices)
    if top >= count:
        i = indices.index(top)
        raise OpRejected(
            "out_of_range",
            f"indices[{i}]={top} is outside 0..{count - 1} ({what} of node {node_id!r})",
        )


def _lattice_move(scene: Scene, op: Mapping) -> Scene:
    node = _node(scene, op["node"])
    _check_indices(op["indices"], scene.models[node.model].n_vertices, "vertices", op["node"])
    vertices = dict(node.vertices)
    vertices.update(zip(op["indices"], op["positions"], strict=True))
    return _with_node(scene, op["node"], _node_with(node, vertices=vertices))


def _lattice_weights(scene: Scene, op: Mapping) -> Scene:
    node = _node(scene, op["node"])
    info = scene.models[node.model]
    slot = "vertex_weights" if op["target"] == "vertex" else "edge_weights"
    count = info.n_vertices if op["target"] == "vertex" else info.n_edges
    _check_indices(op["indices"], count, op["target"] + "s", op["node"])
    weights = dict(getattr(node, slot))
    weights.update(zip(op["indices"], op["weights"], strict=True))
    return _with_node(scene, op["node"], _node_with(node, **{slot: weights}))


def _track_add(scene: Scene, op: Mapping) -> Scene:
    if op["track"] in scene.tracks:
        raise OpRejected("exists", f"track={op['track']!r} already exists")
    if len(scene.tracks) >= MAX_TRACKS:
        raise OpRejected("limit", f"the scene already has {MAX_TRACKS} tracks")
    _node(scene, op["node"])
    tracks = dict(scene.tracks)
    tracks[op["track"]] = Track(op["node"], op["times"], op["poses"])
    return _replace(scene, tracks=tracks)


def _track_remove(scene: Scene, op: Mapping) -> Scene:
    if op["track"] not in scene.tracks:
        raise OpRejected("not_found", f"track={op['track']!r} is not a track of the scene")
    return _replace(scene, tracks={k: t for k, t in scene.tracks.items() if k != op["track"]})


def _schedule(
    scene: Scene, op: Mapping, playing: bool | None, position: float | None, rate: float | None
) -> Scene:
    """Start a new playback segment at ``op['at']``.

    Unchanged play state and rate come from the newest command (even if it has not taken effect
    yet: a seek right after a play keeps playing); the position is where the timeline is at
    ``at``; the motion in effect at ``at`` stays valid before it.
    """
    at = op["at"]
    if not op["ts"] <= at <= op["ts"] + MAX_LEAD:
        raise OpRejected(
            "out_of_range", f"at={at} is outside [ts, ts + {MAX_LEAD}] (ts={op['ts']})"
        )
    playback = scene.playback
    before = playback.segment_at(at)
    here = playback.raw_position(at)
    newest = playback.current
    segment = Segment(
        newest.playing if playing is None else playing,
        here if position is None else position,
        newest.rate if rate is None else rate,
        at,
    )
    loop = op.get("loop", playback.loop)
    return _replace(scene, playback=Playback(segment, before, loop))


def _play(scene: Scene, op: Mapping) -> Scene:
    return _schedule(scene, op, True, None, None)


def _pause(scene: Scene, op: Mapping) -> Scene:
    return _schedule(scene, op, False, None, None)


def _seek(scene: Scene, op: Mapping) -> Scene:
    return _schedule(scene, op, None, op["position"], None)


def _rate(scene: Scene, op: Mapping) -> Scene:
    return _schedule(scene, op, None, None, op["rate"])


def _annotation_add(scene: Scene, op: Mapping) -> Scene:
    ann_id = op["annotation"]
    if ann_id in scene.annotations:
        raise OpRejected("exists", f"annotation={ann_id!r} already exists")
    if len(scene.annotations) >= MAX_ANNOTATIONS:
        raise OpRejected("limit", f"the scene already has {MAX_ANNOTATIONS} annotations")
    anchor = op["anchor"]
    _check_patch(scene, anchor[0], anchor[1], "anchor")
    annotations = dict(scene.annotations)
    annotations[ann_id] = Annotation(anchor, op["text"], op["by"], op["ts"], op["ts"])
    return _replace(scene, annotations=annotations)


def _annotation(scene: Scene, ann_id: str) -> Annotation:
    ann = scene.annotations.get(ann_id)
    if ann is None:
        raise OpRejected("not_found", f"annotation={ann_id!r} is not an annotation of the scene")
    return ann


def _annotation_edit(scene: Scene, op: Mapping) -> Scene:
    ann = _annotation(scene, op["annotation"])
    anchor = op.get("anchor", ann.anchor)
    if "anchor" in op:
        _check_patch(scene, anchor[0], anchor[1], "anchor")
    annotations = dict(scene.annotations)
    annotations[op["annotation"]] = Annotation(
        anchor, op.get("text", ann.text), ann.by, ann.created, op["ts"]
    )
    return _replace(scene, annotations=annotations)


def _annotation_remove(scene: Scene, op: Mapping) -> Scene:
    _annotation(scene, op["annotation"])
    return _replace(
        scene, annotations={k: a for k, a in scene.annotations.items() if k != op["annotation"]}
    )


def _incision_add(scene: Scene, op: Mapping) -> Scene:
    inc_id = op["incision"]
    if inc_id in scene.incisions:
        raise OpRejected("exists", f"incision={inc_id!r} already exists")
    if len(scene.incisions) >= MAX_INCISIONS:
        raise OpRejected("limit", f"the scene already has {MAX_INCISIONS} incisions")
    node = _node(scene, op["node"])
    n_patches = scene.models[node.model].n_patches
    for i, (patch, _, _) in enumerate(op["points"]):
        if patch >= n_patches:
            raise OpRejected(
                "out_of_range",
                f"points[{i}] patch={patch} is outside 0..{n_patches - 1} for node {op['node']!r}",
            )
    incisions = dict(scene.incisions)
    incisions[inc_id] = Incision(op["node"], op["points"], op["closed"], op["by"], op["ts"])
    return _replace(scene, incisions=incisions)


def _incision_remove(scene: Scene, op: Mapping) -> Scene:
    if op["incision"] not in scene.incisions:
        raise OpRejected("not_found", f"incision={op['incision']!r} is not an incision")
    return _replace(
        scene, incisions={k: i for k, i in scene.incisions.items() if k != op["incision"]}
    )


def _chat_post(scene: Scene, op: Mapping) -> Scene:
    chat = (*scene.chat[-(CHAT_KEEP - 1) :], ChatMessage(op["by"], op["text"], op["ts"]))
    return _replace(scene, chat=chat, chat_total=scene.chat_total + 1)


def _participant(scene: Scene, pid: str) -> Participant:
    person = scene.participants.get(pid)
    if person is None:
        raise OpRejected("not_found", f"participant={pid!r} has never joined this session")
    return person


def _with_participant(scene: Scene, pid: str, person: Participant) -> Scene:
    participants = dict(scene.participants)
    participants[pid] = person
    return _replace(scene, participants=participants)


def _role_grant(scene: Scene, op: Mapping) -> Scene:
    person = _participant(scene, op["participant"])
    return _with_participant(
        scene, op["participant"], Participant(person.name, op["role"], person.online, False)
    )


def _role_revoke(scene: Scene, op: Mapping) -> Scene:
    person = _participant(scene, op["participant"])
    return _with_participant(
        scene, op["participant"], Participant(person.name, "viewer", person.online, person.kicked)
    )


def _kick(scene: Scene, op: Mapping) -> Scene:
    person = _participant(scene, op["participant"])
    return _with_participant(
        scene, op["participant"], Participant(person.name, person.role, False, True)
    )


def _join(scene: Scene, op: Mapping) -> Scene:
    pid = op["participant"]
    person = scene.participants.get(pid)
    if person is None:
        if len(scene.participants) >= MAX_PARTICIPANTS:
            raise OpRejected("limit", f"the session already has {MAX_PARTICIPANTS} participants")
        person = Participant(op["name"], op["role"], True, False)
    elif person.kicked:
        raise OpRejected("forbidden", f"participant={pid!r} was kicked from this session")
    else:
        # A returning participant keeps the role the scene gave them (grants outlive tokens).
        person = Participant(op["name"], person.role, True, False)
    return _with_participant(scene, pid, person)


def _leave(scene: Scene, op: Mapping) -> Scene:
    person = _participant(scene, op["participant"])
    return _with_participant(
        scene, op["participant"], Participant(person.name, person.role, False, person.kicked)
    )


_HANDLERS = {
    "node.add": _node_add,
    "node.remove": _node_remove,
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
    "role.revoke": _role_revoke,
    "participant.kick": _kick,
    "participant.join": _join,
    "participant.leave": _leave,
}


# -- permissions ------------------------------------------------------------------------------


def role_of(scene: Scene, participant: str) -> str | None:
    """The participant's current role, or None if unknown or kicked."""
    person = scene.participants.get(participant)
    if person is None or person.kicked:
        return None
    return person.role


def authorize(scene: Scene, participant: str, op: Mapping) -> None:
    """Raise OpRejected("forbidden", ...) unless ``participant`` may send ``op`` now.

    The role comes from the scene, so a grant, revoke or kick takes effect on the next op.
    Editors and bots may edit or remove only the annotations and incisions they authored; a
    host may not kick or revoke themselves. ``op`` is a validated bare op.
    """
    if participant == SERVER_AUTHOR:
        return
    role = role_of(scene, participant)
    kind = op["type"]
    if role is None:
        raise OpRejected("forbidden", f"participant {participant!r} is not in this session")
    if role not in OP_ROLES[kind]:
        raise OpRejected("forbidden", f"role {role} may not send {kind}")
    if role in OWNER_ONLY_ROLES:
        owner = None
        if kind in ("annotation.edit", "annotation.remove"):
            ann = scene.annotations.get(op["annotation"])
            owner = None if ann is None else ann.by
        elif kind == "incision.remove":
            inc = scene.incisions.get(op["incision"])
            owner = None if inc is None else inc.by
        if owner is not None and owner != participant:
            raise OpRejected(
                "forbidden", f"role {role} may only change its own {kind.split('.')[0]}s"
            )
    if kind in ("participant.kick", "role.revoke") and op["participant"] == participant:
        raise OpRejected("forbidden", f"{kind} may not target yourself")


# -- canonical encoding -----------------------------------------------------------------------


def _sorted_pairs(mapping: Mapping[int, Any]) -> list:
    return [[k, *v] if isinstance(v, tuple) else [k, v] for k, v in sorted(mapping.items())]


def scene_to_wire(scene: Scene) -> dict:
    """The canonical plain structure of the scene (maps with sorted keys, lists, scalars)."""
    pb = scene.playback
    return {
        "annotations": {
            k: {
                "anchor": list(a.anchor),
                "by": a.by,
                "created": a.created,
                "edited": a.edited,
                "text": a.text,
            }
            for k, a in sorted(scene.annotations.items())
        },
        "chat": [{"by": m.by, "text": m.text, "ts": m.ts} for m in scene.chat],
        "chat_total": scene.chat_total,
        "incisions": {
            k: {
                "by": i.by,
                "closed": i.closed,
                "created": i.created,
                "node": i.node,
                "points": [list(p) for p in i.points],
            }
            for k, i in sorted(scene.incisions.items())
        },
        "models": {
            k: {"n_edges": m.n_edges, "n_patches": m.n_patches, "n_vertices": m.n_vertices}
            for k, m in sorted(scene.models.items())
        },
        "nodes": {
            k: {
                "color": list(n.color),
                "edge_weights": _sorted_pairs(n.edge_weights),
                "model": n.model,
                "name": n.name,
                "opacity": n.opacity,
                "parent": n.parent,
                "transform": list(n.transform),
                "vertex_weights": _sorted_pairs(n.vertex_weights),
                "vertices": _sorted_pairs(n.vertices),
                "visible": n.visible,
            }
            for k, n in sorted(scene.nodes.items())
        },
        "participants": {
            k: {"kicked": p.kicked, "name": p.name, "online": p.online, "role": p.role}
            for k, p in sorted(scene.participants.items())
        },
        "playback": {
            "current": list(pb.current),
            "loop": pb.loop,
            "previous": None if pb.previous is None else list(pb.previous),
        },
        "tracks": {
            k: {"node": t.node, "poses": [list(p) for p in t.poses], "times": list(t.times)}
            for k, t in sorted(scene.tracks.items())
        },
        "v": SCENE_VERSION,
    }


class SceneDecodeError(ValueError):
    """A wire scene (snapshot) does not have the canonical structure; names the part at fault."""


def _segment(value: Any) -> Segment:
    playing, position, rate, anchor = value
    return Segment(bool(playing), float(position), float(rate), float(anchor))


def scene_from_wire(wire: Mapping) -> Scene:
    """Rebuild a scene from :func:`scene_to_wire` output (e.g. a decoded snapshot).

    Raises SceneDecodeError for a wrong version or structure. The result re-encodes to the same
    bytes as the scene it came from.
    """
    if not isinstance(wire, Mapping) or wire.get("v") != SCENE_VERSION:
        raise SceneDecodeError(f"scene version is not {SCENE_VERSION}")
    part = "scene"
    try:
        part = "models"
        models = {
            k: ModelInfo(m["n_vertices"], m["n_edges"], m["n_patches"])
            for k, m in wire["models"].items()
        }
        part = "nodes"
        nodes = {
            k: Node(
                n["model"],
                n["name"],
                tuple(map(float, n["transform"])),
                float(n["opacity"]),
                bool(n["visible"]),
                tuple(map(float, n["color"])),
                n["parent"],
                {int(r[0]): tuple(map(float, r[1:4])) for r in n["vertices"]},
                {int(r[0]): float(r[1]) for r in n["vertex_weights"]},
                {int(r[0]): float(r[1]) for r in n["edge_weights"]},
            )
            for k, n in wire["nodes"].items()
        }
        part = "tracks"
        tracks = {
            k: Track(
                t["node"],
                tuple(map(float, t["times"])),
                tuple(tuple(map(float, p)) for p in t["poses"]),
            )
            for k, t in wire["tracks"].items()
        }
        part = "playback"
        pb = wire["playback"]
        playback = Playback(
            _segment(pb["current"]),
            None if pb["previous"] is None else _segment(pb["previous"]),
            bool(pb["loop"]),
        )
        part = "annotations"
        annotations = {
            k: Annotation(
                (a["anchor"][0], int(a["anchor"][1]), float(a["anchor"][2]), float(a["anchor"][3])),
                a["text"],
                a["by"],
                float(a["created"]),
                float(a["edited"]),
            )
            for k, a in wire["annotations"].items()
        }
        part = "incisions"
        incisions = {
            k: Incision(
                i["node"],
                tuple((int(p[0]), float(p[1]), float(p[2])) for p in i["points"]),
                bool(i["closed"]),
                i["by"],
                float(i["created"]),
            )
            for k, i in wire["incisions"].items()
        }
        part = "chat"
        chat = tuple(ChatMessage(m["by"], m["text"], float(m["ts"])) for m in wire["chat"])
        part = "participants"
        participants = {
            k: Participant(p["name"], p["role"], bool(p["online"]), bool(p["kicked"]))
            for k, p in wire["participants"].items()
        }
        chat_total = int(wire["chat_total"])
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
        raise SceneDecodeError(f"scene {part} is malformed: {exc!r}") from exc
    return Scene(
        models, nodes, tracks, playback, annotations, incisions, chat, chat_total, participants
    )


def encode_scene(scene: Scene) -> bytes:
    """Canonical bytes of the scene: equal scenes give equal bytes on every platform."""
    return msgpack.packb(scene_to_wire(scene), use_bin_type=True)


def scene_hash(scene: Scene) -> str:
    """sha256 hex of :func:`encode_scene`."""
    return hashlib.sha256(encode_scene(scene)).hexdigest()
