"""Op types of a lesson: an ordered list of steps that a presenter walks a conference through
(``lesson.*``, docs/protocol.md section 15).

A step names a camera, which nodes are shown at which opacity (every other node is hidden),
which annotations and incision lines are visible, and optionally a segment of the shared
timeline to play. ``lesson.go`` makes a step current: it applies the step's node visibility and
opacity to the scene's nodes, schedules its timeline segment on the shared playback, and records
the step as current, so every client follows it (the camera and the visible marks are the
clients' part: they read them from the current step). A recording of the conference replays
the lesson step by step because ``lesson.go`` is an ordinary durable op.

The lesson is kept in the scene part ``lesson`` (absent while the session has no lesson).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from session.fields import (
    MAX_LEAD,
    MAX_NAME_LEN,
    MAX_TEXT_LEN,
    OpRejected,
    describe,
    field_of,
    float_triple,
    read_float,
    read_id,
    read_int,
    read_list,
    read_point,
    read_text,
    read_time,
    type_of,
    wrong_type,
)
from session.optype import STAGE_ROLES, OpType, StampContext
from session.state import (
    MAX_ANNOTATIONS,
    MAX_INCISIONS,
    MAX_NODES,
    Playback,
    Scene,
    ScenePart,
    Segment,
    node_with,
    register_part,
    replace,
    with_part,
)

MAX_STEPS = 128
MIN_FOV, MAX_FOV = 1e-3, 179.0
#: Fields of a step, in record order (``lesson.step.add`` adds ``index``; ``lesson.set`` holds
#: a list of such maps under ``steps``).
STEP_FIELDS = ("step", "title", "text", "camera", "nodes", "annotations", "incisions", "segment")
CAMERA_FIELDS = ("eye", "target", "up", "fov")
#: A step's camera looks along ``target - eye``; an eye this close to the target (model units)
#: or an up this close to parallel to the view (|sin| of the angle) names no view.
MIN_VIEW_DISTANCE = 1e-6
MIN_UP_SINE = 1e-6


@dataclass(frozen=True, slots=True)
class Camera:
    """A view: eye and target positions and an up direction (model units), and the vertical
    field of view in degrees."""

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float]
    fov: float


@dataclass(frozen=True, slots=True)
class Step:
    """One step of a lesson.

    nodes: ((node id, opacity), ...) of the nodes shown, in the order given; every other node is
        hidden while the step is current. annotations, incisions: ids of the marks shown.
    segment: (start, end) positions of the shared timeline (s) played when the step is entered
        (start == end: held there, paused), or None: the timeline is left as it is.
    """

    step: str
    title: str
    text: str
    camera: Camera
    nodes: tuple[tuple[str, float], ...]
    annotations: tuple[str, ...]
    incisions: tuple[str, ...]
    segment: tuple[float, float] | None


@dataclass(frozen=True, slots=True)
class Lesson:
    """The lesson of a session: its title, its steps in order, the current step's id (None when
    no step is current) and the server time its segment started (``at`` of the last go)."""

    title: str = ""
    steps: tuple[Step, ...] = ()
    current: str | None = None
    started: float = 0.0

    def step(self, step_id: str) -> Step | None:
        """The step with this id, or None."""
        for step in self.steps:
            if step.step == step_id:
                return step
        return None


EMPTY_LESSON = Lesson()


def lesson_of(scene: Scene) -> Lesson:
    """The scene's lesson (empty when it has none)."""
    return scene.part("lesson")


# -- field readers ------------------------------------------------------------------------------


def _read_ids(value, field: str, limit: int) -> tuple[str, ...]:
    items = read_list(value, field, 0, limit)
    out = tuple(read_id(x, f"{field}[{i}]") for i, x in enumerate(items))
    seen: set[str] = set()
    for i, x in enumerate(out):
        if x in seen:
            raise OpRejected("bad_value", f"{field}[{i}]={x!r} is repeated")
        seen.add(x)
    return out


