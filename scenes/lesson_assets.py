"""The assets of the cleft-lip lesson, made from the face scan in ../shared/data; part of
``python -m scenes.build_assets`` (``--only lesson.json`` etc. for one of them).

What it makes (from ``meshes/face_fran_cut.vtk``, the VTK "fran" face scan; the geometry is
:mod:`scenes.cleft_model`'s teaching model):

- ``lesson_face_cleft.lat``, ``lesson_rotation_flap.lat``, ``lesson_advancement_flap.lat``,
  ``lesson_wound_bed.lat``, ``lesson_face_repaired.lat``: the Lattice models (positions within
  0.01 mm of the solved lattice, so the flaps and the face around them meet within 0.02 mm);
- ``lesson.json``: what the scene puts in its session: the nodes (model file, name, colour),
  the flaps' tracks (keyframes of the repair, from the cleft pose to the repaired one), the
  landmarks as annotations and the incision lines as surface anchors of their nodes, and the
  lesson itself as a lesson file (docs/lesson-file.md).
"""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

import numpy as np

from lattice_core.codec import encode
from lattice_core.surface import round_mesh
from scenes import cleft_model as cm

FACE = "meshes/face_fran_cut.vtk"
LICENSE = "VTKData_Copyright.txt"
TOLERANCE = 0.01  # mm, of every lattice position in the .lat files
#: The repair on the shared timeline: the flaps move from their cleft poses (t = 0) to where the
#: scan's lip is (t = REPAIR_SECONDS), eased in and out, in KEYFRAMES keyframes.
REPAIR_SECONDS = 4.0
KEYFRAMES = 17
INSET = 0.6  # mm: incision lines and pins sit this far inside their flap's edge

SKIN = (0.96, 0.80, 0.69)
FLAP = (0.95, 0.77, 0.66)
WOUND = (0.62, 0.16, 0.17)
#: node id -> (asset, name, colour)
NODES = {
    "face_cleft": ("lesson_face_cleft.lat", "Face with the cleft", SKIN),
    "rotation_flap": ("lesson_rotation_flap.lat", "Rotation flap", FLAP),
    "advancement_flap": ("lesson_advancement_flap.lat", "Advancement flap", FLAP),
    "wound_bed": ("lesson_wound_bed.lat", "Wound bed", WOUND),
    "face_repaired": ("lesson_face_repaired.lat", "Repaired lip", SKIN),
}
TITLE = "Unilateral cleft-lip repair: a teaching model derived from a real face scan"


def _round(values, digits: int = 6) -> list:
    return [round(float(x), digits) for x in np.asarray(values).ravel()]


def _ease(t: float) -> float:
    return t * t * (3 - 2 * t)


def _track(pose: cm.Pose) -> dict:
    times, poses = [], []
    for i in range(KEYFRAMES):
        t = i / (KEYFRAMES - 1)
        p = pose.scaled(1.0 - _ease(t))
        times.append(round(REPAIR_SECONDS * t, 6))
        poses.append(_round([*p.translation, *p.quaternion()], 9))
    return {"times": times, "poses": poses}


def _anchors(mesh, points: np.ndarray) -> list[list]:
    """Surface anchors [patch, u, v] of the points nearest to ``points`` on the mesh."""
    proj = round_mesh(mesh).project(points)
    return [
        [int(p), round(float(u), 6), round(float(v), 6)]
        for p, u, v in zip(proj.patch, proj.u, proj.v, strict=True)
    ]


def _inset(curve: np.ndarray, towards: np.ndarray, amount: float) -> np.ndarray:
    """A design-plane curve moved ``amount`` mm towards a point inside its flap."""
    d = towards - curve
    return curve + amount * d / np.linalg.norm(d, axis=1, keepdims=True)


def _line(frame: cm.LipFrame, mesh, curve, inside=None, spacing: float = 0.8) -> list[list]:
    pts = cm._polyline(np.asarray(curve, dtype=float), spacing)
    if inside is not None:
        pts = _inset(pts, np.asarray(inside, dtype=float), INSET)
    return _anchors(mesh, frame.point(pts[:, 0], pts[:, 1]))


def _camera(eye, target, fov: float = 28.0, up=(0.0, 0.0, 1.0)) -> dict:
    return {"eye": list(eye), "target": list(target), "up": list(up), "fov": fov}


