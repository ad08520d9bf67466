"""The pure scene core: validation table, purity, canonical encoding, playback, permissions,
a seeded fake network around the real Room (no transport), and a replay state machine."""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import random

import msgpack
import numpy as np
import pytest
from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from session.clock import ManualClock
from session.ops import IDENTITY, OpRejected, validate
from session.room import Room
from session.scene import (
    EMPTY_SCENE,
    apply,
    authorize,
    encode_scene,
    scene_from_wire,
    scene_hash,
    scene_to_wire,
)
from session.store import MemoryOpLog
from session.timeline import node_matrix, playback_position, track_pose

SHA = "ab" * 32
SHA2 = "cd" * 32
INFO = {"n_vertices": 10, "n_edges": 20, "n_patches": 30}


class Log:
    """Stamps ops the way the server does (seq, ts, by) and applies them."""

    def __init__(self, ts: float = 100.0) -> None:
        self.scene = EMPTY_SCENE
        self.seq = 0
        self.ts = ts
        self.records: list[dict] = []

    def stamp(self, op: dict, by: str = "p-host", **extra) -> dict:
        record = dict(op, **extra)
        if record["type"] == "node.add":
            record.setdefault("model_info", INFO)
        if record["type"].startswith("playback.") and "at" not in record:
            record["at"] = self.ts
        record.update(seq=self.seq + 1, ts=self.ts, by=by, client=None, cseq=None)
        return record

    def do(self, op: dict, by: str = "p-host", **extra) -> dict:
        record = self.stamp(op, by, **extra)
        self.scene = apply(self.scene, record)
        self.seq += 1
        self.records.append(record)
        return record


def base_log() -> Log:
    log = Log()
    for pid, role in (("p-host", "host"), ("p-ed", "editor"), ("p-view", "viewer")):
        log.do(
            {"type": "participant.join", "participant": pid, "name": pid, "role": role},
            by="@server",
        )
    log.do({"type": "node.add", "node": "n1", "model": SHA})
    log.do(
        {"type": "annotation.add", "annotation": "a1", "anchor": ["n1", 3, 0.5, 0.5], "text": "hi"}
    )
    return log


NAN_T = [1.0, 0.0, 0.0, float("nan"), *list(IDENTITY[4:])]

