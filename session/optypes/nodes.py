"""Op types that place models: ``node.*`` and the lattice edits of a node (``lattice.*``)."""

from __future__ import annotations

from collections.abc import Mapping

from session.fields import (
    DEFAULT_COLOR,
    IDENTITY,
    MAX_NAME_LEN,
    OpRejected,
    describe,
    field_of,
    read_bool,
    read_float,
    read_floats,
    read_id,
    read_indices,
    read_int,
    read_list,
    read_point,
    read_sha256,
    read_text,
    read_transform,
    wrong_type,
)
from session.optype import CONTENT_ROLES, STAGE_ROLES, Apply, OpType, Schema, StampContext
from session.state import (
    ModelInfo,
    Node,
    Scene,
    node_with,
    parts_without_node,
    replace,
    require_node,
    with_node,
)

MAX_NODES = 256


# -- node.add -----------------------------------------------------------------------------------


def _add_schema(op: Mapping, stamped: bool) -> dict:
    parent = op.get("parent")
    out = {
        "node": read_id(field_of(op, "node"), "node"),
        "model": read_sha256(field_of(op, "model"), "model"),
        "name": read_text(op.get("name", ""), "name", MAX_NAME_LEN),
        "transform": read_transform(op.get("transform", IDENTITY)),
        "opacity": read_float(op.get("opacity", 1.0), "opacity", 0.0, 1.0),
        "visible": read_bool(op.get("visible", True), "visible"),
        "color": read_floats(op.get("color", DEFAULT_COLOR), "color", 3, 0.0, 1.0),
        "parent": None if parent is None else read_id(parent, "parent"),
    }
    if stamped:
        info = field_of(op, "model_info")
        if not isinstance(info, Mapping):
            raise wrong_type("model_info", info, "a map")
        out["model_info"] = {
            "n_vertices": read_int(field_of(info, "n_vertices"), "model_info.n_vertices", 1),
            "n_edges": read_int(field_of(info, "n_edges"), "model_info.n_edges", 1),
            "n_patches": read_int(field_of(info, "n_patches"), "model_info.n_patches", 1),
        }
    return out


def _add_stamp(record: dict, ctx: StampContext) -> None:
    info = ctx.resource("model", record["model"])
    if info is None:
        raise OpRejected(
            "not_found", f"model={record['model']} has not been uploaded (POST /api/models)"
        )
    record["model_info"] = dict(info)


def _add(scene: Scene, op: Mapping) -> Scene:
    node_id = op["node"]
    if node_id in scene.nodes:
        raise OpRejected("exists", f"node={node_id!r} already exists")
    if len(scene.nodes) >= MAX_NODES:
        raise OpRejected("limit", f"the scene already has {MAX_NODES} nodes")
    if op["parent"] is not None:
        require_node(scene, op["parent"], "parent")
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
    return replace(scene, models=models, nodes=nodes)


# -- node.remove --------------------------------------------------------------------------------


def _node_only(op: Mapping, stamped: bool) -> dict:
    return {"node": read_id(field_of(op, "node"), "node")}


def _remove(scene: Scene, op: Mapping) -> Scene:
    node_id = op["node"]
    require_node(scene, node_id)
    children = sorted(k for k, n in scene.nodes.items() if n.parent == node_id)
    if children:
        raise OpRejected("conflict", f"node={node_id!r} has children {children}; remove them first")
    # Everything anchored on the node goes with it, so no anchor ever dangles.
    nodes = {k: n for k, n in scene.nodes.items() if k != node_id}
    tracks = {k: t for k, t in scene.tracks.items() if t.node != node_id}
    annotations = {
        k: a
        for k, a in scene.annotations.items()
        if a.anchor[0] != node_id and all(anchor[0] != node_id for anchor in a.anchors)
    }
    incisions = {k: i for k, i in scene.incisions.items() if i.node != node_id}
    return replace(
        scene,
        nodes=nodes,
        tracks=tracks,
        annotations=annotations,
        incisions=incisions,
        parts=parts_without_node(scene, node_id),
    )


# -- node properties ----------------------------------------------------------------------------