def content(model: cm.TeachingModel) -> dict:
    """The scene's content (lesson.json) for a built teaching model."""
    frame, meshes = model.frame, model.meshes
    rot, adv, face = meshes["rotation_flap"], meshes["advancement_flap"], meshes["face_repaired"]
    rot_mid = np.array([0.0, -7.0])
    adv_mid = np.array([9.5, -6.0])
    rot_top = cm._smooth_curve(cm.ROTATION_INCISION, 14)
    adv_top = cm._smooth_curve(cm.ADVANCEMENT_INCISION, 12)
    cleft_line = cm._smooth_curve((cm.B, cm.BOW_CLEFT_MEDIAL, (4.6, -3.5), cm.J), 14)
    incisions = {
        "rotation_incision": {
            "node": "rotation_flap",
            "points": _line(frame, rot, rot_top, rot_mid),
        },
        "back_cut": {"node": "rotation_flap", "points": _line(frame, rot, cm.BACK_CUT, rot_mid)},
        "medial_margin": {
            "node": "rotation_flap",
            "points": _line(frame, rot, cleft_line, rot_mid),
        },
        "lateral_margin": {
            "node": "advancement_flap",
            "points": _line(frame, adv, cleft_line, adv_mid),
        },
        "advancement_incision": {
            "node": "advancement_flap",
            "points": _line(frame, adv, adv_top, adv_mid),
        },
        "scar_philtral": {"node": "face_repaired", "points": _line(frame, face, cleft_line)},
        "scar_columella": {"node": "face_repaired", "points": _line(frame, face, rot_top)},
        "scar_sill": {"node": "face_repaired", "points": _line(frame, face, adv_top)},
    }

    def pin(node: str, mesh, at, inside, text: str) -> dict:
        point = _inset(np.array([at], dtype=float), np.asarray(inside, dtype=float), INSET)[0]
        (anchor,) = _anchors(mesh, frame.point(*point)[None, :])
        return {"node": node, "anchor": anchor, "text": text}

    annotations = {
        "bow_noncleft": pin(
            "rotation_flap", rot, cm.BOW_NONCLEFT, rot_mid, "Cupid's bow peak, non-cleft side"
        ),
        "bow_cleft": pin(
            "rotation_flap",
            rot,
            cm.BOW_CLEFT_MEDIAL,
            rot_mid,
            "Cupid's bow peak, cleft side: high before the rotation",
        ),
        "noordhoff": pin(
            "advancement_flap",
            adv,
            cm.BOW_LATERAL,
            adv_mid,
            "Noordhoff's point: where the lateral vermilion is fullest",
        ),
        "rotation_point": pin(
            "rotation_flap", rot, cm.P, rot_mid, "Rotation point: end of the back-cut"
        ),
        "alar_base": pin("advancement_flap", adv, cm.Q, adv_mid, "Alar base, cleft side"),
    }
    tracks = {
        "rotation": {"node": "rotation_flap", **_track(model.poses["rotation_flap"])},
        "advancement": {"node": "advancement_flap", **_track(model.poses["advancement_flap"])},
    }
    cleft = [
        ["face_cleft", 1.0],
        ["rotation_flap", 1.0],
        ["advancement_flap", 1.0],
        ["wound_bed", 1.0],
    ]
    front = _camera((0.0, -190.0, -4.0), (4.0, 0.0, -5.0))
    steps = [
        {
            "step": "cleft",
            "title": "The unilateral cleft",
            "text": (
                "A teaching model derived from a real face scan: a complete cleft of the left "
                "upper lip, from the vermilion through the nostril sill. The cleft-side peak of "
                "Cupid's bow sits high and the lateral lip is drawn aside."
            ),
            "camera": front,
            "nodes": cleft,
            "segment": [0.0, 0.0],
        },
        {
            "step": "landmarks",
            "title": "Landmarks",
            "text": "Mark both peaks of Cupid's bow, Noordhoff's point on the lateral element, "
            "the alar base and the rotation point before drawing any line.",
            "camera": _camera((-10.0, -150.0, -6.0), (4.0, 0.0, -6.0), 24.0),
            "nodes": cleft,
            "annotations": list(annotations),
            "segment": [0.0, 0.0],
        },
        {
            "step": "design",
            "title": "Incision design",
            "text": "The rotation incision curves under the columella to the rotation point, "
            "with a short back-cut; both cleft margins are pared; the advancement incision "
            "runs along the nostril sill around the alar base.",
            "camera": _camera((-25.0, -150.0, -40.0), (4.0, 0.0, -5.0), 26.0),
            "nodes": cleft,
            "annotations": ["bow_noncleft", "bow_cleft", "noordhoff", "rotation_point"],
            "incisions": [k for k in incisions if not k.startswith("scar")],
            "segment": [0.0, 0.0],
        },
        {
            "step": "flaps",
            "title": "The flaps",
            "text": "The incisions free two flaps: the rotation flap (the philtrum, turning "
            "about the rotation point) and the advancement flap (the lateral lip element). "
            "The face is faded to show their edges.",
            "camera": _camera((45.0, -170.0, 15.0), (5.0, 0.0, -5.0), 24.0),
            "nodes": [["face_cleft", 0.45], ["rotation_flap", 1.0], ["advancement_flap", 1.0]],
            "incisions": [k for k in incisions if not k.startswith("scar")],
            "segment": [0.0, 0.0],
        },
        {
            "step": "repair",
            "title": "Rotation and advancement",
            "text": "The rotation flap turns down until both peaks of Cupid's bow are level; "
            "the advancement flap moves in to meet it along the new philtral column. Rigid "
            "flaps cannot stretch: the raw areas at their outer edges close in real tissue.",
            "camera": front,
            "nodes": cleft,
            "annotations": ["bow_noncleft", "bow_cleft", "noordhoff"],
            "incisions": [k for k in incisions if not k.startswith("scar")],
            "segment": [0.0, REPAIR_SECONDS],
        },
        {
            "step": "closed",
            "title": "The cleft closed",
            "text": "From below: the flaps meet along the cleft-side philtral column and the "
            "nostril sill is closed.",
            "camera": _camera((20.0, -120.0, -90.0), (5.0, 0.0, -4.0), 26.0),
            "nodes": cleft,
            "incisions": [k for k in incisions if not k.startswith("scar")],
            "segment": [REPAIR_SECONDS, REPAIR_SECONDS],
        },
        {
            "step": "repaired",
            "title": "The repaired lip",
            "text": "The lip after the repair (the scan's own lip), with the scar lines along "
            "the philtral column, under the columella and in the nostril sill.",
            "camera": front,
            "nodes": [["face_repaired", 1.0]],
            "incisions": [k for k in incisions if k.startswith("scar")],
            "segment": [REPAIR_SECONDS, REPAIR_SECONDS],
        },
    ]
    return {
        "source": FACE,
        "nodes": {
            node: {"model": asset, "name": name, "color": list(color)}
            for node, (asset, name, color) in NODES.items()
        },
        "tracks": tracks,
        "annotations": annotations,
        "incisions": incisions,
        "lesson": {"format": "lattice-lesson", "version": 1, "title": TITLE, "steps": steps},
    }


