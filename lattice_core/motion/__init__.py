"""Rigid-body motion of a model: keyframes read from motion files, tracks, point paths.

- :mod:`~lattice_core.motion.poses`: reading pose files (``.raw``, CSV) with every row checked;
- :mod:`~lattice_core.motion.rigid`: nearest rotations, quaternions, interpolation as the
  session's playback does it, in bulk;
- :mod:`~lattice_core.motion.track`: a pose series as ``track.add`` keyframes (resampled on
  request) and the ops that carry a long track;
- :mod:`~lattice_core.motion.fit`: the rest point whose path best matches a recorded one;
- :mod:`~lattice_core.motion.plot`: point paths in the sagittal and frontal planes (PNG).
"""

from lattice_core.motion.fit import RestPointFit, fit_rest_point, read_displacements
from lattice_core.motion.poses import PoseFileError, PoseSeries, read_pose_file
from lattice_core.motion.rigid import (
    apply_matrices,
    interpolate_poses,
    nearest_rotation,
    pose_matrices,
    quaternions,
    rotation_matrices,
)
from lattice_core.motion.track import (
    KEYFRAMES_PER_OP,
    MAX_TRACK_KEYFRAMES,
    Track,
    import_track,
    track_op,
    track_ops,
)

__all__ = [
    "KEYFRAMES_PER_OP",
    "MAX_TRACK_KEYFRAMES",
    "PoseFileError",
    "PoseSeries",
    "RestPointFit",
    "Track",
    "apply_matrices",
    "fit_rest_point",
    "import_track",
    "interpolate_poses",
    "nearest_rotation",
    "pose_matrices",
    "quaternions",
    "read_displacements",
    "read_pose_file",
    "rotation_matrices",
    "track_op",
    "track_ops",
]