def read_camera(value, field: str = "camera") -> Camera:
    """A camera map ``{eye, target, up, fov}``: positions within +-MAX_COORD, fov in degrees in
    [MIN_FOV, MAX_FOV], the eye apart from the target and the up not along the view."""
    if not isinstance(value, Mapping):
        raise wrong_type(field, value, "a map {eye, target, up, fov}")
    for key in value:
        if key not in CAMERA_FIELDS:
            raise OpRejected("unknown_field", f"{field} has no field {describe(key)}")
    for key in CAMERA_FIELDS:
        if key not in value:
            raise OpRejected("missing_field", f"{field} needs field '{key}'")
    eye = read_point(value["eye"], f"{field}.eye")
    target = read_point(value["target"], f"{field}.target")
    up = read_point(value["up"], f"{field}.up")
    fov = read_float(value["fov"], f"{field}.fov", MIN_FOV, MAX_FOV)
    view = [t - e for t, e in zip(target, eye, strict=True)]
    distance = math.sqrt(sum(c * c for c in view))
    if not distance > MIN_VIEW_DISTANCE:
        raise OpRejected("bad_value", f"{field}.eye is at {field}.target: the camera looks nowhere")
    up_len = math.sqrt(sum(c * c for c in up))
    cross = (
        view[1] * up[2] - view[2] * up[1],
        view[2] * up[0] - view[0] * up[2],
        view[0] * up[1] - view[1] * up[0],
    )
    sine = math.sqrt(sum(c * c for c in cross)) / (distance * up_len) if up_len > 0 else 0.0
    if not sine > MIN_UP_SINE:
        raise OpRejected("bad_value", f"{field}.up is zero or along the view direction")
    return Camera(eye, target, up, fov)


def _read_nodes(value, field: str) -> tuple[tuple[str, float], ...]:
    items = read_list(value, field, 0, MAX_NODES)
    out = []
    seen: set[str] = set()
    for i, item in enumerate(items):
        pair = read_list(item, f"{field}[{i}]", 2, 2)
        node = read_id(pair[0], f"{field}[{i}][0]")
        if node in seen:
            raise OpRejected("bad_value", f"{field}[{i}][0]={node!r} is repeated")
        seen.add(node)
        out.append((node, read_float(pair[1], f"{field}[{i}][1]", 0.0, 1.0)))
    return tuple(out)


def _read_segment(value, field: str) -> tuple[float, float] | None:
    if value is None:
        return None
    pair = read_list(value, field, 2, 2)
    start = read_time(pair[0], f"{field}[0]")
    end = read_time(pair[1], f"{field}[1]")
    if end < start:
        raise OpRejected("bad_value", f"{field}[1]={end} is before {field}[0]={start}")
    return (start, end)


def read_step(value, prefix: str, owner: str) -> Step:
    """One step from a map of STEP_FIELDS (untrusted; other keys are refused). ``prefix`` goes
    before field names in messages (``steps[2].``), ``owner`` names the map (``steps[2]``, or
    the op); only ``step`` and ``camera`` are required."""
    if not isinstance(value, Mapping):
        raise wrong_type(owner, value, "a map")
    for key in value:
        if key not in STEP_FIELDS:
            raise OpRejected("unknown_field", f"{owner} has no field {describe(key)}")
    for key in ("step", "camera"):
        if key not in value:
            raise OpRejected("missing_field", f"{owner} needs field '{key}'")
    return Step(
        read_id(value["step"], f"{prefix}step"),
        read_text(value.get("title", ""), f"{prefix}title", MAX_NAME_LEN),
        read_text(value.get("text", ""), f"{prefix}text", MAX_TEXT_LEN),
        read_camera(value["camera"], f"{prefix}camera"),
        _read_nodes(value.get("nodes", ()), f"{prefix}nodes"),
        _read_ids(value.get("annotations", ()), f"{prefix}annotations", MAX_ANNOTATIONS),
        _read_ids(value.get("incisions", ()), f"{prefix}incisions", MAX_INCISIONS),
        _read_segment(value.get("segment"), f"{prefix}segment"),
    )


def step_fields(step: Step) -> dict:
    """A step as the plain map of STEP_FIELDS (what ops and lesson files carry)."""
    cam = step.camera
    return {
        "step": step.step,
        "title": step.title,
        "text": step.text,
        "camera": {"eye": cam.eye, "target": cam.target, "up": cam.up, "fov": cam.fov},
        "nodes": step.nodes,
        "annotations": step.annotations,
        "incisions": step.incisions,
        "segment": step.segment,
    }


