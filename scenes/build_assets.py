"""Rebuild every asset of the demo scenes from ../shared/data (PROVENANCE.md there).

    .venv/bin/python -m scenes.build_assets            # rewrite scenes/assets/
    .venv/bin/python -m scenes.build_assets --check    # rebuild into a temporary folder and
                                                       # compare with the committed bytes
    .venv/bin/python -m scenes.build_assets --only headsq.nrrd --check

What each asset is made of, and how (the same facts are in scenes/assets/MANIFEST.json, which
this script writes, and in scenes/assets/NOTICE.md):

- ``headsq.nrrd``: the VTK headsq scan (64 x 64 x 93 int16), samples unchanged, bzip2. The
  source header has spacings only (3.2, 3.2, 1.5 mm, ``3D-left-handed``); the anatomy says its
  y axis runs from the face backwards and its z axis from the crown down, so the asset's space
  directions reverse z (crown up: left-posterior-superior, as DICOM) and centre the grid on the
  origin. Models reconstructed from it share that frame.
- ``ct_skin.lat``, ``ct_bone.lat``: reconstructed from ``headsq.nrrd`` at the iso levels of
  VTK's medical examples (skin 500, bone 1150), the largest component each; the skin at half
  the usual tolerance (its thin air passages), the bone without Taubin smoothing (its thin
  plates).
- ``mandible.lat``: the ArtiSynth mandible with its teeth (one closed surface), at half the
  usual tolerance (the teeth).
- ``maxilla.lat`` and ``upper_teeth.lat``: the ArtiSynth maxilla split by component: its 14
  closed components are the upper teeth, the open rest is bone. Same frame as the mandible.
- ``lesson_*.lat`` and ``lesson.json``: the cleft-lip teaching model made from the VTK fran
  face scan (``meshes/face_fran_cut.vtk``) by scenes/cleft_model.py, and the lesson's content
  (scenes/lesson_assets.py).
- ``jaw_hingeopenchew.json``: the jaw's hinge-open-chew motion (``jaw_pose_hingeopenchew.raw``)
  as the ``track.add`` op ``lattice track import --resample 0.01`` writes (lattice_core.motion):
  keyframes 0.01 s apart from 0, each rotation re-orthonormalised (the file prints two decimals),
  the largest correction recorded.
- ``jaw_landmarks.json``: the mandible's lower incisal point (the midline vertex whose path
  best fits ``incisor_disp_hingeopenchew.raw``, with the fit's residual) and the tops of its
  condyles, whose trails the scene draws.

Lattice conversion is deterministic for a given input and seed, so ``--check`` expects equal
bytes everywhere; the conversions take minutes on two cores.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from scenes import lesson_assets

ASSETS = Path(__file__).resolve().parent / "assets"
#: The shared data folder: $LATTICE_SHARED_DATA, else ../shared/data next to the repository.
SHARED = Path(
    os.environ.get("LATTICE_SHARED_DATA") or Path(__file__).resolve().parents[2] / "shared" / "data"
)
LICENSES = ("ArtiSynth_Models_LICENSE.txt", "VTKData_Copyright.txt")
HEADSQ = "volumes/headsq/quarter.nhdr"
MANDIBLE = "meshes/mandible_artisynth_jaw_smooth.obj"
MAXILLA = "meshes/maxilla_artisynth.obj"
JAW_POSES = "motion/jaw_pose_hingeopenchew.raw"
INCISOR_PATH = "motion/incisor_disp_hingeopenchew.raw"
SKIN_LEVEL, BONE_LEVEL = 500.0, 1150.0
TRACK_ID = "hinge_open_chew"
TRACK_STEP = 0.01  # s between keyframes: a tenth of the 1 ms file, 81 keyframes in 6 KB
MIDLINE = 3.0  # mm: the incisal point is sought this close to the mandible's plane x = 0
CONDYLE_BEHIND = 20.0  # mm: the condylar heads are the highest points behind y = 20
TOLERANCE = 1e-3  # relative RMS of a conversion (the converter's default) ...
#: ... but these: the CT skin's thin air passages need a closer fit to stay within a voxel of
#: the scan's boundary (tests/test_volume_alignment.py), and the lower teeth, one surface with
#: the mandible, would melt into the bone at 1e-3.
SKIN_TOLERANCE = 5e-4
MANDIBLE_TOLERANCE = 5e-4
#: Taubin iterations of the CT surfaces before conversion: the library's default (10) for the
#: skin; none for the bone, whose thin plates near the jaw joints smoothing moves by up to 2.5
#: voxels (tests/test_volume_alignment.py): the conversion smooths the voxel terraces instead.
SKIN_SMOOTHING, BONE_SMOOTHING = 10, 0


def _say(line: str) -> None:
    print(f"build_assets: {line}", file=sys.stderr, flush=True)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _sources_sha256(shared: Path, names: list[str]) -> dict[str, str]:
    return {name: _sha256(shared / name) for name in names}


# -- the volume and its models ------------------------------------------------------------------


def upright_headsq(shared: Path):
    """The headsq volume with the asset's geometry (see the module docstring)."""
    from lattice_core.volume import Volume, read_volume

    source = read_volume(shared / HEADSQ)
    spacing = source.spacing
    shape = np.array(source.shape)
    affine = np.diag([spacing[0], spacing[1], -spacing[2], 1.0])
    affine[:3, 3] = -affine[:3, :3] @ ((shape - 1) / 2)
    return Volume(source.data, affine, "unknown", {"space": "left-posterior-superior"})


