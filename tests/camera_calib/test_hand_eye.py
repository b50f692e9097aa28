"""surgapp.vision.hand_eye against synthetic pose sets whose mount is known exactly."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp.errors import ConfigError
from surgapp.geometry import invert
from surgapp.vision.errors import pose_error
from surgapp.vision.hand_eye import HAND_EYE_METHODS, ROBOT_WORLD_METHODS, pose_spread, solve_hand_eye, spread_warning


def _T(rotvec, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def _poses(rng, n, spread_rad=0.4, single_axis=False):
    out = []
    for _ in range(n):
        rv = rng.normal(size=3) * spread_rad
        if single_axis:
            rv = np.array([0.0, 0.0, rng.normal() * spread_rad])
        out.append(_T(rv + np.array([np.pi, 0, 0]), rng.uniform([0.3, -0.2, 0.3], [0.6, 0.2, 0.6])))
    return out


@pytest.mark.parametrize("seed", [0, 5])
def test_eye_in_hand_recovers_the_mount_with_every_method(seed):
    rng = np.random.default_rng(seed)
    X = _T([0.1, -0.2, 1.5], [0.05, 0.01, 0.04])  # T_flange_camera
    T_base_board = _T([0.0, 0.0, 0.3], [0.5, 0.0, 0.0])
    hands = _poses(rng, 12)
    boards = [invert(H @ X) @ T_base_board for H in hands]  # T_camera_board
    sols = solve_hand_eye(hands, boards, setup="eye_in_hand")
    assert set(sols) == set(HAND_EYE_METHODS) | set(ROBOT_WORLD_METHODS)
    for s in sols.values():
        e = pose_error(s.T, X)
        assert e.translation_m < 1e-6 and e.rotation_rad < 1e-6, s.method
        assert s.residual_translation_m < 1e-6
    for name in ROBOT_WORLD_METHODS:
        assert pose_error(sols[name].T_other, T_base_board).translation_m < 1e-6


def test_eye_to_hand_recovers_the_fixed_camera():
    rng = np.random.default_rng(2)
    T_base_camera = _T([2.5, 0.0, 0.2], [1.0, 0.1, 0.8])
    T_hand_board = _T([0.0, 0.1, 0.0], [0.0, 0.0, 0.1])
    hands = _poses(rng, 10)
    boards = [invert(T_base_camera) @ H @ T_hand_board for H in hands]
    sols = solve_hand_eye(hands, boards, setup="eye_to_hand")
    for s in sols.values():
        assert pose_error(s.T, T_base_camera).translation_m < 1e-6, s.method
    assert pose_error(sols["li"].T_other, T_hand_board).translation_m < 1e-6


def test_noise_shows_in_the_residuals():
    rng = np.random.default_rng(1)
    X = _T([0.1, -0.2, 1.5], [0.05, 0.01, 0.04])
    hands = _poses(rng, 15)
    boards = [invert(H @ X) for H in hands]
    noisy = [B @ _T(rng.normal(size=3) * 1e-3, rng.normal(size=3) * 5e-4) for B in boards]
    s = solve_hand_eye(hands, noisy)["park"]
    assert 1e-4 < s.residual_translation_m < 5e-3
    assert pose_error(s.T, X).translation_m < 3e-3


def test_single_axis_or_small_rotations_are_degenerate():
    rng = np.random.default_rng(3)
    good = pose_spread(_poses(rng, 10))
    assert not good.degenerate and spread_warning(good) is None
    one_axis = pose_spread(_poses(rng, 10, single_axis=True))
    assert one_axis.degenerate and "degenerate" in spread_warning(one_axis)
    small = pose_spread(_poses(rng, 10, spread_rad=0.01))
    assert small.degenerate and small.max_rotation_deg < 10


def test_too_few_poses_is_bad_input():
    with pytest.raises(ConfigError, match="at least 3"):
        solve_hand_eye([np.eye(4)] * 2, [np.eye(4)] * 2)


def test_reprojection_refinement_beats_pose_residual_methods_and_recovers_the_focal():
    import cv2
    from surgapp.vision.hand_eye import refine_reprojection

    rng = np.random.default_rng(11)
    K = np.array([[600.0, 0, 320.0], [0, 598.0, 240.0], [0, 0, 1]])
    X = _T([0.02, -0.03, 0.05], [0.05, 0.0, 0.04])  # T_hand_camera
    i, j = np.meshgrid(np.arange(6), np.arange(4))
    obj = np.stack([i.ravel() * 0.03, j.ravel() * 0.03, np.zeros(i.size)], axis=1)
    T_base_board = _T([np.pi, 0, 0], [0.4, -0.07, 0.0])
    hands, imgs, boards = [], [], []
    while len(hands) < 12:
        H = _T(np.array([np.pi, 0, 0]) + rng.normal(size=3) * 0.25, [0.45, 0.0, rng.uniform(0.35, 0.5)])
        T_cb = invert(H @ X) @ T_base_board
        if T_cb[2, 3] <= 0:
            continue
        p = cv2.projectPoints(obj, cv2.Rodrigues(T_cb[:3, :3])[0], T_cb[:3, 3], K, None)[0].reshape(-1, 2)
        p = p + rng.normal(scale=0.1, size=p.shape)
        sol = cv2.solvePnP(obj, p, K, None, flags=cv2.SOLVEPNP_IPPE)
        hands.append(H), imgs.append(p)
        boards.append(_T(sol[1].ravel(), sol[2].ravel()))
    sols = solve_hand_eye(hands, boards)
    start = sols["shah"]
    K_wrong = K.copy()
    K_wrong[0, 0] *= 1.003  # a 0.3 % focal error in the camera's calibration
    K_wrong[1, 1] *= 1.003
    fixed = refine_reprojection(hands, [obj] * 12, imgs, K, np.zeros(5), start.T, start.T_other,
                                T_camera_board=boards)
    assert pose_error(fixed.T, X).translation_mm < pose_error(start.T, X).translation_mm
    assert pose_error(fixed.T, X).translation_mm < 0.3 and 0.05 < fixed.reprojection_rms_px < 0.2
    refit = refine_reprojection(hands, [obj] * 12, imgs, K_wrong, np.zeros(5), start.T, start.T_other,
                                refine_intrinsics=True)
    assert abs(refit.meta["K"][0][0] / K[0, 0] - 1) < 0.001
    assert pose_error(refit.T, X).translation_mm < 0.3
