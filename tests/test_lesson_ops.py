"""The lesson op types (session/optypes/lesson.py) in the pure scene core: a table of bad values
per op, what each op does to the scene (nodes shown, the timeline segment, the current step),
who may send them, and the part's canonical encoding."""

from __future__ import annotations

import math

import pytest

from session.ops import OpRejected, validate
from session.optypes.lesson import MAX_STEPS, lesson_of
from session.scene import EMPTY_SCENE, apply, authorize, encode_scene, scene_from_wire, scene_hash
from session.state import playback_position, scene_to_wire
from tests.test_scene import assert_rejected

SHA = "ab" * 32
INFO = {"n_vertices": 10, "n_edges": 20, "n_patches": 30}
CAM = {"eye": [0, -300, 20], "target": [0, 0, 0], "up": [0, 0, 1], "fov": 30}
POSE = [0, 0, 0, 1, 0, 0, 0]


class Log:
    """Stamps ops the way the server does (``model_info``, ``at``) and applies them."""

    def __init__(self) -> None:
        self.scene = EMPTY_SCENE
        self.seq = 0
        self.ts = 100.0

    def stamp(self, op: dict, by: str = "p-host", **extra) -> dict:
        record = dict(op, **extra)
        if record.get("type") == "node.add":
            record.setdefault("model_info", INFO)
        if record.get("type") == "lesson.go":
            record.setdefault("at", self.ts + 0.15)
        record.update(seq=self.seq + 1, ts=self.ts, by=by, client=None, cseq=None)
        return record

    def do(self, op: dict, by: str = "p-host", **extra) -> dict:
        record = self.stamp(op, by, **extra)
        self.scene = apply(self.scene, record)
        self.seq += 1
        self.ts += 1.0
        return record


def step(step_id: str, **fields) -> dict:
    return {"step": step_id, "camera": CAM, **fields}


def base_log() -> Log:
    log = Log()
    for pid, role in (
        ("p-host", "host"),
        ("p-pres", "presenter"),
        ("p-ed", "editor"),
        ("p-view", "viewer"),
        ("p-bot", "bot"),
    ):
        log.do(
            {"type": "participant.join", "participant": pid, "name": pid, "role": role},
            by="@server",
        )
    for node in ("face", "flap", "bed"):
        log.do({"type": "node.add", "node": node, "model": SHA})
    log.do(
        {
            "type": "annotation.add",
            "annotation": "a1",
            "anchor": ["flap", 3, 0.5, 0.5],
            "text": "Cupid's bow peak",
        }
    )
    log.do(
        {
            "type": "incision.add",
            "incision": "i1",
            "node": "flap",
            "points": [[0, 0.1, 0.1], [1, 0.9, 0.9]],
        }
    )
    log.do(
        {"type": "track.add", "track": "t", "node": "flap", "times": [0, 4], "poses": [POSE, POSE]}
    )
    log.do(
        {
            "type": "lesson.set",
            "title": "Rotation-advancement",
            "steps": [
                step("preop", title="Before", nodes=[["face", 1], ["flap", 1]], segment=[0, 0]),
                step(
                    "lines", nodes=[["face", 1], ["flap", 1]], annotations=["a1"], incisions=["i1"]
                ),
                step("rotate", nodes=[["face", 0.5], ["flap", 1], ["bed", 1]], segment=[0, 4]),
            ],
        }
    )
    return log


ADD = {"type": "lesson.step.add"}
GO = {"type": "lesson.go"}
SET = {"type": "lesson.set"}