def _check_refs(scene: Scene, step: Step, prefix: str) -> None:
    """OpRejected("not_found") unless every node and mark the step names is in the scene."""
    for i, (node, _) in enumerate(step.nodes):
        if node not in scene.nodes:
            raise OpRejected("not_found", f"{prefix}nodes[{i}]={node!r} is not a node of the scene")
    for field, table in (("annotations", scene.annotations), ("incisions", scene.incisions)):
        for i, mark in enumerate(getattr(step, field)):
            if mark not in table:
                raise OpRejected(
                    "not_found", f"{prefix}{field}[{i}]={mark!r} is not one of the scene's {field}"
                )


# -- lesson.set: the whole lesson at once (a lesson file) ---------------------------------------


def _set_schema(op: Mapping, stamped: bool) -> dict:
    items = read_list(field_of(op, "steps"), "steps", 0, MAX_STEPS)
    steps = tuple(read_step(item, f"steps[{i}].", f"steps[{i}]") for i, item in enumerate(items))
    seen: set[str] = set()
    for i, step in enumerate(steps):
        if step.step in seen:
            raise OpRejected("bad_value", f"steps[{i}].step={step.step!r} is repeated")
        seen.add(step.step)
    return {
        "title": read_text(op.get("title", ""), "title", MAX_NAME_LEN),
        "steps": tuple(step_fields(s) for s in steps),
    }


def _set(scene: Scene, op: Mapping) -> Scene:
    steps = tuple(read_step(s, "", "step") for s in op["steps"])
    for i, step in enumerate(steps):
        _check_refs(scene, step, f"steps[{i}].")
    return with_part(scene, "lesson", Lesson(op["title"], steps, None, 0.0))


# -- lesson.step.add / lesson.step.remove -------------------------------------------------------


def _step_add_schema(op: Mapping, stamped: bool) -> dict:
    # validate() has refused keys outside the op's fields already.
    out = step_fields(read_step({k: v for k, v in op.items() if k in STEP_FIELDS}, "", type_of(op)))
    index = op.get("index")
    out["index"] = None if index is None else read_int(index, "index", 0, MAX_STEPS)
    return out


def _step_add(scene: Scene, op: Mapping) -> Scene:
    lesson = lesson_of(scene)
    step = read_step({k: op[k] for k in STEP_FIELDS}, "", "step")
    if lesson.step(step.step) is not None:
        raise OpRejected("exists", f"step={step.step!r} already exists")
    if len(lesson.steps) >= MAX_STEPS:
        raise OpRejected("limit", f"the lesson already has {MAX_STEPS} steps")
    _check_refs(scene, step, "")
    index = len(lesson.steps) if op["index"] is None else op["index"]
    if index > len(lesson.steps):
        raise OpRejected(
            "out_of_range", f"index={index} is outside 0..{len(lesson.steps)} (steps of the lesson)"
        )
    steps = (*lesson.steps[:index], step, *lesson.steps[index:])
    return with_part(scene, "lesson", Lesson(lesson.title, steps, lesson.current, lesson.started))


def _step_only(op: Mapping, stamped: bool) -> dict:
    return {"step": read_id(field_of(op, "step"), "step")}


def _require_step(lesson: Lesson, step_id: str) -> Step:
    step = lesson.step(step_id)
    if step is None:
        raise OpRejected("not_found", f"step={step_id!r} is not a step of the lesson")
    return step


def _step_remove(scene: Scene, op: Mapping) -> Scene:
    lesson = lesson_of(scene)
    _require_step(lesson, op["step"])
    steps = tuple(s for s in lesson.steps if s.step != op["step"])
    current = None if lesson.current == op["step"] else lesson.current
    return with_part(scene, "lesson", Lesson(lesson.title, steps, current, lesson.started))


# -- lesson.go ----------------------------------------------------------------------------------


def _go_schema(op: Mapping, stamped: bool) -> dict:
    step = field_of(op, "step")
    out: dict = {"step": None if step is None else read_id(step, "step")}
    if stamped:
        out["at"] = read_float(field_of(op, "at"), "at")
    return out


def _go_stamp(record: dict, ctx: StampContext) -> None:
    """The step's segment starts ``play_lead`` after the op, so that every client can schedule
    the same frame (as a play without ``at`` does)."""
    record["at"] = ctx.ts + ctx.play_lead


