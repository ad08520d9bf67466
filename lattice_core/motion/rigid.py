"""Rigid poses in bulk: nearest rotations, unit quaternions, and keyframe interpolation.

A pose is (tx, ty, tz, qw, qx, qy, qz): a translation (model units, mm) and a unit quaternion,
the form ``track.add`` takes (docs/protocol.md section 4). Its matrix maps a point of the model's
rest frame to where it is at that time: ``x' = R(q) x + t``. Every function works on arrays of
poses at once (shapes in the docstrings), so importing or sampling thousands of keyframes is a
few numpy calls.

:func:`pose_matrices` interpolates keyframes exactly as the session's playback does
(``session.timeline.track_pose``: translation lerp, shortest-arc slerp, a normalised lerp when
the quaternions are within 0.9995 of each other, held before the first and after the last
keyframe), so a path sampled here is the path every client shows.
"""

from __future__ import annotations

import numpy as np

#: Quaternion dot product above which slerp becomes a normalised lerp (as the playback does).
SLERP_LINEAR_ABOVE = 0.9995


def nearest_rotation(matrices: np.ndarray) -> np.ndarray:
    """The rotations closest to 3x3 matrices in the Frobenius norm (polar decomposition).

    Args:
        matrices: (N, 3, 3) finite, each with a positive determinant (the caller refuses
            reflections and singular matrices first: their nearest rotation says nothing).

    Returns:
        (N, 3, 3) orthonormal with determinant +1.
    """
    u, _, vt = np.linalg.svd(matrices)
    d = np.sign(np.linalg.det(u @ vt))
    u[:, :, 2] *= d[:, None]  # flip the last singular direction where U Vt is a reflection
    return u @ vt


def orthonormality_error(matrices: np.ndarray) -> np.ndarray:
    """(N,) largest entry of |R Rᵀ − I| of each (N, 3, 3) matrix (0 for a rotation)."""
    gram = matrices @ np.swapaxes(matrices, 1, 2)
    return np.abs(gram - np.eye(3)).max(axis=(1, 2))


def quaternions(rotations: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions (w, x, y, z), w >= 0, of (N, 3, 3) rotation matrices.

    Shepperd's method: from the largest of the trace and the diagonal, so that no branch
    divides by a small number.
    """
    r = np.asarray(rotations, dtype=np.float64)
    trace = np.einsum("nii->n", r)
    diagonal = np.einsum("nii->ni", r)
    pick = np.argmax(np.concatenate([trace[:, None], diagonal], axis=1), axis=1)
    q = np.empty((len(r), 4))
    for k in range(4):
        rows = pick == k
        m = r[rows]
        if k == 0:
            s = 2.0 * np.sqrt(1.0 + trace[rows])
            q[rows] = np.stack(
                [s / 4, (m[:, 2, 1] - m[:, 1, 2]) / s, (m[:, 0, 2] - m[:, 2, 0]) / s,
                 (m[:, 1, 0] - m[:, 0, 1]) / s], axis=1)  # fmt: skip
            continue
        i = k - 1
        j, l = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(np.maximum(1.0 + m[:, i, i] - m[:, j, j] - m[:, l, l], 0.0))
        q[rows, 0] = (m[:, l, j] - m[:, j, l]) / s
        q[rows, 1 + i] = s / 4
        q[rows, 1 + j] = (m[:, j, i] + m[:, i, j]) / s
        q[rows, 1 + l] = (m[:, l, i] + m[:, i, l]) / s
    q[q[:, 0] < 0] *= -1.0
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def rotation_matrices(quats: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations of (N, 4) quaternions (w, x, y, z), normalised first."""
    q = quats / np.linalg.norm(quats, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def interpolate_poses(times: np.ndarray, poses: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Poses of a keyframe track at times ``at``, as the shared playback evaluates them.

    Args:
        times: (K,) strictly increasing keyframe times (s).
        poses: (K, 7) keyframe poses (tx, ty, tz, qw, qx, qy, qz), unit quaternions.
        at: (M,) times to evaluate (s); before the first keyframe the first pose holds, after
            the last the last one.

    Returns:
        (M, 7) poses; the quaternions are unit except where the normalised-lerp branch leaves
        them a hair short of it (:func:`rotation_matrices` normalises, as the playback does).
    """
    times = np.asarray(times, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    at = np.asarray(at, dtype=np.float64)
    if len(times) == 1:
        return np.repeat(poses[:1], len(at), axis=0)
    i = np.clip(np.searchsorted(times, at, side="right") - 1, 0, len(times) - 2)
    s = np.clip((at - times[i]) / (times[i + 1] - times[i]), 0.0, 1.0)[:, None]
    a, b = poses[i], poses[i + 1]
    qa, qb = a[:, 3:], b[:, 3:].copy()
    dot = np.einsum("ij,ij->i", qa, qb)
    flip = dot < 0.0  # the shortest arc
    qb[flip] *= -1.0
    dot = np.abs(dot)[:, None]
    theta = np.arccos(np.minimum(dot, 1.0))
    sin_theta = np.sin(theta)
    linear = dot > SLERP_LINEAR_ABOVE
    safe = np.where(linear, 1.0, sin_theta)
    wa = np.where(linear, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
    wb = np.where(linear, s, np.sin(s * theta) / safe)
    q = wa * qa + wb * qb
    translation = a[:, :3] + s * (b[:, :3] - a[:, :3])
    return np.concatenate([translation, q], axis=1)


def pose_matrices(times: np.ndarray, poses: np.ndarray, at: np.ndarray) -> np.ndarray:
    """(M, 4, 4) matrices of :func:`interpolate_poses` (same arguments)."""
    sampled = interpolate_poses(times, poses, at)
    out = np.zeros((len(sampled), 4, 4))
    out[:, :3, :3] = rotation_matrices(sampled[:, 3:])
    out[:, :3, 3] = sampled[:, :3]
    out[:, 3, 3] = 1.0
    return out


def apply_matrices(matrices: np.ndarray, point: np.ndarray) -> np.ndarray:
    """(M, 3) images of one point (3,) under (M, 4, 4) affine matrices."""
    point = np.asarray(point, dtype=np.float64)
    return matrices[:, :3, :3] @ point + matrices[:, :3, 3]
