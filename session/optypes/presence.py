"""Ephemeral kinds: pointers, cameras, follow requests, who follows, and in-progress drags
(never logged). The newest camera, follow and following frame of each participant is sticky: a
page that joins gets them at once (docs/protocol.md section 5)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from session.fields import (
    field_of,
    read_anchor,
    read_bool,
    read_float,
    read_id,
    read_point,
    read_transform,
)
from session.optype import ALL_ROLES, CONTENT_ROLES, EphemeralKind
from session.state import Scene, require_node


def _pointer(frame: Mapping) -> dict:
    anchor = frame.get("anchor")
    return {"anchor": None if anchor is None else read_anchor(anchor, "anchor")}


def _camera(frame: Mapping) -> dict:
    out: dict[str, Any] = {
        name: read_point(field_of(frame, name), name) for name in ("eye", "target", "up")
    }
    out["fov"] = read_float(field_of(frame, "fov"), "fov", 1e-3, 179.0)
    return out


def _follow(frame: Mapping) -> dict:
    return {"on": read_bool(field_of(frame, "on"), "on")}


def _drag(frame: Mapping) -> dict:
    return {
        "node": read_id(field_of(frame, "node"), "node"),
        "transform": read_transform(field_of(frame, "transform")),
        "end": read_bool(frame.get("end", False), "end"),
    }


def _drag_check(scene: Scene, payload: dict) -> None:
    require_node(scene, payload["node"])


EPHEMERAL_KINDS = (
    EphemeralKind("pointer", ("anchor",), _pointer, ALL_ROLES),
    EphemeralKind("camera", ("eye", "target", "up", "fov"), _camera, ALL_ROLES, sticky=True),
    EphemeralKind("follow", ("on",), _follow, frozenset({"host", "presenter"}), sticky=True),
    # Whether the sender's view follows the presenter's camera (shown in the people list).
    EphemeralKind("following", ("on",), _follow, ALL_ROLES, sticky=True),
    # Whoever may set a node's transform may show a drag of it.
    EphemeralKind(
        "drag", ("node", "transform", "end"), _drag, CONTENT_ROLES, check=_drag_check, key="node"
    ),
)
