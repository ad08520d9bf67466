"""The volume op types (session/optypes/volumes.py) in the pure scene core: a table of bad values
per op, what each op does, who may send it, the part's canonical encoding, and the anatomical
axes a volume's slices are cut along."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lattice_core.volume.slices import anatomical_axes
from session.ops import OpRejected, validate
from session.optypes.volumes import CT_PRESETS, Slice, volumes
from session.scene import EMPTY_SCENE, apply, authorize, encode_scene, scene_from_wire, scene_hash
from session.state import scene_to_wire
from tests.test_scene import assert_rejected

SHA = "ab" * 32
AFFINE = [2.0, 0, 0, -50.0, 0, 2.0, 0, -60.0, 0, 0, 3.0, -70.0, 0, 0, 0, 1]
INFO = {
    "shape": [40, 50, 30],
    "affine": AFFINE,
    "index_axes": [2, 1, 0],
    "modality": "CT",
    "window": [400.0, 40.0],
}


class Log:
    """Stamps ops as the server does (``volume_info`` from INFO) and applies them."""

    def __init__(self) -> None:
        self.scene = EMPTY_SCENE
        self.seq = 0

    def stamp(self, op: dict, by: str = "p-host") -> dict:
        record = dict(op)
        if record.get("type") == "volume.add":
            record.setdefault("volume_info", INFO)
        record.update(seq=self.seq + 1, ts=100.0 + self.seq, by=by, client=None, cseq=None)
        return record

    def do(self, op: dict, by: str = "p-host") -> None:
        self.scene = apply(self.scene, self.stamp(op, by))
        self.seq += 1


def base_log() -> Log:
    log = Log()
    for pid, role in (("p-host", "host"), ("p-pres", "presenter"), ("p-ed", "editor"),
                      ("p-view", "viewer"), ("p-bot", "bot")):  # fmt: skip
        log.do(
            {"type": "participant.join", "participant": pid, "name": pid, "role": role},
            by="@server",
        )
    log.do({"type": "volume.add", "volume": "ct", "data": SHA, "name": "Head CT"})
    return log


def _info(**changes) -> dict:
    return {**INFO, **changes}


# (id, op, code, text in the message): every rejection of the volume op types.
REJECTIONS = [
    ("add-exists", {"type": "volume.add", "volume": "ct", "data": SHA}, "exists", "volume='ct'"),
    ("add-bad-sha", {"type": "volume.add", "volume": "v2", "data": "x"}, "bad_value", "data='x'"),
    ("add-reserved-id", {"type": "volume.add", "volume": "@v", "data": SHA}, "bad_value",
     "reserved"),
    ("add-name-long", {"type": "volume.add", "volume": "v2", "data": SHA, "name": "x" * 201},
     "too_long", "name has 201"),
    ("add-presets-list", {"type": "volume.add", "volume": "v2", "data": SHA, "presets": [1]},
     "wrong_type", "presets=[1]"),
    ("add-preset-zero-window",
     {"type": "volume.add", "volume": "v2", "data": SHA, "presets": {"bone": [0, 300]}},
     "out_of_range", "presets.bone[0]=0.0"),
    ("add-preset-nan-level",
     {"type": "volume.add", "volume": "v2", "data": SHA, "presets": {"bone": [10, math.nan]}},
     "not_finite", "presets.bone[1]=nan"),
    ("add-preset-three", {"type": "volume.add", "volume": "v2", "data": SHA,
                          "presets": {"bone": [1, 2, 3]}}, "out_of_range", "presets.bone has 3"),
    ("add-preset-name", {"type": "volume.add", "volume": "v2", "data": SHA,
                         "presets": {"a b": [1, 2]}}, "bad_value", "presets key='a b'"),
    ("add-nine-presets", {"type": "volume.add", "volume": "v2", "data": SHA,
                          "presets": {f"p{i}": [1, 2] for i in range(9)}}, "out_of_range",
     "presets has 9"),
    ("add-unknown-field", {"type": "volume.add", "volume": "v2", "data": SHA, "colour": 1},
     "unknown_field", "colour"),
    ("add-info-axes", {"type": "volume.add", "volume": "v2", "data": SHA,
                       "volume_info": _info(index_axes=[0, 0, 1])}, "bad_value",
     "not a permutation"),
    ("add-info-shape", {"type": "volume.add", "volume": "v2", "data": SHA,
                        "volume_info": _info(shape=[0, 4, 4])}, "out_of_range",
     "volume_info.shape[0]=0"),
    ("add-info-singular", {"type": "volume.add", "volume": "v2", "data": SHA,
                           "volume_info": _info(affine=[0.0] * 15 + [1.0])}, "bad_value",
     "singular"),
    ("add-info-modality", {"type": "volume.add", "volume": "v2", "data": SHA,
                           "volume_info": _info(modality="PET")}, "bad_value", "'PET'"),
    ("add-info-window", {"type": "volume.add", "volume": "v2", "data": SHA,
                         "volume_info": _info(window=[-1, 0])}, "out_of_range",
     "volume_info.window[0]=-1.0"),
    ("remove-unknown", {"type": "volume.remove", "volume": "mr"}, "not_found", "volume='mr'"),
    ("slice-unknown-volume", {"type": "volume.slice", "volume": "mr", "axis": "axial",
                              "index": 1}, "not_found", "volume='mr'"),
    ("slice-axis", {"type": "volume.slice", "volume": "ct", "axis": "frontal", "index": 1},
     "bad_value", "axis='frontal' is not one of axial, coronal, sagittal"),
    ("slice-axis-index-name", {"type": "volume.slice", "volume": "ct", "axis": "z", "index": 1},
     "bad_value", "axis='z'"),
    ("slice-negative", {"type": "volume.slice", "volume": "ct", "axis": "axial", "index": -1},
     "out_of_range", "index=-1"),
    ("slice-float", {"type": "volume.slice", "volume": "ct", "axis": "axial", "index": 1.5},
     "wrong_type", "index=1.5"),
    ("slice-bool-index", {"type": "volume.slice", "volume": "ct", "axis": "axial",
                          "index": True}, "wrong_type", "index=True"),
    ("slice-past-end", {"type": "volume.slice", "volume": "ct", "axis": "axial", "index": 30},
     "out_of_range", "index=30 is outside 0..29 (axial slices of volume 'ct')"),
    ("slice-sagittal-past-end", {"type": "volume.slice", "volume": "ct", "axis": "sagittal",
                                 "index": 40}, "out_of_range", "outside 0..39"),
    ("slice-shown-string", {"type": "volume.slice", "volume": "ct", "axis": "axial",
                            "shown": "yes"}, "wrong_type", "shown='yes'"),
    ("slice-nothing", {"type": "volume.slice", "volume": "ct", "axis": "axial"},
     "missing_field", "needs 'index' or 'shown'"),
    ("window-zero", {"type": "volume.window", "volume": "ct", "window": 0, "level": 40},
     "out_of_range", "window=0.0"),
    ("window-nan", {"type": "volume.window", "volume": "ct", "window": math.nan, "level": 40},
     "not_finite", "window=nan"),
    ("window-huge", {"type": "volume.window", "volume": "ct", "window": 1e12, "level": 40},
     "out_of_range", "window=1000000000000.0"),
    ("level-inf", {"type": "volume.window", "volume": "ct", "window": 10, "level": math.inf},
     "not_finite", "level=inf"),
    ("level-string", {"type": "volume.window", "volume": "ct", "window": 10, "level": "40"},
     "wrong_type", "level='40'"),
    ("window-missing-level", {"type": "volume.window", "volume": "ct", "window": 10},
     "missing_field", "'level'"),
    ("window-axis", {"type": "volume.window", "volume": "ct", "window": 10, "level": 1,
                     "axis": "oblique"}, "bad_value", "axis='oblique'"),
    ("window-unknown-volume", {"type": "volume.window", "volume": "mr", "window": 10,
                               "level": 1}, "not_found", "volume='mr'"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("op", "code", "text"), [r[1:] for r in REJECTIONS], ids=[r[0] for r in REJECTIONS]
)
def test_rejections(op, code, text):
    log = base_log()
    assert_rejected(log, log.stamp(op), code, text)


def test_volume_info_is_set_by_the_server_only():
    with pytest.raises(OpRejected, match="'volume_info' is set by the server"):
        validate(
            {"type": "volume.add", "volume": "v", "data": SHA, "volume_info": INFO}, stamped=False
        )
    with pytest.raises(OpRejected, match="needs field 'volume_info'"):
        validate(
            {"type": "volume.add", "volume": "v", "data": SHA, "seq": 1, "ts": 1.0, "by": "p"},
            stamped=True,
        )


def test_a_volume_has_three_slices_and_the_ops_move_them():
    log = base_log()
    volume = volumes(log.scene)["ct"]
    # CT without presets of its own gets the standard windows; slices start hidden, centred.
    assert dict(volume.presets) == CT_PRESETS
    assert volume.slices == {
        "axial": Slice(15, False, 400.0, 40.0),  # k (30 slices)
        "coronal": Slice(25, False, 400.0, 40.0),  # j
        "sagittal": Slice(20, False, 400.0, 40.0),  # i
    }
    log.do({"type": "volume.slice", "volume": "ct", "axis": "axial", "index": 29, "shown": True})
    log.do({"type": "volume.slice", "volume": "ct", "axis": "coronal", "shown": True})
    log.do({"type": "volume.window", "volume": "ct", "window": 2000, "level": 500})
    log.do({"type": "volume.window", "volume": "ct", "window": 80, "level": 40, "axis": "axial"})
    log.do({"type": "volume.slice", "volume": "ct", "axis": "coronal", "index": 0})
    slices = volumes(log.scene)["ct"].slices
    assert slices["axial"] == Slice(29, True, 80.0, 40.0)
    assert slices["coronal"] == Slice(0, True, 2000.0, 500.0)
    assert slices["sagittal"] == Slice(20, False, 2000.0, 500.0)
    log.do({"type": "volume.slice", "volume": "ct", "axis": "axial", "shown": False})
    assert volumes(log.scene)["ct"].slices["axial"] == Slice(29, False, 80.0, 40.0)
    log.do({"type": "volume.remove", "volume": "ct"})
    assert volumes(log.scene) == {}
    assert "volumes" not in scene_to_wire(log.scene)  # an empty part is not encoded


def test_presets_given_replace_the_ct_defaults_and_mr_has_none_by_default():
    log = base_log()
    log.do(
        {
            "type": "volume.add",
            "volume": "mr",
            "data": SHA,
            "presets": {"soft": [300, 150], "bone": [1600, 1400]},
            "volume_info": _info(modality="MR"),
        }
    )
    log.do(
        {"type": "volume.add", "volume": "mr2", "data": SHA, "volume_info": _info(modality="MR")}
    )
    assert volumes(log.scene)["mr"].presets == (
        ("bone", (1600.0, 1400.0)),
        ("soft", (300.0, 150.0)),
    )
    assert volumes(log.scene)["mr2"].presets == ()


@pytest.mark.parametrize(
    ("role", "allowed"),
    [("host", True), ("presenter", True), ("bot", True), ("editor", False), ("viewer", False)],
)
def test_volume_ops_are_for_the_stage_roles(role, allowed):
    log = base_log()
    pid = {"host": "p-host", "presenter": "p-pres", "editor": "p-ed", "viewer": "p-view",
           "bot": "p-bot"}[role]  # fmt: skip
    ops = [
        {"type": "volume.add", "volume": "v2", "data": SHA},
        {"type": "volume.slice", "volume": "ct", "axis": "axial", "index": 3},
        {"type": "volume.window", "volume": "ct", "window": 10, "level": 1},
        {"type": "volume.remove", "volume": "ct"},
    ]
    for op in ops:
        checked = validate(op, stamped=False)
        if allowed:
            authorize(log.scene, pid, checked)
        else:
            with pytest.raises(OpRejected, match=f"role {role} may not send {op['type']}"):
                authorize(log.scene, pid, checked)


def test_the_part_round_trips_its_canonical_encoding():
    log = base_log()
    log.do({"type": "volume.slice", "volume": "ct", "axis": "sagittal", "index": 7, "shown": True})
    log.do({"type": "volume.window", "volume": "ct", "window": 81, "level": 41, "axis": "axial"})
    wire = scene_to_wire(log.scene)
    assert list(wire) == sorted(wire)  # the part's key sorts with the core keys
    assert wire["volumes"]["ct"]["slices"]["sagittal"] == {
        "index": 7,
        "level": 40.0,
        "shown": True,
        "window": 400.0,
    }
    again = scene_from_wire(wire)
    assert scene_hash(again) == scene_hash(log.scene)
    assert volumes(again) == volumes(log.scene)


def _affine(directions, spacing=(1.0, 1.0, 1.0)) -> np.ndarray:
    affine = np.eye(4)
    affine[:3, :3] = np.asarray(directions, dtype=float).T * spacing
    return affine


@pytest.mark.parametrize(
    ("directions", "expected"),
    [
        (np.eye(3), (2, 1, 0)),  # an axial series: k is superior
        ([[1, 0, 0], [0, 0, -1], [0, 1, 0]], (1, 2, 0)),  # a coronal series: j runs down
        ([[0, 1, 0], [0, 0, -1], [1, 0, 0]], (1, 0, 2)),  # a sagittal series: k is lateral
        ([[0.8, 0.6, 0], [-0.6, 0.8, 0], [0, 0, 1]], (2, 1, 0)),  # tilted 37 degrees in-plane
        ([[0.7071, 0.7071, 0], [-0.7071, 0.7071, 0], [0, 0, 1]], (2, 1, 0)),  # 45: still distinct
    ],
    ids=["axial", "coronal", "sagittal", "tilted", "diagonal"],
)
def test_anatomical_axes_follow_the_directions(directions, expected):
    assert anatomical_axes(_affine(directions, (0.5, 0.7, 3.0))) == expected
    assert sorted(anatomical_axes(_affine(directions))) == [0, 1, 2]


def test_the_core_still_reproduces_the_frozen_volume_vectors():
    """tests/golden/v1/parts/volumes.json, which the browser's port is checked against."""
    import json
    from pathlib import Path

    import msgpack

    from lattice_core.volume.slices import slice_placement

    golden = json.loads(
        (Path(__file__).parent / "golden" / "v1" / "parts" / "volumes.json").read_text()
    )
    scene = EMPTY_SCENE
    for k, step in enumerate(golden["steps"]):
        record = msgpack.unpackb(bytes.fromhex(step["record"]), raw=False)
        scene = apply(scene, record)
        assert scene_hash(scene) == step["hash"], f"after record {k} ({record['type']})"
    assert encode_scene(scene).hex() == golden["snapshot"]
    for c in golden["placements"]:
        got = slice_placement(np.reshape(c["affine"], (4, 4)), c["shape"], c["axis"], c["index"])
        np.testing.assert_allclose(got.ravel(), c["pixel_to_world"], rtol=0, atol=1e-12)