# (id, op, code, text in message): every rejection path in one table.
REJECTIONS = [
    ("not-a-map", ["node.add"], "wrong_type", "is not a map"),
    ("unknown-type", {"type": "node.explode"}, "unknown_type", "node.explode"),
    (
        "unknown-field",
        {"type": "node.opacity", "node": "n1", "opacity": 1, "opactiy": 1},
        "unknown_field",
        "opactiy",
    ),
    ("missing-field", {"type": "node.opacity", "node": "n1"}, "missing_field", "'opacity'"),
    (
        "transform-nan",
        {"type": "node.transform", "node": "n1", "transform": NAN_T},
        "not_finite",
        "transform[3]=nan is not finite",
    ),
    (
        "transform-inf",
        {"type": "node.transform", "node": "n1", "transform": [float("inf"), *list(IDENTITY[1:])]},
        "not_finite",
        "transform[0]=inf",
    ),
    (
        "transform-short",
        {"type": "node.transform", "node": "n1", "transform": [1.0] * 15},
        "out_of_range",
        "transform has 15 items",
    ),
    (
        "transform-string",
        {"type": "node.transform", "node": "n1", "transform": ["1", *list(IDENTITY[1:])]},
        "wrong_type",
        "transform[0]='1'",
    ),
    (
        "transform-bool",
        {"type": "node.transform", "node": "n1", "transform": [True, *list(IDENTITY[1:])]},
        "wrong_type",
        "transform[0]",
    ),
    (
        "transform-projective",
        {
            "type": "node.transform",
            "node": "n1",
            "transform": [*list(IDENTITY[:12]), 0.0, 0.0, 1.0, 1.0],
        },
        "bad_value",
        "transform[14]=1.0 must be 0.0",
    ),
    (
        "transform-singular",
        {"type": "node.transform", "node": "n1", "transform": [0.0] * 15 + [1.0]},
        "bad_value",
        "singular",
    ),
    (
        "node-unknown",
        {"type": "node.transform", "node": "zz", "transform": list(IDENTITY)},
        "not_found",
        "node='zz'",
    ),
    ("node-bad-id", {"type": "node.remove", "node": "a b"}, "bad_value", "is not an id"),
    ("node-exists", {"type": "node.add", "node": "n1", "model": SHA}, "exists", "n1"),
    ("model-not-sha", {"type": "node.add", "node": "n2", "model": "xyz"}, "bad_value", "sha256"),
    (
        "parent-unknown",
        {"type": "node.add", "node": "n2", "model": SHA, "parent": "zz"},
        "not_found",
        "parent='zz'",
    ),
    (
        "opacity-range",
        {"type": "node.opacity", "node": "n1", "opacity": 1.5},
        "out_of_range",
        "opacity=1.5",
    ),
    (
        "color-length",
        {"type": "node.color", "node": "n1", "color": [1, 1]},
        "out_of_range",
        "color has 2 items",
    ),
    (
        "visible-int",
        {"type": "node.visibility", "node": "n1", "visible": 1},
        "wrong_type",
        "visible=1",
    ),
    (
        "move-index-range",
        {"type": "lattice.move", "node": "n1", "indices": [10], "positions": [[0, 0, 0]]},
        "out_of_range",
        "indices[0]=10",
    ),
    (
        "move-index-repeat",
        {
            "type": "lattice.move",
            "node": "n1",
            "indices": [1, 1],
            "positions": [[0, 0, 0], [1, 1, 1]],
        },
        "bad_value",
        "indices[1]=1",
    ),
    (
        "move-position-nan",
        {"type": "lattice.move", "node": "n1", "indices": [1], "positions": [[0, float("nan"), 0]]},
        "not_finite",
        "positions[0][1]",
    ),
    (
        "move-count",
        {"type": "lattice.move", "node": "n1", "indices": [1, 2], "positions": [[0, 0, 0]]},
        "out_of_range",
        "positions has 1 items",
    ),
    (
        "weight-range",
        {
            "type": "lattice.weights",
            "node": "n1",
            "target": "edge",
            "indices": [3],
            "weights": [1.2],
        },
        "out_of_range",
        "weights[0]=1.2",
    ),
    (
        "weight-edge-index",
        {
            "type": "lattice.weights",
            "node": "n1",
            "target": "edge",
            "indices": [20],
            "weights": [0.5],
        },
        "out_of_range",
        "indices[0]=20",
    ),
    (
        "weight-target",
        {
            "type": "lattice.weights",
            "node": "n1",
            "target": "face",
            "indices": [1],
            "weights": [0.5],
        },
        "bad_value",
        "target='face'",
    ),
    (
        "track-times",
        {
            "type": "track.add",
            "track": "t",
            "node": "n1",
            "times": [0, 1, 1],
            "poses": [[0, 0, 0, 1, 0, 0, 0]] * 3,
        },
        "bad_value",
        "times[2]=1.0",
    ),
    (
        "track-quaternion",
        {
            "type": "track.add",
            "track": "t",
            "node": "n1",
            "times": [0],
            "poses": [[0, 0, 0, 2, 0, 0, 0]],
        },
        "bad_value",
        "poses[0] quaternion",
    ),
    (
        "track-node",
        {
            "type": "track.add",
            "track": "t",
            "node": "zz",
            "times": [0],
            "poses": [[0, 0, 0, 1, 0, 0, 0]],
        },
        "not_found",
        "node='zz'",
    ),
    (
        "anchor-patch",
        {"type": "annotation.add", "annotation": "a2", "anchor": ["n1", 30, 0, 0], "text": "x"},
        "out_of_range",
        "patch=30",
    ),
    (
        "anchor-u",
        {"type": "annotation.add", "annotation": "a2", "anchor": ["n1", 0, 1.5, 0], "text": "x"},
        "out_of_range",
        "anchor[2]=1.5",
    ),
    (
        "anchor-node",
        {"type": "annotation.add", "annotation": "a2", "anchor": ["zz", 0, 0, 0], "text": "x"},
        "not_found",
        "anchor='zz'",
    ),
    (
        "annotation-exists",
        {"type": "annotation.add", "annotation": "a1", "anchor": ["n1", 0, 0, 0], "text": "x"},
        "exists",
        "a1",
    ),
    (
        "annotation-text",
        {
            "type": "annotation.add",
            "annotation": "a2",
            "anchor": ["n1", 0, 0, 0],
            "text": "x" * 2001,
        },
        "too_long",
        "2001 characters",
    ),
    (
        "annotation-edit-empty",
        {"type": "annotation.edit", "annotation": "a1"},
        "missing_field",
        "'text', 'anchor' or 'anchors'",
    ),
    (
        "measure-kind",
        {
            "type": "annotation.add",
            "annotation": "m",
            "anchor": ["n1", 0, 0, 0],
            "text": "",
            "kind": "volume",
            "anchors": [],
        },
        "bad_value",
        "kind='volume' is not one of note, distance, angle",
    ),
    (
        "measure-anchor-count",
        {
            "type": "annotation.add",
            "annotation": "m",
            "anchor": ["n1", 0, 0, 0],
            "text": "",
            "kind": "angle",
            "anchors": [["n1", 1, 0, 0]],
        },
        "out_of_range",
        "anchors has 1 items; expected 2..2",
    ),
    (
        "measure-no-anchors",
        {
            "type": "annotation.add",
            "annotation": "m",
            "anchor": ["n1", 0, 0, 0],
            "text": "",
            "kind": "distance",
        },
        "missing_field",
        "needs field 'anchors'",
    ),
    (
        "note-with-anchors",
        {
            "type": "annotation.add",
            "annotation": "m",
            "anchor": ["n1", 0, 0, 0],
            "text": "",
            "anchors": [["n1", 1, 0, 0]],
        },
        "out_of_range",
        "anchors has 1 items; expected 0..0",
    ),
    (
        "measure-anchor-patch",
        {
            "type": "annotation.add",
            "annotation": "m",
            "anchor": ["n1", 0, 0, 0],
            "text": "",
            "kind": "distance",
            "anchors": [["n1", 30, 0, 0]],
        },
        "out_of_range",
        "anchors[0] patch=30",
    ),
    (
        "measure-anchor-u",
        {
            "type": "annotation.add",
            "annotation": "m",
            "anchor": ["n1", 0, 0, 0],
            "text": "",
            "kind": "distance",
            "anchors": [["n1", 0, 0, float("nan")]],
        },
        "not_finite",
        "anchors[0][3]=nan",
    ),
    (
        "note-edit-anchors",
        {"type": "annotation.edit", "annotation": "a1", "anchors": [["n1", 1, 0, 0]]},
        "out_of_range",
        "a note has 0",
    ),
    (
        "incision-edit-empty",
        {"type": "incision.edit", "incision": "zz"},
        "missing_field",
        "'points' or 'closed'",
    ),
    (
        "incision-edit-unknown",
        {"type": "incision.edit", "incision": "zz", "closed": True},
        "not_found",
        "incision='zz'",
    ),
    (
        "lock-type",
        {"type": "node.lock", "node": "n1", "locked": 1},
        "wrong_type",
        "locked=1",
    ),
    ("lock-node", {"type": "node.lock", "node": "zz", "locked": True}, "not_found", "node='zz'"),
    ("annotation-unknown", {"type": "annotation.remove", "annotation": "zz"}, "not_found", "zz"),
    (
        "incision-points",
        {"type": "incision.add", "incision": "i", "node": "n1", "points": [[0, 0, 0]]},
        "out_of_range",
        "points has 1 items",
    ),
    (
        "incision-patch",
        {"type": "incision.add", "incision": "i", "node": "n1", "points": [[0, 0, 0], [99, 0, 0]]},
        "out_of_range",
        "points[1] patch=99",
    ),
    ("chat-empty", {"type": "chat.post", "text": "   "}, "bad_value", "text is empty"),
    (
        "role-unknown",
        {"type": "role.grant", "participant": "p-ed", "role": "god"},
        "bad_value",
        "role='god'",
    ),
    ("participant-unknown", {"type": "role.revoke", "participant": "p-zz"}, "not_found", "p-zz"),
    ("rate-range", {"type": "playback.rate", "rate": 100}, "out_of_range", "rate=100.0"),
    ("seek-negative", {"type": "playback.seek", "position": -1}, "out_of_range", "position=-1"),
    # Values that are finite, pass a naive check, and would blank a model for everyone.
    (
        "transform-huge",  # its determinant is nan: inf * 0
        {"type": "node.transform", "node": "n1", "transform": [1e200, *IDENTITY[1:]]},
        "out_of_range",
        "transform[0]=1e+200 is outside [-1000000.0, 1000000.0]",
    ),
    (
        "transform-huge-translation",
        {"type": "node.transform", "node": "n1", "transform": [*IDENTITY[:3], 1e9, *IDENTITY[4:]]},
        "out_of_range",
        "transform[3]=1000000000.0",
    ),
    (
        "transform-singular",
        {
            "type": "node.transform",
            "node": "n1",
            "transform": [1e-5, *IDENTITY[1:5], 1e-5, *IDENTITY[6:10], 1e-5, *IDENTITY[11:]],
        },
        "bad_value",
        "transform is singular",
    ),
    (
        "move-huge",
        {"type": "lattice.move", "node": "n1", "indices": [0], "positions": [[1e308, 0, 0]]},
        "out_of_range",
        "positions[0][0]=1e+308",
    ),
    (
        "track-time-huge",
        {
            "type": "track.add",
            "track": "t",
            "node": "n1",
            "times": [0, 1e300],
            "poses": [[0, 0, 0, 1, 0, 0, 0], [0, 0, 0, 1, 0, 0, 0]],
        },
        "out_of_range",
        "times[1]=1e+300",
    ),
    (
        "track-pose-huge",
        {
            "type": "track.add",
            "track": "t",
            "node": "n1",
            "times": [0],
            "poses": [[1e12, 0, 0, 1, 0, 0, 0]],
        },
        "out_of_range",
        "poses[0][0]=1000000000000.0",
    ),
    ("seek-huge", {"type": "playback.seek", "position": 1e308}, "out_of_range", "position=1e+308"),
    (
        "reserved-id",
        {"type": "role.grant", "participant": "@server", "role": "host"},
        "bad_value",
        "reserved",
    ),
]


