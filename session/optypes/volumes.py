"""Op types of CT/MR volumes shown with the models: ``volume.*`` and their slice planes.

A volume in the scene names stored voxel data by sha256 (``POST /api/volumes`` parses and keeps
it; the server never sends it whole) and holds three slices, one per anatomical axis (axial,
coronal, sagittal), each with an index, whether it is shown, and its window and level. Clients
draw a shown slice as the image ``GET /api/volumes/{sha256}/slices/{axis}/{index}`` at the world
position they compute from the volume's affine (docs/protocol.md, section 14), so every client
shows the same planes at the same place.

``volume.add`` is stamped like ``node.add``: the server adds ``volume_info`` (shape, affine,
which index axis each anatomical axis is, modality, default window) from its volume store, so
the scene holds what clients need and a replay of the log needs no store.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from session.fields import (
    MAX_NAME_LEN,
    OpRejected,
    describe,
    field_of,
    int_triple,
    read_bool,
    read_float,
    read_id,
    read_int,
    read_list,
    read_sha256,
    read_text,
    read_transform,
    wrong_type,
)
from session.optype import STAGE_ROLES, OpType, StampContext
from session.state import Scene, ScenePart, register_part, with_part

MAX_VOLUMES = 8
MAX_PRESETS = 8
#: The anatomical axes a slice is normal to, in this order wherever a triple is indexed by them.
AXES = ("axial", "coronal", "sagittal")
MODALITIES = ("CT", "MR", "unknown")
#: Bounds of a window (width > 0) and a level (its centre), in volume units (HU for CT).
MIN_WINDOW, MAX_WINDOW = 1e-6, 1e9
#: Standard CT display windows (width, level) in Hounsfield units, given to a CT volume added
#: without presets of its own.
CT_PRESETS = {"bone": (2000.0, 500.0), "soft_tissue": (400.0, 40.0), "brain": (80.0, 40.0)}
MAX_SAMPLES = 65_536  # samples along one axis (the readers' slice-count limit)


@dataclass(frozen=True, slots=True)
class Slice:
    """One slice plane: its index along the volume's index axis, whether it is shown, and the
    window (width) and level (centre) of its grey values, in volume units."""

    index: int
    shown: bool
    window: float
    level: float


@dataclass(frozen=True, slots=True)
class SceneVolume:
    """A volume of the scene.

    data: sha256 of the stored voxels. shape: (I, J, K) samples. affine: row-major 4x4 index ->
    world (mm). index_axes: the index axis (0, 1, 2) each of AXES is normal to. presets:
    ((name, (window, level)), ...) sorted by name. default_window: (window, level) the volume
    came with. slices: axis name -> Slice.
    """

    data: str
    name: str
    shape: tuple[int, int, int]
    affine: tuple[float, ...]
    index_axes: tuple[int, int, int]
    modality: str
    presets: tuple[tuple[str, tuple[float, float]], ...]
    default_window: tuple[float, float]
    slices: Mapping[str, Slice]

    def index_axis(self, axis: str) -> int:
        """The index axis (0, 1, 2) the slices of anatomical ``axis`` are normal to."""
        return self.index_axes[AXES.index(axis)]

    def with_slices(self, slices: Mapping[str, Slice]) -> SceneVolume:
        return SceneVolume(
            self.data,
            self.name,
            self.shape,
            self.affine,
            self.index_axes,
            self.modality,
            self.presets,
            self.default_window,
            slices,
        )


def volumes(scene: Scene) -> Mapping[str, SceneVolume]:
    """The scene's volumes by id."""
    return scene.part("volumes")


def require_volume(scene: Scene, volume_id: str) -> SceneVolume:
    """The volume, or OpRejected("not_found")."""
    volume = volumes(scene).get(volume_id)
    if volume is None:
        raise OpRejected("not_found", f"volume={volume_id!r} is not a volume of the scene")
    return volume


def _with_volume(scene: Scene, volume_id: str, volume: SceneVolume | None) -> Scene:
    table = dict(volumes(scene))
    if volume is None:
        del table[volume_id]
    else:
        table[volume_id] = volume
    return with_part(scene, "volumes", table)


# -- field readers ------------------------------------------------------------------------------


def read_axis(value, field: str = "axis") -> str:
    """One of AXES."""
    if value not in AXES:
        raise OpRejected("bad_value", f"{field}={describe(value)} is not one of {', '.join(AXES)}")
    return value


