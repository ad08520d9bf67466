"""The scene of a session as a value, and its canonical encoding.

The scene is made of frozen dataclasses whose container fields (dicts, tuples) are never mutated
once built: an op handler (:mod:`session.optypes`) returns a new scene that shares every
untouched part with the old one, so the cost of an op is proportional to what it changes.

Besides its core fields, a scene holds *parts*: state that a group of op types added later keeps
(for example the volumes and slice planes of a CT scene). A part is registered once with
:func:`register_part` (its wire key and its encoding), lives in ``Scene.parts`` under that key,
and is absent while empty, so a scene without it encodes exactly as before the part existed.

:func:`encode_scene` is the canonical encoding (msgpack, keys sorted, floats always float64; see
docs/protocol.md, "Canonical scene encoding"); :func:`scene_hash` is its sha256, which clients
compare to detect divergence. The pure ``apply(scene, op)`` is in :mod:`session.scene`.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import msgpack

from session.fields import OpRejected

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
    locked: bool = False  # clicks pass through it (node.lock)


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


Anchor = tuple[str, int, float, float]


@dataclass(frozen=True, slots=True)
class Annotation:
    """A note pinned at ``anchor``, or a measurement (``kind`` distance or angle) between it and
    ``anchors`` (session.optypes.marks)."""

    anchor: Anchor
    text: str
    by: str
    created: float
    edited: float
    kind: str = "note"
    anchors: tuple[Anchor, ...] = ()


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
    parts: Mapping[str, Any] = field(default_factory=dict)

    def part(self, key: str) -> Any:
        """The value of a registered part, or its empty value when the scene has none."""
        value = self.parts.get(key)
        return PARTS[key].empty if value is None else value


EMPTY_SCENE = Scene()


# -- building new scenes (for op handlers) -----------------------------------------------------


def replace(scene: Scene, **changes: Any) -> Scene:
    """A new scene with ``changes`` (core field names) and everything else shared."""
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
        get("parts", scene.parts),
    )


def with_part(scene: Scene, key: str, value: Any) -> Scene:
    """A new scene whose part ``key`` is ``value``; an empty value removes the part."""
    if key not in PARTS:
        raise KeyError(f"scene part {key!r} is not registered")
    parts = {k: v for k, v in scene.parts.items() if k != key}
    if value != PARTS[key].empty:
        parts[key] = value
    return replace(scene, parts=parts)


def require_node(scene: Scene, node_id: str, field_name: str = "node") -> Node:
    """The node, or OpRejected("not_found") naming the field."""
    node = scene.nodes.get(node_id)
    if node is None:
        raise OpRejected("not_found", f"{field_name}={node_id!r} is not a node of the scene")
    return node


def with_node(scene: Scene, node_id: str, node: Node) -> Scene:
    nodes = dict(scene.nodes)
    nodes[node_id] = node
    return replace(scene, nodes=nodes)


def node_with(node: Node, **changes: Any) -> Node:
    """A new node with ``changes`` and everything else shared."""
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
        get("locked", node.locked),
    )


def check_patch(scene: Scene, node_id: str, patch: int, field_name: str) -> None:
    """OpRejected unless ``patch`` is a sub-patch of the node's rounded surface."""
    node = require_node(scene, node_id, field_name)
    n_patches = scene.models[node.model].n_patches
    if patch >= n_patches:
        raise OpRejected(
            "out_of_range",
            f"{field_name} patch={patch} is outside 0..{n_patches - 1} for node {node_id!r}",
        )


def track_duration(scene: Scene) -> float:
    """End time (s) of the longest track; 0 without tracks."""
    return max((t.times[-1] for t in scene.tracks.values()), default=0.0)


def playback_position(scene: Scene, server_time: float) -> float:
    """Timeline position (s) at ``server_time`` (docs/protocol.md, section 6.4): wrapped into
    [0, D) when looping, else clamped to [0, D], with D the longest track's end; without tracks
    (D = 0: replay sessions, which clamp to their recording) the raw position, floored at 0."""
    raw = scene.playback.raw_position(server_time)
    duration = track_duration(scene)
    if duration <= 0.0:
        return max(0.0, raw)
    if scene.playback.loop:
        return math.fmod(max(0.0, raw), duration)
    return min(max(0.0, raw), duration)


def role_of(scene: Scene, participant: str) -> str | None:
    """The participant's current role, or None if unknown or kicked."""
    person = scene.participants.get(participant)
    if person is None or person.kicked:
        return None
    return person.role


# -- parts ------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ScenePart:
    """A registered piece of scene state beyond the core fields.

    key: its key in the canonical encoding (and in ``Scene.parts``); must not be a core key.
    empty: its value in a scene that never had it (absent from the encoding while equal).
    to_wire: value -> plain structure (maps with str keys, lists, scalars; floats as float).
    from_wire: plain structure -> value; raises KeyError, TypeError or ValueError when malformed.
    drop_node: ``drop_node(value, node_id)`` -> the value without what it anchors on that node
        (``node.remove`` calls it, so nothing dangles); the same object when nothing changes.
        None for a part that refers to no node.
    """

    key: str
    empty: Any
    to_wire: Callable[[Any], Any]
    from_wire: Callable[[Any], Any]
    drop_node: Callable[[Any, str], Any] | None = None