# (id, op, code, text in the message): every rejection of the lesson op types.
REJECTIONS = [
    ("add-no-step", {**ADD, "camera": CAM}, "missing_field", "lesson.step.add needs field 'step'"),
    ("add-no-camera", {**ADD, "step": "s"}, "missing_field", "needs field 'camera'"),
    ("add-exists", {**ADD, **step("preop")}, "exists", "step='preop' already exists"),
    ("add-reserved-id", {**ADD, **step("@s")}, "bad_value", "reserved"),
    ("add-unknown-field", {**ADD, **step("s"), "colour": 1}, "unknown_field", "'colour'"),
    ("add-title-long", {**ADD, **step("s", title="x" * 201)}, "too_long", "title has 201"),
    ("add-text-long", {**ADD, **step("s", text="x" * 2001)}, "too_long", "text has 2001"),
    ("add-text-number", {**ADD, **step("s", text=5)}, "wrong_type", "text=5 (int)"),
    (
        "add-camera-list",
        {**ADD, "step": "s", "camera": [0, 0, 1]},
        "wrong_type",
        "camera=[0, 0, 1] (list) is not a map",
    ),
    (
        "add-camera-extra",
        {**ADD, "step": "s", "camera": {**CAM, "zoom": 2}},
        "unknown_field",
        "camera has no field 'zoom'",
    ),
    (
        "add-camera-no-fov",
        {**ADD, "step": "s", "camera": {k: CAM[k] for k in ("eye", "target", "up")}},
        "missing_field",
        "camera needs field 'fov'",
    ),
    (
        "add-eye-nan",
        {**ADD, "step": "s", "camera": {**CAM, "eye": [0, math.nan, 0]}},
        "not_finite",
        "camera.eye[1]=nan is not finite",
    ),
    (
        "add-eye-far",
        {**ADD, "step": "s", "camera": {**CAM, "eye": [0, -1e7, 0]}},
        "out_of_range",
        "camera.eye[1]=-10000000.0 is outside",
    ),
    (
        "add-target-short",
        {**ADD, "step": "s", "camera": {**CAM, "target": [0, 0]}},
        "out_of_range",
        "camera.target has 2 items",
    ),
    (
        "add-eye-at-target",
        {**ADD, "step": "s", "camera": {**CAM, "eye": [0, 0, 0]}},
        "bad_value",
        "camera.eye is at camera.target",
    ),
    (
        "add-up-along-view",
        {**ADD, "step": "s", "camera": {**CAM, "up": [0, 15, -1]}},
        "bad_value",
        "camera.up is zero or along the view direction",
    ),
    (
        "add-up-zero",
        {**ADD, "step": "s", "camera": {**CAM, "up": [0, 0, 0]}},
        "bad_value",
        "camera.up is zero",
    ),
    (
        "add-fov-zero",
        {**ADD, "step": "s", "camera": {**CAM, "fov": 0}},
        "out_of_range",
        "camera.fov=0.0 is outside",
    ),
    (
        "add-fov-180",
        {**ADD, "step": "s", "camera": {**CAM, "fov": 180}},
        "out_of_range",
        "camera.fov=180.0",
    ),
    (
        "add-nodes-map",
        {**ADD, **step("s", nodes={"face": 1})},
        "wrong_type",
        "nodes={'face': 1} (dict) is not a list",
    ),
    (
        "add-node-pair",
        {**ADD, **step("s", nodes=[["face"]])},
        "out_of_range",
        "nodes[0] has 1 items",
    ),
    (
        "add-node-opacity",
        {**ADD, **step("s", nodes=[["face", 1.5]])},
        "out_of_range",
        "nodes[0][1]=1.5 is outside [0.0, 1.0]",
    ),
    (
        "add-node-opacity-nan",
        {**ADD, **step("s", nodes=[["face", math.nan]])},
        "not_finite",
        "nodes[0][1]=nan",
    ),
    (
        "add-node-repeated",
        {**ADD, **step("s", nodes=[["face", 1], ["face", 0.5]])},
        "bad_value",
        "nodes[1][0]='face' is repeated",
    ),
    (
        "add-node-unknown",
        {**ADD, **step("s", nodes=[["face", 1], ["skull", 1]])},
        "not_found",
        "nodes[1]='skull' is not a node of the scene",
    ),
    (
        "add-annotation-unknown",
        {**ADD, **step("s", annotations=["a9"])},
        "not_found",
        "annotations[0]='a9' is not one of the scene's annotations",
    ),
    (
        "add-annotation-repeated",
        {**ADD, **step("s", annotations=["a1", "a1"])},
        "bad_value",
        "annotations[1]='a1' is repeated",
    ),
    (
        "add-incision-unknown",
        {**ADD, **step("s", incisions=["i9"])},
        "not_found",
        "incisions[0]='i9'",
    ),
    (
        "add-incisions-string",
        {**ADD, **step("s", incisions="i1")},
        "wrong_type",
        "incisions='i1' (str) is not a list",
    ),
    (
        "add-segment-backwards",
        {**ADD, **step("s", segment=[4, 1])},
        "bad_value",
        "segment[1]=1.0 is before segment[0]=4.0",
    ),
    (
        "add-segment-negative",
        {**ADD, **step("s", segment=[-1, 1])},
        "out_of_range",
        "segment[0]=-1.0 is outside",
    ),
    (
        "add-segment-inf",
        {**ADD, **step("s", segment=[0, math.inf])},
        "not_finite",
        "segment[1]=inf",
    ),
    ("add-segment-one", {**ADD, **step("s", segment=[1])}, "out_of_range", "segment has 1 items"),
    (
        "add-index-past-end",
        {**ADD, **step("s"), "index": 4},
        "out_of_range",
        "index=4 is outside 0..3 (steps of the lesson)",
    ),
    ("add-index-negative", {**ADD, **step("s"), "index": -1}, "out_of_range", "index=-1"),
    ("add-index-float", {**ADD, **step("s"), "index": 1.0}, "wrong_type", "index=1.0"),
    (
        "remove-unknown",
        {"type": "lesson.step.remove", "step": "s9"},
        "not_found",
        "step='s9' is not a step of the lesson",
    ),
    ("remove-no-step", {"type": "lesson.step.remove"}, "missing_field", "needs field 'step'"),
    ("go-unknown", {**GO, "step": "s9"}, "not_found", "step='s9' is not a step"),
    ("go-no-step", {**GO}, "missing_field", "lesson.go needs field 'step'"),
    ("go-number", {**GO, "step": 2}, "wrong_type", "step=2 (int)"),
    ("go-at-before-ts", {**GO, "step": "preop", "at": 50.0}, "out_of_range", "at=50.0 is outside"),
    ("go-at-far", {**GO, "step": "preop", "at": 1e6}, "out_of_range", "at=1000000.0 is outside"),
    ("set-no-steps", {**SET, "title": "x"}, "missing_field", "lesson.set needs field 'steps'"),
    ("set-steps-map", {**SET, "steps": {"a": CAM}}, "wrong_type", "steps={'a': {"),
    (
        "set-too-many",
        {**SET, "steps": [step(f"s{i}") for i in range(MAX_STEPS + 1)]},
        "out_of_range",
        f"steps has {MAX_STEPS + 1} items; expected 0..{MAX_STEPS}",
    ),
    (
        "set-step-not-map",
        {**SET, "steps": [step("a"), 3]},
        "wrong_type",
        "steps[1]=3 (int) is not a map",
    ),
    (
        "set-step-extra",
        {**SET, "steps": [{**step("a"), "index": 0}]},
        "unknown_field",
        "steps[0] has no field 'index'",
    ),
    (
        "set-step-no-camera",
        {**SET, "steps": [{"step": "a"}]},
        "missing_field",
        "steps[0] needs field 'camera'",
    ),
    (
        "set-step-repeated",
        {**SET, "steps": [step("a"), step("b"), step("a")]},
        "bad_value",
        "steps[2].step='a' is repeated",
    ),
    (
        "set-step-bad-eye",
        {**SET, "steps": [step("a"), {**step("b"), "camera": {**CAM, "eye": [0, "x", 0]}}]},
        "wrong_type",
        "steps[1].camera.eye[1]='x'",
    ),
    (
        "set-step-unknown-node",
        {**SET, "steps": [step("a", nodes=[["skull", 1]])]},
        "not_found",
        "steps[0].nodes[0]='skull' is not a node of the scene",
    ),
    ("set-title-long", {**SET, "title": "x" * 201, "steps": []}, "too_long", "title has 201"),
    ("set-server-field", {**SET, "steps": [], "at": 1.0}, "unknown_field", "'at'"),
]