def read_window(value, field: str = "window") -> float:
    """A window width in [MIN_WINDOW, MAX_WINDOW] volume units."""
    return read_float(value, field, MIN_WINDOW, MAX_WINDOW)


def read_level(value, field: str = "level") -> float:
    """A window level (centre) within +-MAX_WINDOW volume units."""
    return read_float(value, field, -MAX_WINDOW, MAX_WINDOW)


def _read_presets(value) -> dict:
    """name -> (window, level), in name order (a map, so that a record keeps it as one)."""
    if not isinstance(value, Mapping):
        raise wrong_type("presets", value, "a map of name -> [window, level]")
    if len(value) > MAX_PRESETS:
        raise OpRejected("out_of_range", f"presets has {len(value)} entries; at most {MAX_PRESETS}")
    out = {}
    for name in sorted(value, key=str):
        read_id(name, "presets key")
        pair = read_list(value[name], f"presets.{name}", 2, 2)
        window = read_window(pair[0], f"presets.{name}[0]")
        out[name] = (window, read_level(pair[1], f"presets.{name}[1]"))
    return out


def read_volume_info(info) -> dict:
    """``volume_info``, the server-derived fields of a stamped ``volume.add`` (also what the
    volume store's resource lookup gives): shape, affine, index_axes, modality and the default
    [window, level]."""
    if not isinstance(info, Mapping):
        raise wrong_type("volume_info", info, "a map")
    shape = read_list(field_of(info, "shape"), "volume_info.shape", 3, 3)
    axes = read_list(field_of(info, "index_axes"), "volume_info.index_axes", 3, 3)
    index_axes = tuple(
        read_int(a, f"volume_info.index_axes[{i}]", 0, 2) for i, a in enumerate(axes)
    )
    if sorted(index_axes) != [0, 1, 2]:
        raise OpRejected(
            "bad_value",
            f"volume_info.index_axes={list(index_axes)} is not a permutation of 0, 1, 2",
        )
    modality = field_of(info, "modality")
    if modality not in MODALITIES:
        raise OpRejected(
            "bad_value",
            f"volume_info.modality={describe(modality)} is not one of {', '.join(MODALITIES)}",
        )
    window = read_list(field_of(info, "window"), "volume_info.window", 2, 2)
    return {
        "shape": tuple(
            read_int(n, f"volume_info.shape[{i}]", 1, MAX_SAMPLES) for i, n in enumerate(shape)
        ),
        "affine": read_transform(field_of(info, "affine"), "volume_info.affine"),
        "index_axes": index_axes,
        "modality": modality,
        "window": (
            read_window(window[0], "volume_info.window[0]"),
            read_level(window[1], "volume_info.window[1]"),
        ),
    }


# -- volume.add / volume.remove -----------------------------------------------------------------


def _add_schema(op: Mapping, stamped: bool) -> dict:
    out = {
        "volume": read_id(field_of(op, "volume"), "volume"),
        "data": read_sha256(field_of(op, "data"), "data"),
        "name": read_text(op.get("name", ""), "name", MAX_NAME_LEN),
        "presets": _read_presets(op.get("presets", {})),
    }
    if stamped:
        out["volume_info"] = read_volume_info(field_of(op, "volume_info"))
    return out


def _add_stamp(record: dict, ctx: StampContext) -> None:
    info = ctx.resource("volume", record["data"])
    if info is None:
        raise OpRejected(
            "not_found", f"data={record['data']} is not a stored volume (POST /api/volumes)"
        )
    record["volume_info"] = read_volume_info(info)


