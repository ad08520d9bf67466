"""Op types of the marks participants put on the anatomy: pins (``annotation.*``) and incision
lines (``incision.*``). Editors and bots may change or remove only their own."""

from __future__ import annotations

from collections.abc import Mapping

from session.fields import (
    MAX_POINTS,
    MAX_TEXT_LEN,
    OpRejected,
    field_of,
    read_anchor,
    read_bool,
    read_float,
    read_id,
    read_int,
    read_list,
    read_text,
)
from session.optype import CONTENT_ROLES, OpType
from session.state import Annotation, Incision, Scene, check_patch, replace, require_node

MAX_ANNOTATIONS = 4096
MAX_INCISIONS = 1024

# -- annotations --------------------------------------------------------------------------------


def _annotation_add_schema(op: Mapping, stamped: bool) -> dict:
    return {
        "annotation": read_id(field_of(op, "annotation"), "annotation"),
        "anchor": read_anchor(field_of(op, "anchor"), "anchor"),
        "text": read_text(field_of(op, "text"), "text", MAX_TEXT_LEN),
    }


def _annotation_add(scene: Scene, op: Mapping) -> Scene:
    ann_id = op["annotation"]
    if ann_id in scene.annotations:
        raise OpRejected("exists", f"annotation={ann_id!r} already exists")
    if len(scene.annotations) >= MAX_ANNOTATIONS:
        raise OpRejected("limit", f"the scene already has {MAX_ANNOTATIONS} annotations")
    anchor = op["anchor"]
    check_patch(scene, anchor[0], anchor[1], "anchor")
    annotations = dict(scene.annotations)
    annotations[ann_id] = Annotation(anchor, op["text"], op["by"], op["ts"], op["ts"])
    return replace(scene, annotations=annotations)


def _annotation(scene: Scene, ann_id: str) -> Annotation:
    ann = scene.annotations.get(ann_id)
    if ann is None:
        raise OpRejected("not_found", f"annotation={ann_id!r} is not an annotation of the scene")
    return ann


def _annotation_edit_schema(op: Mapping, stamped: bool) -> dict:
    out: dict = {"annotation": read_id(field_of(op, "annotation"), "annotation")}
    if "text" in op:
        out["text"] = read_text(op["text"], "text", MAX_TEXT_LEN)
    if "anchor" in op:
        out["anchor"] = read_anchor(op["anchor"], "anchor")
    if len(out) == 1:
        raise OpRejected("missing_field", "annotation.edit needs 'text' or 'anchor'")
    return out


def _annotation_edit(scene: Scene, op: Mapping) -> Scene:
    ann = _annotation(scene, op["annotation"])
    anchor = op.get("anchor", ann.anchor)
    if "anchor" in op:
        check_patch(scene, anchor[0], anchor[1], "anchor")
    annotations = dict(scene.annotations)
    annotations[op["annotation"]] = Annotation(
        anchor, op.get("text", ann.text), ann.by, ann.created, op["ts"]
    )
    return replace(scene, annotations=annotations)


def _annotation_only(op: Mapping, stamped: bool) -> dict:
    return {"annotation": read_id(field_of(op, "annotation"), "annotation")}


def _annotation_remove(scene: Scene, op: Mapping) -> Scene:
    _annotation(scene, op["annotation"])
    return replace(
        scene, annotations={k: a for k, a in scene.annotations.items() if k != op["annotation"]}
    )


def _annotation_author(scene: Scene, op: Mapping) -> str | None:
    ann = scene.annotations.get(op["annotation"])
    return None if ann is None else ann.by


# -- incisions ----------------------------------------------------------------------------------


def _incision_add_schema(op: Mapping, stamped: bool) -> dict:
    points = read_list(field_of(op, "points"), "points", 2, MAX_POINTS)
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
        "incision": read_id(field_of(op, "incision"), "incision"),
        "node": read_id(field_of(op, "node"), "node"),
        "points": tuple(out_points),
        "closed": read_bool(op.get("closed", False), "closed"),
    }


def _incision_add(scene: Scene, op: Mapping) -> Scene:
    inc_id = op["incision"]
    if inc_id in scene.incisions:
        raise OpRejected("exists", f"incision={inc_id!r} already exists")
    if len(scene.incisions) >= MAX_INCISIONS:
        raise OpRejected("limit", f"the scene already has {MAX_INCISIONS} incisions")
    node = require_node(scene, op["node"])
    n_patches = scene.models[node.model].n_patches
    for i, (patch, _, _) in enumerate(op["points"]):
        if patch >= n_patches:
            raise OpRejected(
                "out_of_range",
                f"points[{i}] patch={patch} is outside 0..{n_patches - 1} for node {op['node']!r}",
            )
    incisions = dict(scene.incisions)
    incisions[inc_id] = Incision(op["node"], op["points"], op["closed"], op["by"], op["ts"])
    return replace(scene, incisions=incisions)


def _incision_only(op: Mapping, stamped: bool) -> dict:
    return {"incision": read_id(field_of(op, "incision"), "incision")}


def _incision_remove(scene: Scene, op: Mapping) -> Scene:
    if op["incision"] not in scene.incisions:
        raise OpRejected("not_found", f"incision={op['incision']!r} is not an incision")
    return replace(
        scene, incisions={k: i for k, i in scene.incisions.items() if k != op["incision"]}
    )


def _incision_author(scene: Scene, op: Mapping) -> str | None:
    inc = scene.incisions.get(op["incision"])
    return None if inc is None else inc.by


OP_TYPES = (
    OpType(
        "annotation.add",
        ("annotation", "anchor", "text"),
        _annotation_add_schema,
        _annotation_add,
        CONTENT_ROLES,
    ),
    OpType(
        "annotation.edit",
        ("annotation", "anchor", "text"),
        _annotation_edit_schema,
        _annotation_edit,
        CONTENT_ROLES,
        owner=_annotation_author,
    ),
    OpType(
        "annotation.remove",
        ("annotation",),
        _annotation_only,
        _annotation_remove,
        CONTENT_ROLES,
        owner=_annotation_author,
    ),
    OpType(
        "incision.add",
        ("incision", "node", "points", "closed"),
        _incision_add_schema,
        _incision_add,
        CONTENT_ROLES,
    ),
    OpType(
        "incision.remove",
        ("incision",),
        _incision_only,
        _incision_remove,
        CONTENT_ROLES,
        owner=_incision_author,
    ),
)
