"""The generated session's jaw track opens the mouth of the model it drives."""

from __future__ import annotations

import numpy as np
import pytest

from lattice_core.demo import demo_model
from session.demo import GENERATED_HINGE, jaw_track
from session.timeline import _quat_matrix


def _moved(pose: list[float], point: np.ndarray) -> np.ndarray:
    return _quat_matrix(np.asarray(pose[3:])) @ point + np.asarray(pose[:3])


def _generated_chin() -> np.ndarray:
    vertices = demo_model().vertices
    return vertices[np.argmax(np.linalg.norm(vertices - GENERATED_HINGE.point, axis=1))]


def test_jaw_track_lowers_the_chin_and_glides_the_condyles():
    hinge, chin = GENERATED_HINGE, _generated_chin()
    times, poses = jaw_track(hinge)
    assert times[0] == 0.0 and np.allclose(np.diff(times), 0.11)
    widest = poses[len(poses) // 2]
    assert _moved(widest, chin)[2] < chin[2] - 10  # the chin goes down by more than 1 cm
    hinge_point = np.array(hinge.point)
    glide = _moved(widest, hinge_point) - hinge_point
    assert glide == pytest.approx([0.0, 2.0 * hinge.forward, 0.0], abs=1e-9)
    assert np.allclose(_moved(poses[0], chin), chin)