@pytest.mark.parametrize(
    ("op", "code", "text"), [r[1:] for r in REJECTIONS], ids=[r[0] for r in REJECTIONS]
)
def test_rejections(op, code, text):
    log = base_log()
    record = log.stamp(op) if isinstance(op, dict) and isinstance(op.get("type"), str) else op
    assert_rejected(log, record, code, text)


def assert_rejected(log: Log, record, code: str, text: str) -> None:
    """Applying ``record`` to the log's scene is refused with ``code`` and a message holding
    ``text``, and changes nothing (the rejection tables of every op module use it)."""
    before = encode_scene(log.scene)
    with pytest.raises(OpRejected) as info:
        apply(log.scene, record)
    assert info.value.code == code
    assert text in info.value.message, info.value.message
    assert encode_scene(log.scene) == before  # nothing changed


def test_stamped_fields_are_server_only():
    with pytest.raises(OpRejected, match="field 'ts' is set by the server"):
        validate({"type": "chat.post", "text": "x", "ts": 1.0}, stamped=False)
    with pytest.raises(OpRejected, match="'model_info' is set by the server"):
        validate({"type": "node.add", "node": "n", "model": SHA, "model_info": INFO}, stamped=False)
    with pytest.raises(OpRejected, match="needs field 'seq'"):
        validate({"type": "chat.post", "text": "x"}, stamped=True)