PARTS: dict[str, ScenePart] = {}
_CORE_KEYS = frozenset(
    {
        "annotations",
        "chat",
        "chat_total",
        "incisions",
        "models",
        "nodes",
        "participants",
        "playback",
        "tracks",
        "v",
    }
)


def register_part(part: ScenePart) -> ScenePart:
    """Add a part to every scene's encoding (done once, by the module that owns the part)."""
    if part.key in _CORE_KEYS or part.key in PARTS:
        raise ValueError(f"scene part key {part.key!r} is already taken")
    PARTS[part.key] = part
    return part


def unregister_part(key: str) -> None:
    """Remove a part (tests that register their own)."""
    PARTS.pop(key, None)


def parts_without_node(scene: Scene, node_id: str) -> Mapping[str, Any]:
    """The scene's parts after ``node.remove`` of ``node_id``: each part's ``drop_node`` applied,
    a part left empty removed (``scene.parts`` itself when nothing changed)."""
    changed = {}
    for key, value in scene.parts.items():
        drop = PARTS[key].drop_node
        if drop is not None:
            kept = drop(value, node_id)
            if kept is not value:
                changed[key] = kept
    if not changed:
        return scene.parts
    parts = {**scene.parts, **changed}
    return {k: v for k, v in parts.items() if v != PARTS[k].empty}


# -- canonical encoding -----------------------------------------------------------------------


def _sorted_pairs(mapping: Mapping[int, Any]) -> list:
    return [[k, *v] if isinstance(v, tuple) else [k, v] for k, v in sorted(mapping.items())]


def _annotation_to_wire(a: Annotation) -> dict:
    wire = {"anchor": list(a.anchor), "by": a.by, "created": a.created, "edited": a.edited}
    if a.kind != "note":  # notes keep the keys they had before measurements existed
        wire["anchors"] = [list(anchor) for anchor in a.anchors]
        wire["kind"] = a.kind
    wire["text"] = a.text
    return dict(sorted(wire.items()))


def _node_to_wire(n: Node) -> dict:
    wire = {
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
    if n.locked:  # absent when unlocked, so scenes without locks encode as before
        wire["locked"] = True
    return dict(sorted(wire.items()))


def _read_anchor(value: Any) -> Anchor:
    return (value[0], int(value[1]), float(value[2]), float(value[3]))


def scene_to_wire(scene: Scene) -> dict:
    """The canonical plain structure of the scene (maps with sorted keys, lists, scalars)."""
    pb = scene.playback
    wire = {
        "annotations": {k: _annotation_to_wire(a) for k, a in sorted(scene.annotations.items())},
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
        "nodes": {k: _node_to_wire(n) for k, n in sorted(scene.nodes.items())},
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
    if not scene.parts:
        return wire
    for key, value in scene.parts.items():
        wire[key] = PARTS[key].to_wire(value)
    return dict(sorted(wire.items()))


class SceneDecodeError(ValueError):
    """A wire scene (snapshot) does not have the canonical structure; names the part at fault."""


def _triple(values: Any) -> tuple[float, float, float]:
    x, y, z = map(float, values)
    return (x, y, z)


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
                _triple(n["color"]),
                n["parent"],
                {int(r[0]): _triple(r[1:4]) for r in n["vertices"]},
                {int(r[0]): float(r[1]) for r in n["vertex_weights"]},
                {int(r[0]): float(r[1]) for r in n["edge_weights"]},
                bool(n.get("locked", False)),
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
                _read_anchor(a["anchor"]),
                a["text"],
                a["by"],
                float(a["created"]),
                float(a["edited"]),
                a.get("kind", "note"),
                tuple(_read_anchor(anchor) for anchor in a.get("anchors", ())),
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
        parts = {}
        for key in wire:
            if key in _CORE_KEYS:
                continue
            part = f"part {key!r}"
            registered = PARTS.get(key)
            if registered is None:
                raise KeyError("this server has no such scene part")
            parts[key] = registered.from_wire(wire[key])
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
        raise SceneDecodeError(f"scene {part} is malformed: {exc!r}") from exc
    return Scene(
        models,
        nodes,
        tracks,
        playback,
        annotations,
        incisions,
        chat,
        chat_total,
        participants,
        parts,
    )


def encode_scene(scene: Scene) -> bytes:
    """Canonical bytes of the scene: equal scenes give equal bytes on every platform."""
    return msgpack.packb(scene_to_wire(scene), use_bin_type=True)


def scene_hash(scene: Scene) -> str:
    """sha256 hex of :func:`encode_scene`."""
    return hashlib.sha256(encode_scene(scene)).hexdigest()