def build_headsq(shared: Path, out: Path) -> dict:
    from lattice_core.volume import write_nrrd

    write_nrrd(out / "headsq.nrrd", upright_headsq(shared), encoding="bzip2")
    return {
        "made_from": _sources_sha256(shared, [HEADSQ]),
        "how": "samples unchanged; space directions (3.2,0,0) (0,3.2,0) (0,0,-1.5), centred",
        "license": "VTKData_Copyright.txt",
    }


def _reconstruct(out: Path, name: str, level: float, tolerance: float, smoothing: int) -> dict:
    from lattice_core.volume import read_volume
    from lattice_core.volume.reconstruct import reconstruct_with_report

    volume = read_volume(out / "headsq.nrrd")
    result = reconstruct_with_report(
        volume, threshold=level, tolerance=tolerance, smoothing=smoothing
    )
    (out / name).write_bytes(result.data)
    report = result.report
    return {
        "made_from": {"headsq.nrrd": _sha256(out / "headsq.nrrd")},
        "how": f"threshold {level:g}, largest component, marching cubes, Taubin {smoothing}, "
        f"converted at tolerance {tolerance:g}",
        "rel_rms": report.rel_rms,
        "license": "VTKData_Copyright.txt",
    }


# -- the jaw ------------------------------------------------------------------------------------


def _load_obj(path: Path):
    import trimesh

    mesh = trimesh.load(path, force="mesh", process=True)
    return mesh


def _convert(
    vertices: np.ndarray, faces: np.ndarray, out: Path, name: str, tolerance: float = TOLERANCE
) -> dict:
    from lattice_core.convert import convert_with_report

    result = convert_with_report(vertices, faces, tolerance)
    (out / name).write_bytes(result.data)
    return {"rel_rms": result.report.rel_rms, "rel_hausdorff": result.report.rel_hausdorff}


def build_mandible(shared: Path, out: Path) -> dict:
    mesh = _load_obj(shared / MANDIBLE)
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    figures = _convert(vertices, faces, out, "mandible.lat", MANDIBLE_TOLERANCE)
    return {
        "made_from": _sources_sha256(shared, [MANDIBLE]),
        "how": f"converted at tolerance {MANDIBLE_TOLERANCE:g}",
        **figures,
        "license": "ArtiSynth_Models_LICENSE.txt",
    }


def _maxilla_parts(shared: Path):
    """(bone, teeth) of the maxilla: its closed components are the teeth."""
    import trimesh

    parts = _load_obj(shared / MAXILLA).split(only_watertight=False)
    teeth = [p for p in parts if p.is_watertight]
    bone = [p for p in parts if not p.is_watertight]
    return trimesh.util.concatenate(bone), trimesh.util.concatenate(teeth), len(teeth)