def test_playback_at_must_follow_ts():
    log = base_log()
    with pytest.raises(OpRejected, match=r"at=50\.0 is outside"):
        apply(log.scene, log.stamp({"type": "playback.play"}, at=50.0))


def test_apply_is_pure_and_shares_untouched_parts():
    log = base_log()
    scene = log.scene
    before = encode_scene(scene)
    after = apply(scene, log.stamp({"type": "node.opacity", "node": "n1", "opacity": 0.5}))
    assert encode_scene(scene) == before
    assert after.nodes["n1"].opacity == 0.5 and scene.nodes["n1"].opacity == 1.0
    assert after.annotations is scene.annotations  # untouched parts are shared


def test_ints_and_floats_give_the_same_scene():
    a, b = base_log(), base_log()
    a.do(
        {
            "type": "node.transform",
            "node": "n1",
            "transform": [1, 0, 0, 5, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1],
        }
    )
    b.do(
        {
            "type": "node.transform",
            "node": "n1",
            "transform": [
                *(1.0, 0.0, 0.0, 5.0),
                *(0.0, 1.0, 0.0, 0.0),
                *(0.0, 0.0, 1.0, 0.0),
                *(0.0, 0.0, 0.0, 1.0),
            ],
        }
    )
    assert scene_hash(a.scene) == scene_hash(b.scene)


def full_log() -> Log:
    log = base_log()
    log.do(
        {
            "type": "node.add",
            "node": "n2",
            "model": SHA2,
            "parent": "n1",
            "name": "child",
            "color": [0.1, 0.2, 0.3],
        }
    )
    log.do(
        {
            "type": "lattice.move",
            "node": "n1",
            "indices": [4, 2],
            "positions": [[1, 2, 3], [4, 5, 6]],
        }
    )
    log.do(
        {
            "type": "lattice.weights",
            "node": "n1",
            "target": "vertex",
            "indices": [0],
            "weights": [0.25],
        }
    )
    log.do(
        {
            "type": "lattice.weights",
            "node": "n1",
            "target": "edge",
            "indices": [19],
            "weights": [0.0],
        }
    )
    log.do(
        {
            "type": "track.add",
            "track": "jaw",
            "node": "n1",
            "times": [0.0, 1.0],
            "poses": [[0, 0, 0, 1, 0, 0, 0], [10, 0, 0, 0, 1, 0, 0]],
        }
    )
    log.do(
        {
            "type": "incision.add",
            "incision": "cut",
            "node": "n1",
            "points": [[0, 0.1, 0.2], [1, 0.3, 0.4]],
            "closed": True,
        }
    )
    log.do({"type": "chat.post", "text": "héllo ✓"})
    log.do({"type": "playback.play", "loop": True})
    log.do({"type": "role.grant", "participant": "p-view", "role": "editor"})
    return log


