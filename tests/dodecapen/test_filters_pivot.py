"""The pose Kalman filter (through the rotation-vector wrap, dropouts, lost) and pivot calibration."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp.errors import ConfigError
from surgapp.kinematics.pivot import pivot_calibration
from surgapp.vision.filters import PoseKalmanFilter


def _pose(t: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 1.0] / np.linalg.norm([0.3, -0.2, 1.0]) *
                                     np.radians(150 + 300 * t)).as_matrix()
    T[:3, 3] = [0.05 * t, -0.02 * t, 0.3]
    return T


def _angle_deg(A, B):
    return np.degrees((Rotation.from_matrix(A[:3, :3]).inv() * Rotation.from_matrix(B[:3, :3])).magnitude())


def test_no_jump_where_the_rotation_vector_wraps_and_prediction_through_dropouts():
    rng = np.random.default_rng(0)
    f = PoseKalmanFilter(meas_sigma_m=2e-4, meas_sigma_rad=2e-3, max_predict_s=0.2)
    errors, predicted, statuses = [], [], []
    for k in range(90):  # 3 s at 30 Hz: the rotation passes 180 deg (the wrap) at t = 0.1 s and again later
        t = k / 30
        T = _pose(t)
        noisy = T.copy()
        noisy[:3, :3] = Rotation.from_rotvec(rng.normal(0, 2e-3, 3)).as_matrix() @ T[:3, :3]
        noisy[:3, 3] += rng.normal(0, 2e-4, 3)
        out = f.step(None if 40 <= k < 44 else noisy, t)
        statuses.append(out.status)
        if k > 10:
            (predicted if out.status == "predicting" else errors).append(_angle_deg(out.T, T))
    assert max(errors) < 0.5  # 300 deg/s, through the wrap: no jump
    assert max(predicted) < 2.0  # 4 frames predicted from the velocity (its error grows ~0.3 deg a frame)
    assert statuses[40:44] == ["predicting"] * 4 and statuses[44] == "tracking"


def test_lost_after_the_prediction_time_then_frozen_and_restarted():
    f = PoseKalmanFilter(max_predict_s=0.1)
    f.step(_pose(0.0), 0.0)
    f.step(_pose(0.033), 0.033)
    held = [f.step(None, t) for t in (0.066, 0.1, 0.2, 0.3)]
    assert [h.status for h in held] == ["predicting", "predicting", "lost", "lost"]
    assert np.allclose(held[2].T, held[3].T)  # frozen
    back = f.step(_pose(0.4), 0.4)
    assert back.status == "tracking" and np.allclose(back.T, _pose(0.4))


def _pivot_poses(rng, tip, pivot, n=40, noise=0.0):
    Ts = []
    for _ in range(n):
        R = Rotation.from_rotvec(rng.normal(0, 0.4, 3)).as_matrix()
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = pivot - R @ tip + rng.normal(0, noise, 3)
        Ts.append(T)
    return np.array(Ts)


def test_pivot_calibration_recovers_tip_and_pivot_and_agrees_with_scikit_surgery():
    rng = np.random.default_rng(1)
    tip, pivot = np.array([0.002, -0.01, -0.145]), np.array([0.05, 0.02, 0.3])
    result = pivot_calibration(_pivot_poses(rng, tip, pivot))
    assert np.allclose(result.tip, tip, atol=1e-12) and np.allclose(result.pivot, pivot, atol=1e-12)
    noisy = _pivot_poses(rng, tip, pivot, noise=3e-4)
    result = pivot_calibration(noisy)
    assert np.linalg.norm(result.tip - tip) < 5e-4 and 1e-4 < result.rms_m < 1e-3
    sks = pytest.importorskip("sksurgerycalibration.algorithms.pivot")
    offset, location, residual = sks.pivot_calibration(noisy)
    assert np.allclose(np.ravel(offset), result.tip, atol=1e-9)
    assert np.isclose(result.rms_m, residual * np.sqrt(3), rtol=1e-6)  # theirs: RMS per axis


def test_pivot_tip_covariance_matches_the_scatter_of_repeated_calibrations():
    rng = np.random.default_rng(4)
    tip, pivot = np.array([0.002, -0.01, -0.145]), np.array([0.05, 0.02, 0.3])
    results = [pivot_calibration(_pivot_poses(rng, tip, pivot, noise=3e-4)) for _ in range(300)]
    empirical = np.cov(np.array([r.tip for r in results]).T)
    predicted = np.mean([r.tip_covariance for r in results], axis=0)
    ratio = np.diag(predicted) / np.diag(empirical)
    assert np.all((ratio > 0.8) & (ratio < 1.25)), ratio


def test_pivot_without_rotation_is_refused():
    T = np.tile(np.eye(4), (10, 1, 1))
    with pytest.raises(ConfigError, match="turned only"):
        pivot_calibration(T)


def test_a_changed_process_noise_or_frame_interval_takes_effect_at_once():
    """The transition and process-noise matrices are kept between frames of one interval: a filter whose q is
    changed mid-run, over stamps k / 30 with a dropped frame, steps exactly as one built with that q from the
    same state (the covariance after the change is the oracle's, not the old q's)."""
    rng = np.random.default_rng(2)
    poses = [_pose(k / 30) for k in range(30)]
    noisy = []
    for T in poses:
        N = T.copy()
        N[:3, 3] += rng.normal(0, 2e-4, 3)
        noisy.append(N)
    f = PoseKalmanFilter()
    for k in range(10):
        f.step(noisy[k], k / 30)
    g = PoseKalmanFilter(accel_sigma_m=0.2, angular_accel_sigma_rad=2.0)
    g.kf.statePost, g.kf.errorCovPost = f.kf.statePost.copy(), f.kf.errorCovPost.copy()
    g.anchor, g.stamp, g.last_measurement, g.T = f.anchor.copy(), f.stamp, f.last_measurement, f.T.copy()
    f.q = g.q.copy()
    for k in (10, 11, 13, 14):  # frame 12 dropped: a second interval
        a, b = f.step(noisy[k], k / 30), g.step(noisy[k], k / 30)
        np.testing.assert_allclose(a.T, b.T, atol=1e-12)
        np.testing.assert_allclose(f.kf.errorCovPost, g.kf.errorCovPost, rtol=1e-9, atol=1e-18)