@pytest.mark.parametrize(
    ("op", "code", "text"), [r[1:] for r in REJECTIONS], ids=[r[0] for r in REJECTIONS]
)
def test_rejections(op, code, text):
    log = base_log()
    assert_rejected(log, log.stamp(op), code, text)


def test_at_is_set_by_the_server():
    with pytest.raises(OpRejected, match="field 'at' is set by the server"):
        validate({**GO, "step": "preop", "at": 3.0}, stamped=False)
    with pytest.raises(OpRejected, match=r"lesson\.go needs field 'at'"):
        validate({**GO, "step": "preop", "seq": 1, "ts": 1.0, "by": "p"}, stamped=True)


def test_going_to_a_step_shows_its_nodes_and_hides_the_others():
    log = base_log()
    log.do({"type": "node.visibility", "node": "bed", "visible": True})
    log.do({**GO, "step": "preop"})
    nodes = log.scene.nodes
    assert (nodes["face"].visible, nodes["flap"].visible, nodes["bed"].visible) == (
        True,
        True,
        False,
    )
    log.do({**GO, "step": "rotate"})
    nodes = log.scene.nodes
    assert nodes["face"].visible and nodes["face"].opacity == 0.5
    assert nodes["bed"].visible and nodes["bed"].opacity == 1.0
    assert lesson_of(log.scene).current == "rotate"


