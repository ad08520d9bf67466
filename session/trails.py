"""The path of a motion trail: where a point of a moving node is over the whole timeline.

A trail (``trail.add``, :mod:`session.optypes.motion`) names a node and a point in its model
frame. Its path is that point's world position at the timeline positions :func:`trail_times`
gives, under the node's world matrix (parents, transform, tracks) at each of them: the
polyline every client draws (docs/protocol.md section 6.5). The web client's port of these
functions computes the same times and points.
"""

from __future__ import annotations

import numpy as np

from lattice_core.motion.rigid import apply_matrices, pose_matrices
from session.fields import OpRejected
from session.optypes.motion import PART
from session.state import Scene, track_duration

#: Intervals of the uniform grid that every trail's times include (slerp arcs between sparse
#: keyframes are curves: the grid draws them as such).
TRAIL_GRID = 256
#: Sample times of one trail at most; a denser union is replaced by a uniform grid this long.
MAX_TRAIL_SAMPLES = 2048


def _chain(scene: Scene, node_id: str) -> list[str]:
    """The node and its ancestors, the node first."""
    chain = []
    current: str | None = node_id
    while current is not None:
        chain.append(current)
        current = scene.nodes[current].parent
    return chain


def trail_times(scene: Scene, node_id: str) -> np.ndarray:
    """(M,) timeline positions (s) at which a trail of ``node_id`` is sampled, increasing.

    The keyframe times within [0, D] of every track that moves the node or one of its
    ancestors, merged with the grid ``D * i / TRAIL_GRID`` (i = 0..TRAIL_GRID), D being the
    timeline's duration (the longest track's end); when that union has more than
    MAX_TRAIL_SAMPLES times, the grid ``D * i / (MAX_TRAIL_SAMPLES - 1)`` instead. Without
    tracks, [0].
    """
    duration = track_duration(scene)
    if duration <= 0.0:
        return np.zeros(1)
    chain = set(_chain(scene, node_id))
    keys = [np.asarray(t.times) for t in scene.tracks.values() if t.node in chain]
    grid = duration * np.arange(TRAIL_GRID + 1) / TRAIL_GRID
    times = np.unique(np.concatenate([grid, *keys]))
    times = times[(times >= 0.0) & (times <= duration)]
    if len(times) > MAX_TRAIL_SAMPLES:
        return duration * np.arange(MAX_TRAIL_SAMPLES) / (MAX_TRAIL_SAMPLES - 1)
    return times


def node_matrices(scene: Scene, node_id: str, positions: np.ndarray) -> np.ndarray:
    """(M, 4, 4) world matrices of a node at timeline positions (M,): parent chain, own
    transform and its tracks' poses (track-id order), as ``session.timeline.node_matrix`` at
    each position."""
    node = scene.nodes[node_id]
    matrices = np.broadcast_to(np.asarray(node.transform).reshape(4, 4), (len(positions), 4, 4))
    for _, track in sorted(scene.tracks.items()):
        if track.node == node_id:
            matrices = matrices @ pose_matrices(
                np.asarray(track.times), np.asarray(track.poses), positions
            )
    if node.parent is not None:
        matrices = node_matrices(scene, node.parent, positions) @ matrices
    return np.array(matrices)


def trail_path(scene: Scene, trail_id: str) -> tuple[np.ndarray, np.ndarray]:
    """(times (M,), points (M, 3)) of a trail: timeline positions (s) and world positions (mm).

    Raises OpRejected("not_found") for an unknown trail.
    """
    trail = scene.part(PART).get(trail_id)
    if trail is None:
        raise OpRejected("not_found", f"trail={trail_id!r} is not a trail of the scene")
    times = trail_times(scene, trail.node)
    return times, apply_matrices(node_matrices(scene, trail.node, times), trail.point)
