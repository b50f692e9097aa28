"""ArUco grid ground truth recovers a known pose from a closed-form render of its own print."""

import cv2
import numpy as np
import pytest

from surgapp.geometry import make_T
from surgapp_glenoid.accuracy import pose_errors
from surgapp.geometry import compose, invert
from surgapp_glenoid.ground_truth import GridGroundTruth, GroundTruthError, Sighting, register_board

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


def _strip_view(grid, synth, T_cam_board, rng, side):
    """The board rendered, then all but its first marker row (``side`` "row") or column ("col") hidden (the
    wound's edge and the target leaving one strip of markers), with sensor noise."""
    image = _render_board(grid, T_cam_board, synth)
    e = grid.marker_len_m + grid.sep_m / 2
    corners = np.array([[-0.05, e, 0], [1, e, 0], [1, 1, 0], [-0.05, 1, 0]])  # board plane beyond the first row
    if side == "col":
        corners = corners[:, [1, 0, 2]]
    cam = corners @ T_cam_board[:3, :3].T + T_cam_board[:3, 3]
    uv = cam @ synth.K.T
    cv2.fillConvexPoly(image, np.round(uv[:, :2] / uv[:, 2:]).astype(np.int32), 120)
    image = np.clip(image + rng.normal(0, 3.0, image.shape), 0, 255).astype(np.uint8)
    return image


def test_registration_from_many_strips_beats_one_strip_and_meets_the_ground_truth_limits(grid, synth):
    """Seen as one strip of markers per view, a single view's grid pose is off by about a millimetre and a degree
    at the target; the board registered from such views of two strips (the cameras' poses known, as the robot
    reports them) is within 0.5 mm / 0.2 deg: closed-form renders, the pose they were rendered from as oracle."""
    rng = np.random.default_rng(3)
    w, h = grid.size_m
    T_world_board = make_T(cv2.Rodrigues(np.array([0.05, -0.03, 0.4]))[0], [0.5, 0.02, 0.01])
    sightings, single = [], []
    for distance, tilt, yaw, side in [(0.35, -10, -10, "row"), (0.35, 10, 0, "col"), (0.45, 0, 10, "row"),
                                      (0.6, -10, 10, "col"), (0.6, 5, -10, "row"), (0.45, 10, 10, "col")]:
        T_cam_board = synth.look_at(distance, tilt, yaw, (w / 2, h / 2, 0.0))
        image = _strip_view(grid, synth, T_cam_board, rng, side)
        obj, img, ids = grid.sighting(image)
        assert set(int(i) for i in ids) <= set(range(5) if side == "row" else range(0, 25, 5))  # one strip seen
        T_world_cam = compose(T_world_board, invert(T_cam_board))
        sightings.append(Sighting(T_world_cam, obj, img))
        single.append(pose_errors(grid.estimate(image, synth.K, None).T_cam_target, T_cam_board @ grid.T_board_target))
    reg = register_board(sightings, synth.K, None, n_views=len(sightings))
    rot, trans = pose_errors(reg.T_world_board, T_world_board)
    assert rot < 0.2 and trans < 0.5 and reg.rms_px < 1.0 and reg.n_frames == 6
    T_cam_target = compose(invert(sightings[0].T_world_cam), reg.T_world_board, grid.T_board_target)
    T_true = compose(invert(sightings[0].T_world_cam), T_world_board, grid.T_board_target)
    assert pose_errors(T_cam_target, T_true)[1] < 0.5
    assert max(t for _, t in single) > 3 * trans  # one strip alone is measurably worse


def test_registration_without_any_sighting_is_a_clear_error(synth):
    with pytest.raises(GroundTruthError, match="not seen .* in any registration view"):
        register_board([], synth.K, None)


def _registration_error(grid, synth, K_pipeline, rolls_deg):
    """The board registered from the 9 views of a 3 x 3 layer 0.4 m away (+-5 deg, as the tiny run's), each at
    every roll in ``rolls_deg``, rendered with the true K and fitted with ``K_pipeline``: its error (deg, mm)."""
    from scipy.spatial.transform import Rotation
    w, h = grid.size_m
    T_world_board = make_T(np.eye(3), [0.5, 0.0, 0.0])
    sightings = []
    for tilt in (-5, 0, 5):
        for yaw in (-5, 0, 5):
            for roll in rolls_deg:
                R_roll = make_T(Rotation.from_euler("z", roll, degrees=True).as_matrix(), np.zeros(3))
                T_cam_board = compose(invert(R_roll), synth.look_at(0.4, tilt, yaw, (w / 2, h / 2, 0.0)))
                obj, img, _ = grid.sighting(_render_board(grid, T_cam_board, synth))
                sightings.append(Sighting(compose(T_world_board, invert(T_cam_board)), obj, img))
    reg = register_board(sightings, K_pipeline, None, n_views=len(sightings))
    return pose_errors(reg.T_world_board, T_world_board)


def test_registration_at_two_camera_rolls_cancels_the_calibrations_principal_point_error(grid, synth):
    """A calibration whose principal point is 1.8 px off tilts every view's line of sight the same way in the
    camera: views that all hold the camera the same way shift the fitted board by ~distance x angle (1.2 mm at
    0.4 m); the product's rolled views (protocol.REGISTRATION_ROLLS_DEG) tilt it the opposite way and cancel it."""
    from surgapp_glenoid.protocol import REGISTRATION_ROLLS_DEG
    K_pipeline = synth.K.copy()
    K_pipeline[0, 2] += 1.5
    K_pipeline[1, 2] -= 1.0
    _, unrolled = _registration_error(grid, synth, K_pipeline, (0.0,))
    _, rolled = _registration_error(grid, synth, K_pipeline, REGISTRATION_ROLLS_DEG)
    assert unrolled > 0.8  # ~0.4 m x 1.8 px / 615 px
    assert rolled < 0.3 and rolled < unrolled / 4