def test_canonical_encoding_round_trips():
    scene = full_log().scene
    data = encode_scene(scene)
    wire = msgpack.unpackb(data, raw=False)
    again = scene_from_wire(wire)
    assert encode_scene(again) == data
    assert scene_hash(again) == scene_hash(scene)
    assert list(wire) == sorted(wire)  # keys sorted at the top (and below, by construction)
    assert wire == scene_to_wire(scene)


def test_node_remove_takes_its_anchors_along():
    log = full_log()
    with pytest.raises(OpRejected, match="has children"):
        apply(log.scene, log.stamp({"type": "node.remove", "node": "n1"}))
    log.do({"type": "node.remove", "node": "n2"})
    log.do({"type": "node.remove", "node": "n1"})
    assert not log.scene.annotations and not log.scene.incisions and not log.scene.tracks


def test_measurements_locks_and_incision_edits_encode_only_when_used():
    log = base_log()
    plain = scene_to_wire(log.scene)
    assert set(plain["annotations"]["a1"]) == {"anchor", "by", "created", "edited", "text"}
    assert "locked" not in plain["nodes"]["n1"]
    log.do({"type": "node.add", "node": "n2", "model": SHA2})
    log.do(
        {"type": "annotation.add", "annotation": "d", "anchor": ["n1", 0, 0.1, 0.2], "text": "",
         "kind": "distance", "anchors": [["n2", 5, 0.5, 0.5]]}
    )  # fmt: skip
    log.do(
        {"type": "annotation.add", "annotation": "g", "anchor": ["n1", 0, 0, 0], "text": "gonial",
         "kind": "angle", "anchors": [["n1", 1, 0, 0], ["n1", 2, 1, 1]]}
    )  # fmt: skip
    log.do(
        {
            "type": "annotation.edit",
            "annotation": "g",
            "anchors": [["n1", 4, 0, 0], ["n1", 5, 1, 1]],
        }
    )
    log.do({"type": "node.lock", "node": "n1", "locked": True})
    log.do(
        {"type": "incision.add", "incision": "i", "node": "n1", "points": [[0, 0, 0], [1, 1, 1]]}
    )
    log.do({"type": "incision.edit", "incision": "i", "closed": True})
    log.do({"type": "incision.edit", "incision": "i", "points": [[2, 0, 0], [3, 0, 0], [4, 0, 0]]})
    wire = scene_to_wire(log.scene)
    assert wire["annotations"]["d"]["kind"] == "distance"
    assert wire["annotations"]["d"]["anchors"] == [["n2", 5, 0.5, 0.5]]
    assert wire["annotations"]["g"]["anchors"][0] == ["n1", 4, 0.0, 0.0]
    assert list(wire["annotations"]["g"]) == sorted(wire["annotations"]["g"])
    assert wire["nodes"]["n1"]["locked"] is True and list(wire["nodes"]["n1"]) == sorted(
        wire["nodes"]["n1"]
    )
    assert wire["incisions"]["i"]["closed"] is True and len(wire["incisions"]["i"]["points"]) == 3
    data = encode_scene(log.scene)
    assert encode_scene(scene_from_wire(msgpack.unpackb(data, raw=False))) == data
    log.do({"type": "node.lock", "node": "n1", "locked": False})
    assert "locked" not in scene_to_wire(log.scene)["nodes"]["n1"]
    # A measurement goes with either of the nodes it is anchored on.
    log.do({"type": "node.remove", "node": "n2"})
    assert set(log.scene.annotations) == {"a1", "g"}


def test_chat_keeps_the_newest_messages():
    log = base_log()
    for i in range(210):
        log.do({"type": "chat.post", "text": f"m{i}"})
    assert len(log.scene.chat) == 200 and log.scene.chat[-1].text == "m209"
    assert log.scene.chat_total == 210


def test_playback_positions_follow_server_time():
    log = base_log()
    log.do(
        {
            "type": "track.add",
            "track": "t",
            "node": "n1",
            "times": [0.0, 4.0],
            "poses": [[0, 0, 0, 1, 0, 0, 0], [8, 0, 0, 1, 0, 0, 0]],
        }
    )
    log.ts = 100.0
    log.do({"type": "playback.play"}, at=100.5)  # scheduled with a lead
    scene = log.scene
    assert playback_position(scene, 100.2) == 0.0  # not started yet
    assert playback_position(scene, 101.5) == pytest.approx(1.0)
    log.ts = 101.5
    log.do({"type": "playback.rate", "rate": 2.0})
    assert playback_position(log.scene, 102.0) == pytest.approx(2.0)
    log.ts = 102.0
    log.do({"type": "playback.pause"}, at=102.25)  # keeps moving until it takes effect
    assert playback_position(log.scene, 102.1) == pytest.approx(2.2)
    assert playback_position(log.scene, 110.0) == pytest.approx(2.5)
    log.ts = 103.0
    log.do({"type": "playback.seek", "position": 3.0})  # paused: stays paused at 3
    assert playback_position(log.scene, 200.0) == pytest.approx(3.0)
    assert node_matrix(log.scene, "n1", 200.0)[0, 3] == pytest.approx(6.0)  # pose lerp
    log.ts = 200.0
    log.do({"type": "playback.play", "loop": True})
    assert playback_position(log.scene, 200.5) == pytest.approx(0.0)  # 3 + 2 * 0.5 wraps at 4


