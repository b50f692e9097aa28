"""Pose errors and the accuracy label against constructed transforms."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp_glenoid.accuracy import is_accurate, pose_errors


def test_pose_errors_of_a_known_perturbation():
    T_gt = np.eye(4)
    T_gt[:3, :3] = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix()
    T_gt[:3, 3] = [0.01, -0.02, 0.45]
    T_est = T_gt.copy()
    T_est[:3, :3] = Rotation.from_rotvec(np.radians(7.5) * np.array([0.6, 0.0, 0.8])).as_matrix() @ T_gt[:3, :3]
    T_est[:3, 3] += [0.003, 0.0, -0.004]
    rot, trans = pose_errors(T_est, T_gt)
    assert rot == pytest.approx(7.5, abs=1e-6) and trans == pytest.approx(5.0, abs=1e-9)
    with pytest.raises(ValueError, match="non-finite"):
        pose_errors(np.full((4, 4), np.nan), T_gt)


def test_accuracy_thresholds_are_strict():
    assert is_accurate(3.99, 9.99) is True
    assert is_accurate(4.0, 1.0) is False and is_accurate(1.0, 10.0) is False
    np.testing.assert_array_equal(is_accurate([1.0, 5.0, np.nan], [1.0, 1.0, 1.0]), [True, False, False])
