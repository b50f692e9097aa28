"""pose_error: one order (rotation, translation) and SI units, against closed-form perturbations."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp.frames import FrameError
from surgapp.geometry import rotation_error_deg
from surgapp.vision.errors import pose_error


@pytest.mark.parametrize("angle", [1e-9, 1e-4, 0.3, 2.0, math.pi - 1e-6])
def test_known_perturbation(angle):
    rng = np.random.default_rng(5)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    d = np.eye(4)
    d[:3, :3] = Rotation.from_rotvec(angle * axis).as_matrix()
    T_est = T @ d
    T_est[:3, 3] += [0.003, -0.004, 0.0]
    e = pose_error(T_est, T)
    assert e.rotation_rad == pytest.approx(angle, rel=1e-6)
    assert e.translation_m == pytest.approx(0.005, rel=1e-9)
    assert e.translation_mm == pytest.approx(5.0) and e.rotation_deg == pytest.approx(math.degrees(angle), rel=1e-6)
    if angle > 1e-3:
        assert e.rotation_deg == pytest.approx(rotation_error_deg(T_est, T), rel=1e-6)


def test_not_a_rigid_transform():
    with pytest.raises(FrameError):
        pose_error(np.full((4, 4), np.nan), np.eye(4))
    with pytest.raises(FrameError):
        pose_error(np.diag([1.0, 1.0, -1.0, 1.0]), np.eye(4))