@functools.cache
def _model(shared: Path) -> tuple[cm.TeachingModel, str]:
    """The teaching model of the scan in ``shared`` (built once per run) and the scan's sha256."""
    from lattice_core.dense import read_dense

    source = shared / FACE
    scan = cm.FaceScan.from_points(read_dense(source).vertices)
    return cm.build(scan), hashlib.sha256(source.read_bytes()).hexdigest()


def build_asset(shared: Path, out: Path, name: str) -> dict:
    """Write the lesson asset ``name`` into ``out``; returns its manifest facts."""
    model, sha = _model(shared)
    facts = {"made_from": {FACE: sha}, "license": LICENSE}
    if name == "lesson.json":
        doc = content(model)
        (out / name).write_text(json.dumps(doc, indent=1) + "\n")
        return {**facts, "how": "tracks, landmarks, incision anchors and the lesson of the "
                "teaching model (scenes/cleft_model.py)"}  # fmt: skip
    node = next(n for n, (asset, _, _) in NODES.items() if asset == name)
    mesh = model.meshes[node]
    data = encode(mesh, tolerance=TOLERANCE, metadata={"name": NODES[node][1], "model": "teaching"})
    (out / name).write_bytes(data)
    return {
        **facts,
        "how": f"teaching model {node} (scenes/cleft_model.py): {mesh.n_vertices} lattice "
        f"vertices, positions within {TOLERANCE} mm",
    }


#: The lesson's assets, in build order.
ASSET_NAMES = (*(asset for asset, _, _ in NODES.values()), "lesson.json")
