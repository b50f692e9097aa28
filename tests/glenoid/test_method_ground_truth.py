"""ArUco grid ground truth recovers a known pose from a closed-form render of its own print."""

import cv2
import numpy as np
import pytest

from surgapp.geometry import make_T
from surgapp_glenoid.accuracy import pose_errors
from surgapp_glenoid.ground_truth import GridGroundTruth, GroundTruthError

PX_PER_M = 4000.0
MARGIN_M = 0.01


def _render_board(grid, T_cam_board, synth):
    img = grid.generate_image(PX_PER_M, margin_m=MARGIN_M)
    # texture pixel (u, v) -> board point, as generate_image documents
    A = np.array([[1 / PX_PER_M, 0, 0.5 / PX_PER_M - MARGIN_M], [0, 1 / PX_PER_M, 0.5 / PX_PER_M - MARGIN_M],
                  [0, 0, 1.0]])
    H = synth.K @ np.column_stack([T_cam_board[:3, 0], T_cam_board[:3, 1], T_cam_board[:3, 3]]) @ A
    return cv2.warpPerspective(img, H, synth.size, flags=cv2.INTER_AREA, borderValue=200)


@pytest.fixture(scope="module")
def grid():
    board_size = (5 * 0.03 + 4 * 0.01,) * 2
    T_board_target = GridGroundTruth.centred_target(board_size, (0.12, 0.12), lift_m=0.001)
    return GridGroundTruth("DICT_4X4_50", 5, 5, 0.03, 0.01, T_board_target)


@pytest.mark.parametrize("tilt,yaw", [(0.0, 0.0), (15.0, -10.0), (-25.0, 20.0)])
def test_grid_recovers_known_pose(grid, synth, tilt, yaw):
    w, h = grid.size_m
    T_cam_board = synth.look_at(0.45, tilt, yaw, (w / 2, h / 2, 0.0))
    pose = grid.estimate(_render_board(grid, T_cam_board, synth), synth.K, np.zeros(5))
    assert pose.n_markers == 25 and pose.residual_px < 0.5
    rot, trans = pose_errors(pose.T_cam_board, T_cam_board)
    assert rot < 0.2 and trans < 0.5
    np.testing.assert_allclose(pose.T_cam_target, pose.T_cam_board @ grid.T_board_target)
    np.testing.assert_allclose(grid.T_board_target[:3, 3], [0.035, 0.035, -0.001])


def test_partly_hidden_grid_still_works(grid, synth):
    w, h = grid.size_m
    T_cam_board = synth.look_at(0.45, 10, 5, (w / 2, h / 2, 0.0))
    image = _render_board(grid, T_cam_board, synth)
    # cover the centre of the board, as the target image does
    centre = synth.K @ T_cam_board[:3, 3]
    u, v = (centre[:2] / centre[2]).astype(int)
    cv2.rectangle(image, (u - 90, v - 90), (u + 90, v + 90), 120, -1)
    pose = grid.estimate(image, synth.K, None)
    assert 2 <= pose.n_markers < 25
    rot, trans = pose_errors(pose.T_cam_board, T_cam_board)
    assert rot < 0.5 and trans < 1.0


def test_grid_not_seen_is_a_clear_error(grid, synth):
    with pytest.raises(GroundTruthError, match="found 0 of its markers, need >= 2"):
        grid.estimate(np.full((480, 640), 128, np.uint8), synth.K, None)


def test_bad_grid_arguments():
    with pytest.raises(GroundTruthError, match="unknown ArUco dictionary"):
        GridGroundTruth("DICT_9X9_1")
    with pytest.raises(GroundTruthError, match="too small"):
        GridGroundTruth().generate_image(10.0)
    with pytest.raises(ValueError):
        GridGroundTruth(T_board_target=make_T(2 * np.eye(3), [0, 0, 0]))