def test_a_segment_starts_at_the_timeline_position_not_the_raw_one():
    """docs/protocol.md 6.4: a command's position is the timeline position at ``at``, clamped
    to [0, D] (or wrapped when looping), so a client that follows the document agrees."""
    log = base_log()
    log.do(
        {
            "type": "track.add",
            "track": "t",
            "node": "n1",
            "times": [0.0, 1.0],
            "poses": [[0, 0, 0, 1, 0, 0, 0], [1, 0, 0, 1, 0, 0, 0]],
        }
    )
    log.ts = 10.0
    log.do({"type": "playback.play"}, at=10.0)
    log.ts = 11.355
    log.do({"type": "playback.pause"})  # ran past D = 1.0
    assert log.scene.playback.current.position == 1.0
    log.do({"type": "playback.play", "loop": True}, at=11.355)
    log.ts = 13.0
    log.do({"type": "playback.pause"})  # 1.0 + 1.645, wrapped
    assert log.scene.playback.current.position == pytest.approx(0.645)


def test_track_pose_slerps_rotations():
    log = base_log()
    half = [0, 0, 0, math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)]  # 90 deg about z
    log.do(
        {
            "type": "track.add",
            "track": "t",
            "node": "n1",
            "times": [0.0, 1.0],
            "poses": [[0, 0, 0, 1, 0, 0, 0], half],
        }
    )
    m = track_pose(log.scene.tracks["t"], 0.5)
    assert m[:3, :3] @ np.array([1.0, 0, 0]) == pytest.approx(
        [math.cos(math.pi / 4), math.sin(math.pi / 4), 0]
    )


ROLE_MATRIX = {
    # op type: roles allowed (written out here independently of ops.OP_ROLES)
    "node.add": "host presenter bot",
    "node.transform": "host presenter editor bot",
    "lattice.move": "host presenter editor bot",
    "track.add": "host presenter bot",
    "playback.play": "host presenter bot",
    "annotation.add": "host presenter editor bot",
    "chat.post": "host presenter editor viewer bot",
    "role.grant": "host",
    "participant.kick": "host",
    "participant.join": "",
}


def test_authorize_uses_the_scene_role():
    log = base_log()
    ops = {
        "node.add": {"type": "node.add", "node": "n9", "model": SHA},
        "node.transform": {"type": "node.transform", "node": "n1", "transform": list(IDENTITY)},
        "lattice.move": {
            "type": "lattice.move",
            "node": "n1",
            "indices": [1],
            "positions": [[0, 0, 0]],
        },
        "track.add": {
            "type": "track.add",
            "track": "t",
            "node": "n1",
            "times": [0],
            "poses": [[0, 0, 0, 1, 0, 0, 0]],
        },
        "playback.play": {"type": "playback.play"},
        "annotation.add": {
            "type": "annotation.add",
            "annotation": "a9",
            "anchor": ["n1", 0, 0, 0],
            "text": "x",
        },
        "chat.post": {"type": "chat.post", "text": "x"},
        "role.grant": {"type": "role.grant", "participant": "p-view", "role": "editor"},
        "participant.kick": {"type": "participant.kick", "participant": "p-view"},
        "participant.join": {
            "type": "participant.join",
            "participant": "p-z",
            "name": "z",
            "role": "host",
        },
    }
    for role in ("host", "presenter", "editor", "viewer", "bot"):
        log.do(
            {"type": "participant.join", "participant": f"p-{role}2", "name": role, "role": role},
            by="@server",
        )
        for kind, op in ops.items():
            allowed = role in ROLE_MATRIX[kind].split()
            op = validate(op, stamped=False)
            if allowed:
                authorize(log.scene, f"p-{role}2", op)
            else:
                with pytest.raises(OpRejected, match="may not send"):
                    authorize(log.scene, f"p-{role}2", op)
    # Editors may change only their own annotations; a grant takes effect at once.
    edit = validate({"type": "annotation.edit", "annotation": "a1", "text": "y"}, stamped=False)
    with pytest.raises(OpRejected, match="only change its own"):
        authorize(log.scene, "p-ed", edit)
    log.do({"type": "role.grant", "participant": "p-ed", "role": "presenter"})
    authorize(log.scene, "p-ed", edit)
    # A host may not kick, revoke or re-grant itself (a self-grant to viewer locks it out).
    for op in (
        {"type": "participant.kick", "participant": "p-host"},
        {"type": "role.revoke", "participant": "p-host"},
        {"type": "role.grant", "participant": "p-host", "role": "viewer"},
        {"type": "role.grant", "participant": "p-host", "role": "host"},
    ):
        with pytest.raises(OpRejected, match="may not target yourself"):
            authorize(log.scene, "p-host", validate(op, stamped=False))
    log.do({"type": "participant.kick", "participant": "p-ed"})
    with pytest.raises(OpRejected, match="not in this session"):
        authorize(log.scene, "p-ed", validate({"type": "chat.post", "text": "x"}, stamped=False))
    with pytest.raises(OpRejected, match="was kicked"):
        log.do(
            {"type": "participant.join", "participant": "p-ed", "name": "x", "role": "host"},
            by="@server",
        )