def test_a_segment_plays_from_its_start_and_pauses_at_its_end():
    log = base_log()
    log.do({"type": "playback.rate", "rate": 2.0, "at": log.ts})
    record = log.do({**GO, "step": "rotate"})
    at = record["at"]
    scene = log.scene
    assert lesson_of(scene).started == at
    assert playback_position(scene, at - 0.1) == 0.0  # jumps to the start, waits for `at`
    assert playback_position(scene, at + 1.0) == pytest.approx(2.0)  # at the newest rate
    assert playback_position(scene, at + 1.99) == pytest.approx(3.98)
    assert playback_position(scene, at + 10.0) == 4.0  # paused at the segment's end
    assert not scene.playback.current.playing and not scene.playback.loop
    # A pause in the middle keeps the position the segment had reached.
    log.ts = at + 0.5
    log.do({"type": "playback.pause", "at": log.ts})
    assert playback_position(log.scene, log.ts + 5.0) == pytest.approx(1.0)


def test_a_held_segment_pauses_at_once_and_no_segment_leaves_the_timeline():
    log = base_log()
    log.do({"type": "playback.play", "at": log.ts})
    log.ts += 2.0
    record = log.do({**GO, "step": "preop"})  # segment [0, 0]
    assert playback_position(log.scene, record["at"] + 3.0) == 0.0
    assert playback_position(log.scene, record["at"] - 0.01) > 0.0  # the old motion until at
    before = log.scene.playback
    log.do({**GO, "step": "lines"})  # no segment
    assert log.scene.playback == before


def test_steps_are_added_in_place_removed_and_the_lesson_left():
    log = base_log()
    log.do({**ADD, **step("mid", title="Between"), "index": 1})
    log.do({**ADD, **step("last")})
    assert [s.step for s in lesson_of(log.scene).steps] == [
        "preop",
        "mid",
        "lines",
        "rotate",
        "last",
    ]
    log.do({**GO, "step": "mid"})
    log.do({"type": "lesson.step.remove", "step": "mid"})
    assert lesson_of(log.scene).current is None
    log.do({**GO, "step": "lines"})
    log.do({**GO, "step": None})
    assert lesson_of(log.scene).current is None
    # A later lesson.set replaces everything and no step is current.
    log.do({**GO, "step": "rotate"})
    log.do({**SET, "steps": [step("only")]})
    lesson = lesson_of(log.scene)
    assert (lesson.title, [s.step for s in lesson.steps], lesson.current) == ("", ["only"], None)


def test_a_removed_node_is_skipped_by_the_steps_that_name_it():
    log = base_log()
    log.do({"type": "track.remove", "track": "t"})
    log.do({"type": "node.remove", "node": "bed"})
    log.do({**GO, "step": "rotate"})
    assert "bed" not in log.scene.nodes and log.scene.nodes["flap"].visible


def test_an_empty_lesson_leaves_the_encoding_as_it_was():
    log = base_log()
    wire = scene_to_wire(log.scene)
    assert wire["lesson"]["title"] == "Rotation-advancement"
    log.do({**SET, "steps": []})  # an empty lesson is no lesson: the part goes
    assert "lesson" not in scene_to_wire(log.scene)


def test_canonical_encoding_round_trips_and_ints_equal_floats():
    a, b = base_log(), base_log()
    a.do({**ADD, **step("x", nodes=[["face", 1]], segment=[1, 2])})
    b.do(
        {
            **ADD,
            "step": "x",
            "camera": {
                "eye": [0.0, -300.0, 20.0],
                "target": [0.0, 0.0, 0.0],
                "up": [0.0, 0.0, 1.0],
                "fov": 30.0,
            },
            "nodes": [["face", 1.0]],
            "segment": [1.0, 2.0],
        }
    )
    a.do({**GO, "step": "x"})
    b.do({**GO, "step": "x"})
    assert scene_hash(a.scene) == scene_hash(b.scene)
    again = scene_from_wire(scene_to_wire(a.scene))
    assert encode_scene(again) == encode_scene(a.scene)


@pytest.mark.parametrize(
    "kind", ["lesson.set", "lesson.step.add", "lesson.step.remove", "lesson.go"]
)
def test_only_the_stage_roles_may_run_a_lesson(kind):
    log = base_log()
    ops = {
        "lesson.set": {**SET, "steps": []},
        "lesson.step.add": {**ADD, **step("s")},
        "lesson.step.remove": {"type": "lesson.step.remove", "step": "lines"},
        "lesson.go": {**GO, "step": "lines"},
    }
    op = validate(ops[kind], stamped=False)
    for participant in ("p-host", "p-pres", "p-bot"):
        authorize(log.scene, participant, op)
    for participant in ("p-ed", "p-view"):
        with pytest.raises(OpRejected, match=f"may not send {kind}"):
            authorize(log.scene, participant, op)