def _property(name: str, reader) -> tuple[Schema, Apply]:
    """Schema and apply of an op that sets one property of a node."""

    def schema(op: Mapping, stamped: bool) -> dict:
        return {"node": read_id(field_of(op, "node"), "node"), name: reader(field_of(op, name))}

    def apply(scene: Scene, op: Mapping) -> Scene:
        node = require_node(scene, op["node"])
        return with_node(scene, op["node"], node_with(node, **{name: op[name]}))

    return schema, apply


_transform = _property("transform", read_transform)
_opacity = _property("opacity", lambda v: read_float(v, "opacity", 0.0, 1.0))
_visibility = _property("visible", lambda v: read_bool(v, "visible"))
_color = _property("color", lambda v: read_floats(v, "color", 3, 0.0, 1.0))
_lock = _property("locked", lambda v: read_bool(v, "locked"))


# -- lattice edits ------------------------------------------------------------------------------


def _check_indices(indices: tuple[int, ...], count: int, what: str, node_id: str) -> None:
    top = max(indices)
    if top >= count:
        i = indices.index(top)
        raise OpRejected(
            "out_of_range",
            f"indices[{i}]={top} is outside 0..{count - 1} ({what} of node {node_id!r})",
        )


def _move_schema(op: Mapping, stamped: bool) -> dict:
    indices = read_indices(field_of(op, "indices"), "indices")
    positions = read_list(field_of(op, "positions"), "positions", len(indices), len(indices))
    return {
        "node": read_id(field_of(op, "node"), "node"),
        "indices": indices,
        "positions": tuple(read_point(p, f"positions[{i}]") for i, p in enumerate(positions)),
    }


def _move(scene: Scene, op: Mapping) -> Scene:
    node = require_node(scene, op["node"])
    _check_indices(op["indices"], scene.models[node.model].n_vertices, "vertices", op["node"])
    vertices = dict(node.vertices)
    vertices.update(zip(op["indices"], op["positions"], strict=True))
    return with_node(scene, op["node"], node_with(node, vertices=vertices))


def _weights_schema(op: Mapping, stamped: bool) -> dict:
    target = field_of(op, "target")
    if target not in ("vertex", "edge"):
        raise OpRejected("bad_value", f"target={describe(target)} is not 'vertex' or 'edge'")
    indices = read_indices(field_of(op, "indices"), "indices")
    weights = read_list(field_of(op, "weights"), "weights", len(indices), len(indices))
    return {
        "node": read_id(field_of(op, "node"), "node"),
        "target": target,
        "indices": indices,
        "weights": tuple(read_float(w, f"weights[{i}]", 0.0, 1.0) for i, w in enumerate(weights)),
    }


def _weights(scene: Scene, op: Mapping) -> Scene:
    node = require_node(scene, op["node"])
    info = scene.models[node.model]
    slot = "vertex_weights" if op["target"] == "vertex" else "edge_weights"
    count = info.n_vertices if op["target"] == "vertex" else info.n_edges
    _check_indices(op["indices"], count, op["target"] + "s", op["node"])
    weights = dict(getattr(node, slot))
    weights.update(zip(op["indices"], op["weights"], strict=True))
    return with_node(scene, op["node"], node_with(node, **{slot: weights}))


OP_TYPES = (
    OpType(
        "node.add",
        ("node", "model", "name", "transform", "opacity", "visible", "color", "parent"),
        _add_schema,
        _add,
        STAGE_ROLES,
        stamp=_add_stamp,
        server_fields=frozenset({"model_info"}),
    ),
    OpType("node.remove", ("node",), _node_only, _remove, STAGE_ROLES),
    OpType("node.transform", ("node", "transform"), _transform[0], _transform[1], CONTENT_ROLES),
    OpType("node.opacity", ("node", "opacity"), _opacity[0], _opacity[1], CONTENT_ROLES),
    OpType("node.visibility", ("node", "visible"), _visibility[0], _visibility[1], CONTENT_ROLES),
    OpType("node.color", ("node", "color"), _color[0], _color[1], CONTENT_ROLES),
    # Who stages the view decides which models clicks pass through (pins, pointers, measures).
    OpType("node.lock", ("node", "locked"), _lock[0], _lock[1], STAGE_ROLES),
    OpType("lattice.move", ("node", "indices", "positions"), _move_schema, _move, CONTENT_ROLES),
    OpType(
        "lattice.weights",
        ("node", "target", "indices", "weights"),
        _weights_schema,
        _weights,
        CONTENT_ROLES,
    ),
)