# -- seeded fake network around the real Room (no transport) -----------------------------------


class FakeClient:
    """A client mirror fed by the 'network' in PRNG order; resends unacked ops on reconnect."""

    def __init__(self, name: str) -> None:
        self.pid = f"p-{name}"
        self.client = f"c-{name}"
        self.scene = EMPTY_SCENE
        self.seq = 0
        self.inbox: list[bytes] = []
        self.next_cseq = 1
        self.unacked: dict[int, dict] = {}
        self.acked: dict[int, int] = {}
        self.online = True

    def receive(self, data: bytes) -> None:
        record = msgpack.unpackb(data, raw=False)
        if record["seq"] <= self.seq:
            return
        assert record["seq"] == self.seq + 1, "gap in the fake network"
        self.scene = apply(self.scene, record)
        self.seq = record["seq"]


def random_op(rng: random.Random, client: FakeClient, scene) -> dict:
    nodes = sorted(scene.nodes)
    choice = rng.random()
    if choice < 0.15 or not nodes:
        return {"type": "node.add", "node": f"n{rng.randrange(6)}", "model": SHA}
    node = rng.choice(nodes)
    if choice < 0.45:
        t = list(IDENTITY)
        t[3], t[7] = rng.uniform(-50, 50), rng.uniform(-50, 50)
        return {"type": "node.transform", "node": node, "transform": t}
    if choice < 0.6:
        return {
            "type": "annotation.add",
            "annotation": f"a{rng.randrange(10)}",
            "anchor": [node, rng.randrange(30), rng.random(), rng.random()],
            "text": "note",
        }
    if choice < 0.7:
        return {
            "type": "lattice.move",
            "node": node,
            "indices": [rng.randrange(10)],
            "positions": [[rng.random(), rng.random(), rng.random()]],
        }
    if choice < 0.8:
        return {"type": "node.remove", "node": node}
    if choice < 0.9:
        return {"type": "chat.post", "text": f"{client.pid} says {rng.randrange(1000)}"}
    return {"type": "playback.seek", "position": rng.uniform(0, 10)}


