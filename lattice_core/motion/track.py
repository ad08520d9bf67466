"""From a pose series to a session track: keyframe times and poses, resampled on request.

The track is what ``track.add`` takes (docs/protocol.md section 4): ``times`` strictly
increasing from 0 and ``poses`` (tx, ty, tz, qw, qx, qy, qz) with unit quaternions (w >= 0).
One op carries at most :data:`KEYFRAMES_PER_OP` keyframes (the 256 KB frame limit); a longer
track is one ``track.add`` and then ``track.extend`` ops (:func:`track_ops`), up to the
session's keyframe budget, :data:`MAX_TRACK_KEYFRAMES`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from lattice_core.errors import LatticeMeshError
from lattice_core.motion.poses import PoseSeries
from lattice_core.motion.rigid import interpolate_poses, quaternions

#: Keyframes one track op carries (session.fields.MAX_KEYFRAMES; 2,000 of them are 146 KB of
#: msgpack, within the 256 KB frame limit).
KEYFRAMES_PER_OP = 2_000
#: Keyframes a session's tracks hold together (session.optypes.motion: 64 tracks of 2,000, the
#: most track.add alone allows, so extending a track never raises what a scene can cost).
MAX_TRACK_KEYFRAMES = 128_000
#: Largest track time (s), the protocol's time bound (session.fields.MAX_TIME).
MAX_TIME = 1e6
#: Shortest resampling step (s).
MIN_STEP = 1e-6
_TIME_DECIMALS = 9  # times are written to the nanosecond where that keeps them increasing


@dataclass(frozen=True)
class Track:
    """Keyframes ready for ``track.add``.

    times: (K,) s, strictly increasing.
    poses: (K, 7) tx, ty, tz (mm), qw, qx, qy, qz (unit, qw >= 0).
    report: what was done (keys in :func:`import_track`).
    """

    times: np.ndarray
    poses: np.ndarray
    report: dict = field(default_factory=dict)


def import_track(
    series: PoseSeries, *, resample: float | None = None, keep_times: bool = False
) -> Track:
    """The series as track keyframes.

    Args:
        series: poses read by :func:`lattice_core.motion.read_pose_file`.
        resample: a step (s): keyframes every ``resample`` s from the first pose to the last
            (lerp and slerp between the file's poses, as playback interpolates), instead of the
            file's own times.
        keep_times: keep the file's times; by default they are shifted so the track starts at
            0 (the shared timeline starts there; ``time_offset`` in the report is the shift).

    Returns:
        The track; ``report`` holds ``keyframes``, ``duration`` (s), ``step`` (median step, s),
        ``step_min``, ``step_max``, ``time_offset`` (s subtracted from the file's times),
        ``resampled`` (the step or None), ``rows`` (the file's), ``layout``,
        ``max_orthonormal_correction`` and ``correction_line`` (see PoseSeries),
        ``max_orthonormality_error``, ``max_translation`` (mm), ``ops`` (track ops needed).

    Raises:
        LatticeMeshError for a bad step, times out of the protocol's range (with keep_times),
        or more keyframes than a session holds.
    """
    times = series.times
    poses = np.concatenate([series.translations, quaternions(series.rotations)], axis=1)
    offset = 0.0 if keep_times else float(times[0])
    if resample is not None:
        if not (math.isfinite(resample) and resample >= MIN_STEP):
            raise LatticeMeshError(f"resample={resample} must be a step of at least {MIN_STEP} s")
        span = float(times[-1] - times[0])
        count = math.floor(span / resample * (1 + 1e-12)) + 1
        _check_count(count, f"resampling {span:g} s every {resample:g} s")
        at = times[0] + resample * np.arange(count)
        poses = interpolate_poses(times, poses, at)
        poses[:, 3:] /= np.linalg.norm(poses[:, 3:], axis=1, keepdims=True)
        poses[poses[:, 3] < 0, 3:] *= -1.0
        new_times = _tidy(resample * np.arange(count) + (float(times[0]) - offset))
    else:
        _check_count(len(times), "the file")
        new_times = _tidy(times - offset)
    if new_times[0] < 0.0 or new_times[-1] > MAX_TIME:
        hint = " (without keep_times the track starts at 0)" if keep_times else ""
        raise LatticeMeshError(
            f"times run from {float(new_times[0])!r} to {float(new_times[-1])!r} s; a track's "
            f"times are within [0, {MAX_TIME:g}]{hint}"
        )
    steps = np.diff(new_times)
    report = {
        "keyframes": len(new_times),
        "duration": float(new_times[-1] - new_times[0]),
        "step": float(np.median(steps)) if len(steps) else 0.0,
        "step_min": float(steps.min()) if len(steps) else 0.0,
        "step_max": float(steps.max()) if len(steps) else 0.0,
        "time_offset": offset,
        "resampled": resample,
        "rows": len(times),
        "layout": series.layout,
        "max_orthonormal_correction": series.max_correction,
        "correction_line": series.correction_line,
        "max_orthonormality_error": series.max_orthonormality_error,
        "max_translation": float(np.abs(poses[:, :3]).max()),
        "ops": math.ceil(len(new_times) / KEYFRAMES_PER_OP),
    }
    return Track(new_times, poses, report)


def _check_count(count: int, what: str) -> None:
    if count > MAX_TRACK_KEYFRAMES:
        raise LatticeMeshError(
            f"{what} gives {count} keyframes; a session holds at most {MAX_TRACK_KEYFRAMES} "
            "(resample it: --resample STEP)"
        )


def _tidy(times: np.ndarray) -> np.ndarray:
    """Times rounded to the nanosecond (0.002 - 0.001 is 0.0009999999999999998 in binary),
    unless that would make two of them equal."""
    rounded = np.round(times, _TIME_DECIMALS)
    if len(rounded) > 1 and not (np.diff(rounded) > 0).all():
        return np.asarray(times, dtype=np.float64)
    return rounded + 0.0  # no -0.0


def track_op(track: Track, track_id: str, node: str) -> dict:
    """The ``track.add`` op of a whole track (plain lists; more than KEYFRAMES_PER_OP
    keyframes need :func:`track_ops` to be sent)."""
    return {
        "type": "track.add",
        "track": track_id,
        "node": node,
        "times": [float(t) for t in track.times],
        "poses": [[float(v) for v in pose] for pose in track.poses],
    }


def track_ops(op: dict, per_op: int = KEYFRAMES_PER_OP) -> list[dict]:
    """A ``track.add`` op of any length as the ops that send it: a ``track.add`` with the
    first ``per_op`` keyframes, then ``track.extend`` ops with the rest in order."""
    times, poses = op["times"], op["poses"]
    out = []
    for start in range(0, max(len(times), 1), per_op):
        kind = "track.add" if start == 0 else "track.extend"
        chunk = {"type": kind, "track": op["track"]}
        if start == 0:
            chunk["node"] = op["node"]
        chunk["times"] = times[start : start + per_op]
        chunk["poses"] = poses[start : start + per_op]
        out.append(chunk)
    return out
