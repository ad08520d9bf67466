"""Op types of the marks participants put on the anatomy: annotations (``annotation.*``) and
incision lines (``incision.*``). Editors and bots may change or remove only their own.

An annotation is a pin with a note (kind ``note``) or a measurement anchored on the surfaces:
``distance`` (from ``anchor`` to ``anchors[0]``) or ``angle`` (at ``anchors[0]``, between
``anchor`` and ``anchors[1]``). The scene stores only anchors; each client evaluates the value
on the surfaces in the model's units, so a lattice edit or a transform moves it with them."""

from __future__ import annotations

from collections.abc import Mapping

from session.fields import (
    MAX_POINTS,
    MAX_TEXT_LEN,
    OpRejected,
    describe,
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
#: Annotation kind -> how many anchors it has besides ``anchor``.
ANNOTATION_KINDS = {"note": 0, "distance": 1, "angle": 2}

# -- annotations --------------------------------------------------------------------------------


def _read_kind(value: object) -> str:
    if not isinstance(value, str) or value not in ANNOTATION_KINDS:
        raise OpRejected(
            "bad_value", f"kind={describe(value)} is not one of {', '.join(ANNOTATION_KINDS)}"
        )
    return value


def _read_anchors(value: object, kind: str) -> tuple[tuple[str, int, float, float], ...]:
    """The further anchors of a ``kind`` annotation: exactly as many as the kind has."""
    count = ANNOTATION_KINDS[kind]
    items = read_list(value, "anchors", count, count)
    return tuple(read_anchor(item, f"anchors[{i}]") for i, item in enumerate(items))


def _annotation_add_schema(op: Mapping, stamped: bool) -> dict:
    out: dict[str, object] = {
        "annotation": read_id(field_of(op, "annotation"), "annotation"),
        "anchor": read_anchor(field_of(op, "anchor"), "anchor"),
        "text": read_text(field_of(op, "text"), "text", MAX_TEXT_LEN),
    }
    # A note is the kind an op without one has: its record stays as it was before kinds.
    kind = _read_kind(op["kind"]) if "kind" in op else "note"
    if "kind" in op:
        out["kind"] = kind
    if ANNOTATION_KINDS[kind] or "anchors" in op:
        out["anchors"] = _read_anchors(field_of(op, "anchors"), kind)
    return out


def _check_anchors(scene: Scene, anchors, field_name: str = "anchors") -> None:
    for i, anchor in enumerate(anchors):
        check_patch(scene, anchor[0], anchor[1], f"{field_name}[{i}]")


def _annotation_add(scene: Scene, op: Mapping) -> Scene:
    ann_id = op["annotation"]
    if ann_id in scene.annotations:
        raise OpRejected("exists", f"annotation={ann_id!r} already exists")
    if len(scene.annotations) >= MAX_ANNOTATIONS:
        raise OpRejected("limit", f"the scene already has {MAX_ANNOTATIONS} annotations")
    anchor = op["anchor"]
    check_patch(scene, anchor[0], anchor[1], "anchor")
    anchors = op.get("anchors", ())
    _check_anchors(scene, anchors)
    annotations = dict(scene.annotations)
    annotations[ann_id] = Annotation(
        anchor, op["text"], op["by"], op["ts"], op["ts"], op.get("kind", "note"), anchors
    )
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
    if "anchors" in op:
        # Their count depends on the annotation's kind, which apply checks.
        items = read_list(op["anchors"], "anchors", 1, max(ANNOTATION_KINDS.values()))
        out["anchors"] = tuple(read_anchor(item, f"anchors[{i}]") for i, item in enumerate(items))
    if len(out) == 1:
        raise OpRejected("missing_field", "annotation.edit needs 'text', 'anchor' or 'anchors'")
    return out


def _annotation_edit(scene: Scene, op: Mapping) -> Scene:
    ann = _annotation(scene, op["annotation"])
    anchor = op.get("anchor", ann.anchor)
    if "anchor" in op:
        check_patch(scene, anchor[0], anchor[1], "anchor")
    anchors = op.get("anchors", ann.anchors)
    if "anchors" in op:
        if len(anchors) != ANNOTATION_KINDS[ann.kind]:
            raise OpRejected(
                "out_of_range",
                f"anchors has {len(anchors)} items; a {ann.kind} has {ANNOTATION_KINDS[ann.kind]}",
            )
        _check_anchors(scene, anchors)
    annotations = dict(scene.annotations)
    annotations[op["annotation"]] = Annotation(
        anchor, op.get("text", ann.text), ann.by, ann.created, op["ts"], ann.kind, anchors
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


def _read_points(value: object) -> tuple[tuple[int, float, float], ...]:
    points = read_list(value, "points", 2, MAX_POINTS)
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
    return tuple(out_points)


def _incision_add_schema(op: Mapping, stamped: bool) -> dict:
    return {
        "incision": read_id(field_of(op, "incision"), "incision"),
        "node": read_id(field_of(op, "node"), "node"),
        "points": _read_points(field_of(op, "points")),
        "closed": read_bool(op.get("closed", False), "closed"),
    }


def _check_points(scene: Scene, node_id: str, points) -> None:
    node = require_node(scene, node_id)
    n_patches = scene.models[node.model].n_patches
    for i, (patch, _, _) in enumerate(points):
        if patch >= n_patches:
            raise OpRejected(
                "out_of_range",
                f"points[{i}] patch={patch} is outside 0..{n_patches - 1} for node {node_id!r}",
            )


def _incision_add(scene: Scene, op: Mapping) -> Scene:
    inc_id = op["incision"]
    if inc_id in scene.incisions:
        raise OpRejected("exists", f"incision={inc_id!r} already exists")
    if len(scene.incisions) >= MAX_INCISIONS:
        raise OpRejected("limit", f"the scene already has {MAX_INCISIONS} incisions")
    _check_points(scene, op["node"], op["points"])
    incisions = dict(scene.incisions)
    incisions[inc_id] = Incision(op["node"], op["points"], op["closed"], op["by"], op["ts"])
    return replace(scene, incisions=incisions)


def _incision_edit_schema(op: Mapping, stamped: bool) -> dict:
    out: dict = {"incision": read_id(field_of(op, "incision"), "incision")}
    if "points" in op:
        out["points"] = _read_points(op["points"])
    if "closed" in op:
        out["closed"] = read_bool(op["closed"], "closed")
    if len(out) == 1:
        raise OpRejected("missing_field", "incision.edit needs 'points' or 'closed'")
    return out


def _incision_edit(scene: Scene, op: Mapping) -> Scene:
    inc = scene.incisions.get(op["incision"])
    if inc is None:
        raise OpRejected("not_found", f"incision={op['incision']!r} is not an incision")
    points = op.get("points", inc.points)
    _check_points(scene, inc.node, points)
    incisions = dict(scene.incisions)
    incisions[op["incision"]] = Incision(
        inc.node, points, op.get("closed", inc.closed), inc.by, inc.created
    )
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
        ("annotation", "anchor", "text", "kind", "anchors"),
        _annotation_add_schema,
        _annotation_add,
        CONTENT_ROLES,
    ),
    OpType(
        "annotation.edit",
        ("annotation", "anchor", "text", "anchors"),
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
        "incision.edit",
        ("incision", "points", "closed"),
        _incision_edit_schema,
        _incision_edit,
        CONTENT_ROLES,
        owner=_incision_author,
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
