"""Op types of the shared timeline: keyframe tracks (``track.*``) and playback
(``playback.*``, docs/protocol.md section 6.4)."""

from __future__ import annotations

import math
from collections.abc import Mapping

from session.fields import (
    MAX_COORD,
    MAX_KEYFRAMES,
    MAX_LEAD,
    MAX_RATE,
    MIN_RATE,
    QUATERNION_TOLERANCE,
    OpRejected,
    field_of,
    read_bool,
    read_float,
    read_floats,
    read_id,
    read_list,
    read_time,
    type_of,
)
from session.optype import STAGE_ROLES, OpType, StampContext
from session.state import (
    Playback,
    Scene,
    Segment,
    Track,
    playback_position,
    replace,
    require_node,
)

MAX_TRACKS = 64

# -- tracks -------------------------------------------------------------------------------------


def read_keyframes(op: Mapping) -> dict:
    """The ``times`` and ``poses`` of a track op, checked (1..MAX_KEYFRAMES keyframes, times
    strictly increasing within the time bound, poses of 7 bounded floats with a unit
    quaternion)."""
    times = read_list(field_of(op, "times"), "times", 1, MAX_KEYFRAMES)
    times_out = tuple(read_time(t, f"times[{i}]") for i, t in enumerate(times))
    for i in range(1, len(times_out)):
        if times_out[i] <= times_out[i - 1]:
            raise OpRejected(
                "bad_value",
                f"times[{i}]={times_out[i]} is not after times[{i - 1}]={times_out[i - 1]}",
            )
    poses = read_list(field_of(op, "poses"), "poses", len(times_out), len(times_out))
    poses_out = []
    for i, pose in enumerate(poses):
        p = read_floats(pose, f"poses[{i}]", 7, -MAX_COORD, MAX_COORD)
        norm = math.sqrt(p[3] * p[3] + p[4] * p[4] + p[5] * p[5] + p[6] * p[6])
        if abs(norm - 1.0) > QUATERNION_TOLERANCE:
            raise OpRejected(
                "bad_value", f"poses[{i}] quaternion has norm {norm}; rigid poses need a unit one"
            )
        poses_out.append(p)
    return {"times": times_out, "poses": tuple(poses_out)}


def _track_add_schema(op: Mapping, stamped: bool) -> dict:
    return {
        "track": read_id(field_of(op, "track"), "track"),
        "node": read_id(field_of(op, "node"), "node"),
        **read_keyframes(op),
    }


def _track_add(scene: Scene, op: Mapping) -> Scene:
    if op["track"] in scene.tracks:
        raise OpRejected("exists", f"track={op['track']!r} already exists")
    if len(scene.tracks) >= MAX_TRACKS:
        raise OpRejected("limit", f"the scene already has {MAX_TRACKS} tracks")
    require_node(scene, op["node"])
    tracks = dict(scene.tracks)
    tracks[op["track"]] = Track(op["node"], op["times"], op["poses"])
    return replace(scene, tracks=tracks)


def _track_only(op: Mapping, stamped: bool) -> dict:
    return {"track": read_id(field_of(op, "track"), "track")}


def _track_remove(scene: Scene, op: Mapping) -> Scene:
    if op["track"] not in scene.tracks:
        raise OpRejected("not_found", f"track={op['track']!r} is not a track of the scene")
    return replace(scene, tracks={k: t for k, t in scene.tracks.items() if k != op["track"]})


# -- playback -----------------------------------------------------------------------------------


def _read_at(op: Mapping, stamped: bool) -> dict:
    """Optional schedule time of a playback command; the server always fills it in."""
    at = op.get("at")
    if at is None:
        if stamped:
            raise OpRejected("missing_field", f"{type_of(op)} needs field 'at' (server-stamped)")
        return {}
    return {"at": read_float(at, "at")}


def _stamp_at(record: dict, ctx: StampContext) -> None:
    """``at`` clamped to [ts, ts + MAX_LEAD]; a play without one starts ``play_lead`` later, so
    that every client can schedule the same frame."""
    lead = ctx.play_lead if record["type"] == "playback.play" else 0.0
    at = record.get("at")
    at = ctx.ts + lead if at is None else at
    record["at"] = min(max(at, ctx.ts), ctx.ts + MAX_LEAD)


def _schedule(
    scene: Scene, op: Mapping, playing: bool | None, position: float | None, rate: float | None
) -> Scene:
    """Start a new playback segment at ``op['at']``.

    Unchanged play state and rate come from the newest command (even if it has not taken effect
    yet: a seek right after a play keeps playing); the position is the timeline position at
    ``at`` (clamped to the tracks' end, or wrapped when looping), or the seek target; the motion
    in effect at ``at`` stays valid before it.
    """
    at = op["at"]
    if not op["ts"] <= at <= op["ts"] + MAX_LEAD:
        raise OpRejected(
            "out_of_range", f"at={at} is outside [ts, ts + {MAX_LEAD}] (ts={op['ts']})"
        )
    playback = scene.playback
    before = playback.segment_at(at)
    newest = playback.current
    segment = Segment(
        newest.playing if playing is None else playing,
        playback_position(scene, at) if position is None else position,
        newest.rate if rate is None else rate,
        at,
    )
    loop = op.get("loop", playback.loop)
    return replace(scene, playback=Playback(segment, before, loop))


def _play_schema(op: Mapping, stamped: bool) -> dict:
    out = _read_at(op, stamped)
    if "loop" in op:
        out["loop"] = read_bool(op["loop"], "loop")
    return out


def _seek_schema(op: Mapping, stamped: bool) -> dict:
    return {"position": read_time(field_of(op, "position"), "position"), **_read_at(op, stamped)}


def _rate_schema(op: Mapping, stamped: bool) -> dict:
    return {
        "rate": read_float(field_of(op, "rate"), "rate", MIN_RATE, MAX_RATE),
        **_read_at(op, stamped),
    }


def _playback(name: str, fields: tuple[str, ...], schema, apply) -> OpType:
    return OpType(
        name,
        fields,
        schema,
        apply,
        STAGE_ROLES,
        stamp=_stamp_at,
    )


OP_TYPES = (
    OpType(
        "track.add", ("track", "node", "times", "poses"), _track_add_schema, _track_add, STAGE_ROLES
    ),
    OpType("track.remove", ("track",), _track_only, _track_remove, STAGE_ROLES),
    _playback(
        "playback.play",
        ("at", "loop"),
        _play_schema,
        lambda scene, op: _schedule(scene, op, True, None, None),
    ),
    _playback(
        "playback.pause",
        ("at",),
        _read_at,
        lambda scene, op: _schedule(scene, op, False, None, None),
    ),
    _playback(
        "playback.seek",
        ("position", "at"),
        _seek_schema,
        lambda scene, op: _schedule(scene, op, None, op["position"], None),
    ),
    _playback(
        "playback.rate",
        ("rate", "at"),
        _rate_schema,
        lambda scene, op: _schedule(scene, op, None, None, op["rate"]),
    ),
)