def _add(scene: Scene, op: Mapping) -> Scene:
    volume_id = op["volume"]
    table = volumes(scene)
    if volume_id in table:
        raise OpRejected("exists", f"volume={volume_id!r} already exists")
    if len(table) >= MAX_VOLUMES:
        raise OpRejected("limit", f"the scene already has {MAX_VOLUMES} volumes")
    info = op["volume_info"]
    presets = tuple(op["presets"].items())
    if not presets and info["modality"] == "CT":
        presets = tuple(sorted(CT_PRESETS.items()))
    window, level = info["window"]
    slices = {
        axis: Slice(info["shape"][index_axis] // 2, False, window, level)
        for axis, index_axis in zip(AXES, info["index_axes"], strict=True)
    }
    volume = SceneVolume(
        op["data"],
        op["name"],
        info["shape"],
        info["affine"],
        info["index_axes"],
        info["modality"],
        presets,
        info["window"],
        slices,
    )
    return _with_volume(scene, volume_id, volume)


def _volume_only(op: Mapping, stamped: bool) -> dict:
    return {"volume": read_id(field_of(op, "volume"), "volume")}


def _remove(scene: Scene, op: Mapping) -> Scene:
    require_volume(scene, op["volume"])
    return _with_volume(scene, op["volume"], None)


# -- slices -------------------------------------------------------------------------------------


def _slice_schema(op: Mapping, stamped: bool) -> dict:
    out: dict = {
        "volume": read_id(field_of(op, "volume"), "volume"),
        "axis": read_axis(field_of(op, "axis")),
    }
    if "index" in op:
        out["index"] = read_int(op["index"], "index", 0)
    if "shown" in op:
        out["shown"] = read_bool(op["shown"], "shown")
    if len(out) == 2:
        raise OpRejected("missing_field", "volume.slice needs 'index' or 'shown'")
    return out


def _slice(scene: Scene, op: Mapping) -> Scene:
    volume = require_volume(scene, op["volume"])
    axis = op["axis"]
    current = volume.slices[axis]
    index = op.get("index", current.index)
    count = volume.shape[volume.index_axis(axis)]
    if index >= count:
        raise OpRejected(
            "out_of_range",
            f"index={index} is outside 0..{count - 1} ({axis} slices of volume {op['volume']!r})",
        )
    slices = dict(volume.slices)
    slices[axis] = Slice(index, op.get("shown", current.shown), current.window, current.level)
    return _with_volume(scene, op["volume"], volume.with_slices(slices))


def _window_schema(op: Mapping, stamped: bool) -> dict:
    out = {
        "volume": read_id(field_of(op, "volume"), "volume"),
        "window": read_window(field_of(op, "window")),
        "level": read_level(field_of(op, "level")),
    }
    if "axis" in op:
        out["axis"] = read_axis(op["axis"])
    return out


def _window(scene: Scene, op: Mapping) -> Scene:
    volume = require_volume(scene, op["volume"])
    slices = dict(volume.slices)
    for axis in (op["axis"],) if "axis" in op else AXES:
        s = slices[axis]
        slices[axis] = Slice(s.index, s.shown, op["window"], op["level"])
    return _with_volume(scene, op["volume"], volume.with_slices(slices))


# -- canonical encoding of the part -------------------------------------------------------------


def _to_wire(table: Mapping[str, SceneVolume]) -> dict:
    return {
        k: {
            "affine": list(v.affine),
            "data": v.data,
            "default_window": list(v.default_window),
            "index_axes": list(v.index_axes),
            "modality": v.modality,
            "name": v.name,
            "presets": {name: [w, lv] for name, (w, lv) in v.presets},
            "shape": list(v.shape),
            "slices": {
                axis: {"index": s.index, "level": s.level, "shown": s.shown, "window": s.window}
                for axis, s in sorted(v.slices.items())
            },
        }
        for k, v in sorted(table.items())
    }


def _from_wire(wire: Mapping) -> dict[str, SceneVolume]:
    out = {}
    for k, v in wire.items():
        slices = {
            axis: Slice(int(s["index"]), bool(s["shown"]), float(s["window"]), float(s["level"]))
            for axis, s in v["slices"].items()
        }
        if sorted(slices) != sorted(AXES):
            raise ValueError(f"volume {k!r} has slices {sorted(slices)}, not {list(AXES)}")
        presets = sorted(v["presets"].items())
        out[k] = SceneVolume(
            v["data"],
            v["name"],
            int_triple(v["shape"]),
            tuple(map(float, v["affine"])),
            int_triple(v["index_axes"]),
            v["modality"],
            tuple((name, (float(w), float(lv))) for name, (w, lv) in presets),
            (float(v["default_window"][0]), float(v["default_window"][1])),
            slices,
        )
    return out


register_part(ScenePart("volumes", {}, _to_wire, _from_wire))

OP_TYPES = (
    OpType(
        "volume.add",
        ("volume", "data", "name", "presets"),
        _add_schema,
        _add,
        STAGE_ROLES,
        stamp=_add_stamp,
        server_fields=frozenset({"volume_info"}),
    ),
    OpType("volume.remove", ("volume",), _volume_only, _remove, STAGE_ROLES),
    OpType(
        "volume.slice", ("volume", "axis", "index", "shown"), _slice_schema, _slice, STAGE_ROLES
    ),
    OpType(
        "volume.window", ("volume", "window", "level", "axis"), _window_schema, _window, STAGE_ROLES
    ),
)