def build_maxilla(shared: Path, out: Path) -> dict:
    bone, _, _ = _maxilla_parts(shared)
    figures = _convert(np.asarray(bone.vertices), np.asarray(bone.faces), out, "maxilla.lat")
    return {
        "made_from": _sources_sha256(shared, [MAXILLA]),
        "how": f"the open components (bone), converted at tolerance {TOLERANCE:g}",
        **figures,
        "license": "ArtiSynth_Models_LICENSE.txt",
    }


def build_upper_teeth(shared: Path, out: Path) -> dict:
    _, teeth, count = _maxilla_parts(shared)
    figures = _convert(np.asarray(teeth.vertices), np.asarray(teeth.faces), out, "upper_teeth.lat")
    return {
        "made_from": _sources_sha256(shared, [MAXILLA]),
        "how": f"the {count} closed components (teeth), converted at tolerance {TOLERANCE:g}",
        **figures,
        "license": "ArtiSynth_Models_LICENSE.txt",
    }


def build_track(shared: Path, out: Path) -> dict:
    """The track as ``lattice track import --resample TRACK_STEP`` writes it: a ``track.add``
    op of the mandible."""
    from lattice_core.motion import import_track, read_pose_file, track_op

    track = import_track(read_pose_file(shared / JAW_POSES), resample=TRACK_STEP)
    op = track_op(track, TRACK_ID, "mandible")
    (out / "jaw_hingeopenchew.json").write_text(json.dumps(op, separators=(",", ":")) + "\n")
    r = track.report
    return {
        "made_from": _sources_sha256(shared, [JAW_POSES]),
        "how": f"lattice track import --resample {TRACK_STEP:g}: {r['keyframes']} keyframes "
        f"from the {r['rows']} poses (1 ms apart), times from 0; rotations re-orthonormalised "
        f"(|R Rt - I| up to {r['max_orthonormality_error']:.4f}, entries moved by "
        f"{r['max_orthonormal_correction']:.4f} at worst)",
        "keyframes": r["keyframes"],
        "max_orthonormal_correction": r["max_orthonormal_correction"],
        "license": "ArtiSynth_Models_LICENSE.txt",
    }


def jaw_landmarks(shared: Path) -> dict:
    """The points of the mandible whose paths the jaw scene draws, in its rest frame (mm).

    The lower incisal point: the vertex of the mandible within MIDLINE mm of the midline whose
    path under the recorded poses (every 1 ms pose, re-orthonormalised) best matches the
    recorded incisal displacements (``incisor_disp_hingeopenchew.raw``, over the times both
    files cover); the condyles: the top of each condylar head (the highest vertex behind
    CONDYLE_BEHIND mm on each side).
    """
    from lattice_core.motion import fit_rest_point, read_displacements, read_pose_file

    vertices = np.asarray(_load_obj(shared / MANDIBLE).vertices)
    series = read_pose_file(shared / JAW_POSES)
    times, displacements = read_displacements(shared / INCISOR_PATH)
    count = min(len(times), len(series.times))
    if not np.allclose(times[:count], series.times[:count]):
        raise ValueError(f"{INCISOR_PATH} and {JAW_POSES} are not sampled at the same times")
    midline = vertices[np.abs(vertices[:, 0]) <= MIDLINE]
    fit = fit_rest_point(series.matrices[:count], displacements[:count], midline)
    behind = vertices[vertices[:, 1] >= CONDYLE_BEHIND]
    condyles = {}
    for side, mask in (("+x", behind[:, 0] > 0), ("-x", behind[:, 0] < 0)):
        top = behind[mask][np.argmax(behind[mask][:, 2])]
        condyles[side] = [float(v) for v in top]
    return {
        "incisor": {
            "point": [float(v) for v in fit.point],
            "fit_rms_mm": round(fit.rms, 4),
            "fit_max_mm": round(fit.max, 4),
            "samples": fit.samples,
        },
        "condyles": condyles,
    }