async def run_fake_network(seed: int, steps: int = 400, n_clients: int = 4) -> None:
    rng = random.Random(seed)
    store = MemoryOpLog()
    await store.create_session("s", created=0.0)
    clock = ManualClock(1000.0)
    room = await Room.open("s", store, clock, lambda kind, sha: INFO)
    clients = [FakeClient(str(i)) for i in range(n_clients)]
    for c in clients:
        room.submit_system(
            {"type": "participant.join", "participant": c.pid, "name": c.pid, "role": "presenter"}
        )
    delivered = 0  # committed records already pushed into inboxes
    for _ in range(steps):
        clock.advance(rng.uniform(0, 0.05))
        client = rng.choice(clients)
        action = rng.random()
        if action < 0.45 and client.online:
            op = random_op(rng, client, room.scene)
            cseq = client.next_cseq
            client.next_cseq += 1
            client.unacked[cseq] = op
            if rng.random() < 0.9:  # else the request is lost on the way
                try:
                    seq, _ = room.offer(client.pid, client.client, cseq, op)
                except OpRejected:
                    client.unacked.pop(cseq)
                    continue
                if rng.random() < 0.8:  # else the ack is lost
                    await room.wait_committed(seq)
                    client.acked[cseq] = seq
                    client.unacked.pop(cseq)
        elif action < 0.55 and client.online:
            client.online = False
            client.inbox.clear()  # undelivered frames die with the connection
        elif action < 0.7 and not client.online:
            client.online = True
            await room.wait_committed(room.head)
            if rng.random() < 0.5:  # resume from the tail
                for record in await store.read("s", client.seq):
                    client.receive(record.data)
            else:  # fresh snapshot
                client.scene, client.seq = room.committed_scene, room.committed
            for cseq, op in sorted(client.unacked.items()):  # resend everything unacked
                try:
                    seq, _ = room.offer(client.pid, client.client, cseq, op)
                except OpRejected:
                    client.unacked.pop(cseq)
                    continue
                await room.wait_committed(seq)
                client.acked[cseq] = seq
                client.unacked.pop(cseq)
        else:
            await asyncio.sleep(0)  # let the committer run
        new = await store.read("s", delivered)
        for record in new:
            for c in clients:
                if c.online:
                    c.inbox.append(record.data)
        delivered += len(new)
        for c in clients:  # deliver a random prefix of each inbox
            k = rng.randrange(len(c.inbox) + 1)
            for data in c.inbox[:k]:
                c.receive(data)
            del c.inbox[:k]
    await room.wait_committed(room.head)
    for c in clients:  # heal the network
        for record in await store.read("s", c.seq):
            c.receive(record.data)
    replay = EMPTY_SCENE
    seen: dict[tuple, int] = {}
    for record in await store.read("s", 0):
        op = msgpack.unpackb(record.data, raw=False)
        replay = apply(replay, op)
        if op["client"] is not None:
            key = (op["by"], op["client"], op["cseq"])
            assert key not in seen, f"{key} applied twice"
            seen[key] = op["seq"]
    server_hash = scene_hash(room.committed_scene)
    assert scene_hash(replay) == server_hash
    for c in clients:
        assert scene_hash(c.scene) == server_hash
        for cseq, seq in c.acked.items():
            assert seen[(c.pid, c.client, cseq)] == seq  # every ack names the applied op
    await room.close()


# LATTICE_EXTENSIVE=1 runs many more seeds and steps.
EXTENSIVE = os.environ.get("LATTICE_EXTENSIVE") == "1"


@pytest.mark.asyncio
@pytest.mark.parametrize("seed", range(40) if EXTENSIVE else range(3))
async def test_fake_network_converges(seed):
    await run_fake_network(seed, steps=5000 if EXTENSIVE else 600)


# -- replay(log) == live state ------------------------------------------------------------------


class ReplayMachine(RuleBasedStateMachine):
    """Random valid and invalid ops; the live scene always equals a replay of the accepted log."""

    @initialize()
    def start(self):
        self.log = base_log()

    def _try(self, op: dict) -> None:
        with contextlib.suppress(OpRejected):
            self.log.do(op)

    @rule(node=st.sampled_from(["n1", "n2", "n3"]), x=st.floats(-1e3, 1e3))
    def transform(self, node, x):
        t = list(IDENTITY)
        t[3] = x
        self._try({"type": "node.transform", "node": node, "transform": t})

    @rule(node=st.sampled_from(["n2", "n3"]), parent=st.sampled_from([None, "n1", "n2"]))
    def add(self, node, parent):
        self._try({"type": "node.add", "node": node, "model": SHA, "parent": parent})

    @rule(node=st.sampled_from(["n1", "n2", "n3"]))
    def remove(self, node):
        self._try({"type": "node.remove", "node": node})

    @rule(
        ann=st.sampled_from(["a1", "a2"]),
        patch=st.integers(0, 40),
        u=st.floats(0, 1),
        v=st.floats(0, 1),
    )
    def annotate(self, ann, patch, u, v):
        self._try(
            {
                "type": "annotation.add",
                "annotation": ann,
                "anchor": ["n1", patch, u, v],
                "text": "t",
            }
        )

    @rule(text=st.text(min_size=0, max_size=20))
    def chat(self, text):
        self._try({"type": "chat.post", "text": text})

    @rule(at=st.floats(0, 2), rate=st.floats(0.01, 20))
    def playback(self, at, rate):
        self.log.ts += 0.5
        self._try({"type": "playback.rate", "rate": rate, "at": self.log.ts + at})
        self._try({"type": "playback.play", "at": self.log.ts + at})

    @invariant()
    def replay_matches(self):
        replay = EMPTY_SCENE
        for record in self.log.records:
            replay = apply(replay, record)
        assert encode_scene(replay) == encode_scene(self.log.scene)
        assert scene_hash(scene_from_wire(scene_to_wire(replay))) == scene_hash(replay)


ReplayMachine.TestCase.settings = settings(
    max_examples=25, stateful_step_count=25, derandomize=True, deadline=None
)
TestReplay = pytest.mark.slow(ReplayMachine.TestCase)
