"""surgapp.vision.stereo against a synthetic rig whose pose is known exactly (OpenCV's projection as the model)."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp.errors import ConfigError
from surgapp.geometry import invert
from surgapp.vision.errors import pose_error
from surgapp.vision.stereo import common_points, stereo_calibrate

K_L = np.array([[610.0, 0, 318.0], [0, 608.0, 242.0], [0, 0, 1]])
K_R = np.array([[605.0, 0, 322.0], [0, 604.0, 238.0], [0, 0, 1]])
D_L = np.array([-0.15, 0.05, 0.0, 0.0, 0.0])
D_R = np.array([-0.12, 0.04, 0.0, 0.0, 0.0])


def _rig_views(rng, T_left_right, n=10):
    i, j = np.meshgrid(np.arange(8), np.arange(5))
    obj = np.stack([i.ravel() * 0.03, j.ravel() * 0.03, np.zeros(i.size)], axis=1)
    T_right_left = invert(T_left_right)
    objs, ls, rs = [], [], []
    for _ in range(n):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("xyz", rng.uniform(-30, 30, 3), degrees=True).as_matrix()
        T[:3, 3] = [rng.uniform(-0.1, 0.0), rng.uniform(-0.08, 0.0), rng.uniform(0.45, 0.6)]
        out = []
        for K, D, Tc in ((K_L, D_L, T), (K_R, D_R, T_right_left @ T)):
            p = cv2.projectPoints(obj, cv2.Rodrigues(Tc[:3, :3])[0], Tc[:3, 3], K, D)[0].reshape(-1, 2)
            out.append(p + rng.normal(scale=0.05, size=p.shape))
        objs.append(obj), ls.append(out[0]), rs.append(out[1])
    return objs, ls, rs


def test_recovers_the_rig_and_baseline():
    rng = np.random.default_rng(0)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("y", -2.0, degrees=True).as_matrix()
    T[:3, 3] = [0.06, 0.001, -0.002]
    objs, ls, rs = _rig_views(rng, T)
    pair = stereo_calibrate(objs, ls, rs, K_L, D_L, K_R, D_R, (640, 480))
    e = pose_error(pair.T_left_right, T)
    assert e.translation_mm < 0.2 and e.rotation_deg < 0.05
    assert abs(pair.baseline_m - np.linalg.norm(T[:3, 3])) < 2e-4
    assert pair.rms_px < 0.15
    # rectified: both P share fx and rows, the right one carries the baseline
    assert abs(pair.P2[0, 3] / pair.P2[0, 0] + pair.baseline_m) < 1e-3


def test_common_points_and_too_few_views():
    obj = np.arange(30, dtype=float).reshape(10, 3)
    o, a, b = common_points(np.array([1, 3, 5]), np.ones((3, 2)), np.array([3, 5, 7]), 2 * np.ones((3, 2)), obj)
    assert o.tolist() == obj[[3, 5]].tolist() and a.shape == b.shape == (2, 2)
    with pytest.raises(ConfigError, match="at least 3"):
        stereo_calibrate([obj] * 2, [np.ones((10, 2))] * 2, [np.ones((10, 2))] * 2, K_L, D_L, K_R, D_R, (640, 480))


def test_read_only_intrinsics_from_a_calibration_are_accepted():
    """A CameraCalibration's K and dist are read-only arrays; OpenCV writes into what it is given."""
    rng = np.random.default_rng(1)
    T = np.eye(4)
    T[:3, 3] = [0.05, 0.0, 0.0]
    objs, ls, rs = _rig_views(rng, T)
    frozen = []
    for a in (K_L, D_L, K_R, D_R):
        a = np.array(a, dtype=np.float64)
        a.setflags(write=False)
        frozen.append(a)
    pair = stereo_calibrate(objs, ls, rs, *frozen, (640, 480))
    assert abs(pair.baseline_m - 0.05) < 2e-4