def build_landmarks(shared: Path, out: Path) -> dict:
    landmarks = jaw_landmarks(shared)
    (out / "jaw_landmarks.json").write_text(json.dumps(landmarks, indent=1) + "\n")
    fit = landmarks["incisor"]
    return {
        "made_from": _sources_sha256(shared, [MANDIBLE, JAW_POSES, INCISOR_PATH]),
        "how": f"incisal point: the mandible vertex within {MIDLINE:g} mm of the midline whose "
        f"path best fits the recorded incisal path ({fit['samples']} poses: rms "
        f"{fit['fit_rms_mm']} mm, max {fit['fit_max_mm']} mm); condyles: the top of each "
        "condylar head",
        "license": "ArtiSynth_Models_LICENSE.txt",
    }


# -- the table of assets ------------------------------------------------------------------------

#: name -> builder(shared, out) -> manifest facts; in build order (the CT models need the
#: volume asset).
BUILDERS: dict[str, Callable[[Path, Path], dict]] = {
    "headsq.nrrd": build_headsq,
    "ct_skin.lat": lambda shared, out: _reconstruct(
        out, "ct_skin.lat", SKIN_LEVEL, SKIN_TOLERANCE, SKIN_SMOOTHING
    ),
    "ct_bone.lat": lambda shared, out: _reconstruct(
        out, "ct_bone.lat", BONE_LEVEL, TOLERANCE, BONE_SMOOTHING
    ),
    "mandible.lat": build_mandible,
    "maxilla.lat": build_maxilla,
    "upper_teeth.lat": build_upper_teeth,
    "jaw_hingeopenchew.json": build_track,
    "jaw_landmarks.json": build_landmarks,
    **{
        name: functools.partial(lesson_assets.build_asset, name=name)
        for name in lesson_assets.ASSET_NAMES
    },
}


def build(shared: Path, out: Path, only: list[str] | None = None) -> dict:
    """Build the assets named in ``only`` (default all) into ``out``; returns their manifest
    entries. An asset another one is made from is copied from ``ASSETS`` when not rebuilt."""
    names = only or list(BUILDERS)
    manifest = {}
    for name in names:
        made_from_the_volume = name in ("ct_skin.lat", "ct_bone.lat")
        if made_from_the_volume and not (out / "headsq.nrrd").exists():
            shutil.copy(ASSETS / "headsq.nrrd", out / "headsq.nrrd")
        started = time.perf_counter()
        _say(f"{name} ...")
        facts = BUILDERS[name](shared, out)
        path = out / name
        manifest[name] = {"bytes": path.stat().st_size, "sha256": _sha256(path), **facts}
        _say(f"{name}: {path.stat().st_size} bytes in {time.perf_counter() - started:.1f} s")
    return manifest


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare, do not write")
    parser.add_argument("--only", action="append", choices=list(BUILDERS), help="one asset")
    parser.add_argument("--shared", type=Path, default=SHARED, help=f"default {SHARED}")
    args = parser.parse_args(argv)
    if not args.shared.is_dir():
        print(f"lattice: error: {args.shared} is not a folder (set LATTICE_SHARED_DATA)")
        return 2
    if not args.check:
        ASSETS.mkdir(exist_ok=True)
        manifest = build(args.shared, ASSETS, args.only)
        path = ASSETS / "MANIFEST.json"
        known = json.loads(path.read_text()) if path.exists() else {}
        known.update(manifest)
        path.write_text(json.dumps(dict(sorted(known.items())), indent=1) + "\n")
        (ASSETS / "licenses").mkdir(exist_ok=True)
        for name in LICENSES:
            (ASSETS / "licenses" / name).write_bytes((args.shared / "licenses" / name).read_bytes())
        return 0
    with tempfile.TemporaryDirectory() as folder:
        manifest = build(args.shared, Path(folder), args.only)
        differ = [n for n, e in manifest.items() if e["sha256"] != _sha256(ASSETS / n)]
    for name, entry in manifest.items():
        state = "DIFFERS" if name in differ else "same bytes"
        print(f"{name:24s} {entry['bytes']:8d} B  {state}")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
