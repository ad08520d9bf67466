"""Time-dependent views of a scene: the playback position and the animated pose of nodes.

Pure functions of a scene and a server time (seconds); clients and viewers call them every frame
with their estimate of the server's clock (``SessionClient.server_now()``). The formulas are the
ones in docs/protocol.md, section 6.4.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from session.fields import OpRejected
from session.state import Scene, Track, playback_position, track_duration

__all__ = ["node_matrix", "playback_position", "track_duration", "track_pose"]


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def track_pose(track: Track, t: float) -> np.ndarray:
    """(4, 4) pose of a track at time ``t`` (s): translation lerp, quaternion slerp; held
    constant before the first and after the last keyframe."""
    times = track.times
    if t <= times[0] or len(times) == 1:
        pose = np.asarray(track.poses[0])
    elif t >= times[-1]:
        pose = np.asarray(track.poses[-1])
    else:
        i = bisect.bisect_right(times, t) - 1
        s = (t - times[i]) / (times[i + 1] - times[i])
        a, b = np.asarray(track.poses[i]), np.asarray(track.poses[i + 1])
        qa, qb = a[3:], b[3:]
        dot = float(qa @ qb)
        if dot < 0.0:  # shortest arc
            qb, dot = -qb, -dot
        if dot > 0.9995:
            q = qa + s * (qb - qa)
        else:
            theta = math.acos(min(1.0, dot))
            q = (math.sin((1 - s) * theta) * qa + math.sin(s * theta) * qb) / math.sin(theta)
        pose = np.concatenate([a[:3] + s * (b[:3] - a[:3]), q])
    matrix = np.eye(4)
    matrix[:3, :3] = _quat_matrix(pose[3:])
    matrix[:3, 3] = pose[:3]
    return matrix


def node_matrix(scene: Scene, node_id: str, server_time: float | None = None) -> np.ndarray:
    """(4, 4) world matrix of a node: parent chain, own transform, and (when ``server_time`` is
    given) the poses of its tracks at the playback position, composed in track-id order."""
    node = scene.nodes.get(node_id)
    if node is None:
        raise OpRejected("not_found", f"node={node_id!r} is not a node of the scene")
    matrix = np.asarray(node.transform, dtype=np.float64).reshape(4, 4)
    if server_time is not None:
        t = playback_position(scene, server_time)
        for _, track in sorted(scene.tracks.items()):
            if track.node == node_id:
                matrix = matrix @ track_pose(track, t)
    if node.parent is not None:
        matrix = node_matrix(scene, node.parent, server_time) @ matrix
    return matrix
