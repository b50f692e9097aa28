"""The tip covariance's two gradings (``evaluation.tip_uncertainty``) on captures whose errors are drawn from
known models: the pose's error (graded after alignment against the pose's covariance) and a tip-calibration
error fixed in the pen frame, which turns with the pen (graded unaligned against the full covariance)."""

import numpy as np
from scipy.spatial.transform import Rotation

from surgapp_dodecapen import evaluation

TIP = np.array([0.0, -0.12, -0.09])


def _captures(rng, tip_error_pen, pose_sigma_m=0.0002, tip_cal_sigma_m=0.0003, n=12, frames=40,
              capture_offset_m=0.0):
    """Captures of ``frames`` poses each; with ``capture_offset_m`` every capture's estimates are also moved by
    one rigid error of its own (a translation of that size, a turn of 1 deg: what a camera calibration's error
    does to a capture), which the aligned grading must remove."""
    captures = []
    C_pose = pose_sigma_m ** 2 * np.eye(3)
    for c in range(n):
        cap = evaluation.Capture(0.3, c)
        R0 = Rotation.random(random_state=int(rng.integers(2**31)))
        D = np.eye(4)
        if capture_offset_m:
            D[:3, :3] = Rotation.from_rotvec(np.radians(1.0) * Rotation.random(
                random_state=int(rng.integers(2**31))).apply([1.0, 0, 0])).as_matrix()
            D[:3, 3] = capture_offset_m * rng.normal(size=3) / np.sqrt(3)
        for k in range(frames):
            T = np.eye(4)
            T[:3, :3] = (Rotation.from_rotvec([0, 0.05 * k, 0.02 * k]) * R0).as_matrix()
            T[:3, 3] = [0.0, 0.0, 0.3]
            model_tip = T[:3, :3] @ TIP + T[:3, 3]
            true_tip = model_tip - T[:3, :3] @ tip_error_pen  # the calibrated tip is off by tip_error_pen
            est = model_tip + rng.normal(0, pose_sigma_m, 3)  # the pose's error, at the tip
            C_full = C_pose + tip_cal_sigma_m ** 2 * np.eye(3)
            est = D[:3, :3] @ est + D[:3, 3]
            cap.add(D @ T, T, 1.0, evaluation.TipSample(est, C_full, true_tip, D[:3, :3] @ C_pose @ D[:3, :3].T,
                                                         model_tip))
        captures.append(cap)
    return captures


def test_each_error_is_graded_against_the_covariance_that_models_it():
    rng = np.random.default_rng(3)
    within_pose, within_full = [], []
    for trial in range(40):  # the tip calibration's error is one draw per calibration: many calibrations
        tip_error = rng.normal(0, 0.0003, 3)
        u = evaluation.tip_uncertainty(_captures(rng, tip_error, n=2, frames=20))
        within_pose.append(u["pose_aligned_within_1_sigma_pct"])
        within_full.append(u["full_unaligned_within_1_sigma_pct"])
    assert abs(np.mean(within_pose) - 68.3) < 4, np.mean(within_pose)
    assert abs(np.mean(within_full) - 68.3) < 6, np.mean(within_full)


def test_an_unmodelled_tip_error_shows_in_the_full_grading_only():
    rng = np.random.default_rng(4)
    u = evaluation.tip_uncertainty(_captures(rng, np.array([0.002, 0.0, 0.0])))  # 2 mm: 7 x its sigma
    assert abs(u["pose_aligned_within_1_sigma_pct"] - 68.3) < 6
    assert u["full_unaligned_within_3_sigma_pct"] < 80


def test_the_aligned_grading_removes_an_error_constant_over_a_capture():
    """Each capture's estimates moved by its own rigid 3 mm / 1 deg error: the aligned grading (Umeyama per
    capture) still finds the pose's own scatter at its covariance; the same captures unaligned are far off."""
    rng = np.random.default_rng(5)
    u = evaluation.tip_uncertainty(_captures(rng, np.zeros(3), capture_offset_m=0.003, tip_cal_sigma_m=0.0))
    assert abs(u["pose_aligned_within_1_sigma_pct"] - 68.3) < 6
    assert u["full_unaligned_within_3_sigma_pct"] < 50
