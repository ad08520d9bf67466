"""Op types of recorded motion: long tracks (``track.extend``) and motion trails (``trail.*``).

A track longer than one op carries (2,000 keyframes: the frame limit) is sent as its
``track.add`` and then ``track.extend`` ops that append keyframes after its last one. The
scene's tracks hold at most :data:`MAX_SCENE_KEYFRAMES` keyframes together: what 64 full
``track.add`` ops hold, so extending never lets a scene cost more than it already could.

A trail is a point of a node's model (in the node's model frame, mm) whose path over the
timeline every client draws as a polyline: the lower incisal point, a condyle. Its state is the
scene part ``trails``; the path itself is derived (``session.trails``). Trails are staged like
tracks (host, presenter, bot); ``node.remove`` removes the node's trails.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from session.fields import (
    MAX_KEYFRAMES,
    MAX_NAME_LEN,
    OpRejected,
    field_of,
    read_floats,
    read_id,
    read_point,
    read_text,
)
from session.optype import STAGE_ROLES, OpType
from session.optypes.timeline import MAX_TRACKS, read_keyframes
from session.state import (
    Scene,
    ScenePart,
    Track,
    register_part,
    replace,
    require_node,
    with_part,
)

#: Keyframes of all the scene's tracks together.
MAX_SCENE_KEYFRAMES = MAX_TRACKS * MAX_KEYFRAMES
MAX_TRAILS = 64
#: A trail's colour when the op names none (a warm yellow that reads on ivory bone).
TRAIL_COLOR = (1.0, 0.78, 0.1)
PART = "trails"


@dataclass(frozen=True, slots=True)
class Trail:
    """A point of ``node``'s model (``point``, model frame) whose path clients draw."""

    node: str
    point: tuple[float, float, float]
    name: str
    color: tuple[float, float, float]
    by: str


# -- track.extend -------------------------------------------------------------------------------


def _extend_schema(op: Mapping, stamped: bool) -> dict:
    return {"track": read_id(field_of(op, "track"), "track"), **read_keyframes(op)}


def _extend(scene: Scene, op: Mapping) -> Scene:
    track = scene.tracks.get(op["track"])
    if track is None:
        raise OpRejected("not_found", f"track={op['track']!r} is not a track of the scene")
    if op["times"][0] <= track.times[-1]:
        raise OpRejected(
            "bad_value",
            f"times[0]={op['times'][0]} is not after the track's last time {track.times[-1]}",
        )
    held = sum(len(t.times) for t in scene.tracks.values())
    if held + len(op["times"]) > MAX_SCENE_KEYFRAMES:
        raise OpRejected(
            "limit",
            f"the scene's tracks hold {held} keyframes; {len(op['times'])} more would pass "
            f"{MAX_SCENE_KEYFRAMES}",
        )
    tracks = dict(scene.tracks)
    tracks[op["track"]] = Track(track.node, track.times + op["times"], track.poses + op["poses"])
    return replace(scene, tracks=tracks)


# -- trails -------------------------------------------------------------------------------------


def _trail_add_schema(op: Mapping, stamped: bool) -> dict:
    return {
        "trail": read_id(field_of(op, "trail"), "trail"),
        "node": read_id(field_of(op, "node"), "node"),
        "point": read_point(field_of(op, "point"), "point"),
        "name": read_text(op.get("name", ""), "name", MAX_NAME_LEN),
        "color": read_floats(op.get("color", TRAIL_COLOR), "color", 3, 0.0, 1.0),
    }


def _trail_add(scene: Scene, op: Mapping) -> Scene:
    trails = scene.part(PART)
    if op["trail"] in trails:
        raise OpRejected("exists", f"trail={op['trail']!r} already exists")
    if len(trails) >= MAX_TRAILS:
        raise OpRejected("limit", f"the scene already has {MAX_TRAILS} trails")
    require_node(scene, op["node"])
    trail = Trail(op["node"], op["point"], op["name"], op["color"], op["by"])
    return with_part(scene, PART, {**trails, op["trail"]: trail})


def _trail_only(op: Mapping, stamped: bool) -> dict:
    return {"trail": read_id(field_of(op, "trail"), "trail")}


def _trail_remove(scene: Scene, op: Mapping) -> Scene:
    trails = scene.part(PART)
    if op["trail"] not in trails:
        raise OpRejected("not_found", f"trail={op['trail']!r} is not a trail of the scene")
    return with_part(scene, PART, {k: t for k, t in trails.items() if k != op["trail"]})


# -- the part -----------------------------------------------------------------------------------


def _to_wire(trails: Mapping[str, Trail]) -> dict:
    return {
        k: {
            "by": t.by,
            "color": list(t.color),
            "name": t.name,
            "node": t.node,
            "point": list(t.point),
        }
        for k, t in sorted(trails.items())
    }


def _from_wire(wire: Mapping) -> dict[str, Trail]:
    out = {}
    for k, t in wire.items():
        x, y, z = (float(v) for v in t["point"])
        r, g, b = (float(v) for v in t["color"])
        out[k] = Trail(str(t["node"]), (x, y, z), str(t["name"]), (r, g, b), str(t["by"]))
    return out


def _drop_node(trails: Mapping[str, Trail], node_id: str) -> Mapping[str, Trail]:
    if all(t.node != node_id for t in trails.values()):
        return trails
    return {k: t for k, t in trails.items() if t.node != node_id}


register_part(ScenePart(PART, {}, _to_wire, _from_wire, _drop_node))

OP_TYPES = (
    OpType("track.extend", ("track", "times", "poses"), _extend_schema, _extend, STAGE_ROLES),
    OpType(
        "trail.add",
        ("trail", "node", "point", "name", "color"),
        _trail_add_schema,
        _trail_add,
        STAGE_ROLES,
    ),
    OpType("trail.remove", ("trail",), _trail_only, _trail_remove, STAGE_ROLES),
)