def _show(scene: Scene, step: Step) -> Scene:
    """The scene with the step's nodes shown at their opacity and every other node hidden."""
    shown = dict(step.nodes)
    nodes = dict(scene.nodes)
    changed = False
    for node_id, node in scene.nodes.items():
        opacity = shown.get(node_id)
        if opacity is None:
            if node.visible:
                nodes[node_id] = node_with(node, visible=False)
                changed = True
        elif not node.visible or node.opacity != opacity:
            nodes[node_id] = node_with(node, visible=True, opacity=opacity)
            changed = True
    return replace(scene, nodes=nodes) if changed else scene


def _schedule_segment(playback: Playback, segment: tuple[float, float], at: float) -> Playback:
    """The shared playback after entering a step with ``segment`` at server time ``at``.

    Played at the newest command's rate: the segment plays from ``start`` at ``at`` and pauses
    at ``end`` when it gets there, expressed with the two segments the playback holds (the
    playing one before the pause's anchor, docs/protocol.md section 6.4); a held segment
    (start == end) pauses at ``start`` from ``at`` on. The lesson's timing owns the timeline
    from then on, so looping is off.
    """
    start, end = segment
    rate = playback.current.rate
    if end == start:
        return Playback(Segment(False, start, rate, at), playback.segment_at(at), False)
    playing = Segment(True, start, rate, at)
    return Playback(Segment(False, end, rate, at + (end - start) / rate), playing, False)


def _go(scene: Scene, op: Mapping) -> Scene:
    at = op["at"]
    if not op["ts"] <= at <= op["ts"] + MAX_LEAD:
        raise OpRejected(
            "out_of_range", f"at={at} is outside [ts, ts + {MAX_LEAD}] (ts={op['ts']})"
        )
    lesson = lesson_of(scene)
    if op["step"] is None:
        if lesson.current is None:
            return scene
        return with_part(scene, "lesson", Lesson(lesson.title, lesson.steps, None, at))
    step = _require_step(lesson, op["step"])
    scene = _show(scene, step)
    if step.segment is not None:
        scene = replace(scene, playback=_schedule_segment(scene.playback, step.segment, at))
    return with_part(scene, "lesson", Lesson(lesson.title, lesson.steps, step.step, at))


# -- the scene part -----------------------------------------------------------------------------


def _step_to_wire(step: Step) -> dict:
    cam = step.camera
    return {
        "annotations": list(step.annotations),
        "camera": {
            "eye": list(cam.eye),
            "fov": cam.fov,
            "target": list(cam.target),
            "up": list(cam.up),
        },
        "incisions": list(step.incisions),
        "nodes": [[node, opacity] for node, opacity in step.nodes],
        "segment": None if step.segment is None else list(step.segment),
        "step": step.step,
        "text": step.text,
        "title": step.title,
    }


def _lesson_to_wire(lesson: Lesson) -> dict:
    return {
        "current": lesson.current,
        "started": lesson.started,
        "steps": [_step_to_wire(s) for s in lesson.steps],
        "title": lesson.title,
    }


def _step_from_wire(wire: Mapping) -> Step:
    cam = wire["camera"]
    segment = wire["segment"]
    return Step(
        str(wire["step"]),
        str(wire["title"]),
        str(wire["text"]),
        Camera(
            float_triple(cam["eye"]),
            float_triple(cam["target"]),
            float_triple(cam["up"]),
            float(cam["fov"]),
        ),
        tuple((str(node), float(opacity)) for node, opacity in wire["nodes"]),
        tuple(map(str, wire["annotations"])),
        tuple(map(str, wire["incisions"])),
        None if segment is None else (float(segment[0]), float(segment[1])),
    )


def _lesson_from_wire(wire: Mapping) -> Lesson:
    current = wire["current"]
    return Lesson(
        str(wire["title"]),
        tuple(_step_from_wire(s) for s in wire["steps"]),
        None if current is None else str(current),
        float(wire["started"]),
    )


register_part(ScenePart("lesson", EMPTY_LESSON, _lesson_to_wire, _lesson_from_wire))


OP_TYPES = (
    OpType("lesson.set", ("title", "steps"), _set_schema, _set, STAGE_ROLES),
    OpType("lesson.step.add", (*STEP_FIELDS, "index"), _step_add_schema, _step_add, STAGE_ROLES),
    OpType("lesson.step.remove", ("step",), _step_only, _step_remove, STAGE_ROLES),
    OpType(
        "lesson.go",
        ("step",),
        _go_schema,
        _go,
        STAGE_ROLES,
        stamp=_go_stamp,
        server_fields=frozenset({"at"}),
    ),
)
