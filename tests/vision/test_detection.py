"""Marker and board pose accuracy against independent ground truth: a warped image and the pybullet simulation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from surgapp.session.clock import SimClock
from surgapp.devices.factory import DeviceEnv
from surgapp.frames import FrameRegistry
from surgapp.geometry import rotation_error_deg, translation_error
from surgapp.vision import detection
from surgapp.vision.boards import BoardSpec

L = 0.05  # marker side (m)


def _solve_single(image, K, marker_id, length=L, refine="edges", dist=np.zeros(5)):
    det = detection.make_detector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), refine)
    corners, ids, _ = detection.detect(det, cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), edges=refine == "edges",
                                       K=K, dist=dist)
    assert ids.tolist() == [marker_id], f"expected only marker {marker_id}, detected {ids.tolist()}"
    pose = detection.marker_pose(ids[0], corners[0], length, K, dist)
    assert pose is not None
    return pose


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_ippe_square_on_warped_image_matches_truth(synth, dictionary, seed):
    """An image made by a homography (no OpenCV pose code involved) at 0.3 m: < 1 mm and < 0.5 deg."""
    rng = np.random.default_rng(seed)
    T_true = synth.pose(rng, distance=0.3)
    tex, ratio = synth.marker_texture(dictionary, 7)
    image = synth.warp_planar(tex, L * ratio, T_true, synth.K)
    pose = _solve_single(image, synth.K, 7)
    assert 1000 * translation_error(pose.T, T_true) < 1.0
    assert rotation_error_deg(pose.T, T_true) < 0.5
    assert pose.reprojection_px < 0.5


def _sim_world(marker_size: float, K: np.ndarray, size=(640, 480), image="aruco:DICT_4X4_50:5", renderer="auto",
               dist=(0.0, 0.0, 0.0, 0.0, 0.0)):
    from surgapp.sim.camera import open_sim_camera
    from surgapp.sim.world import SimWorld
    clock = SimClock()
    frames = FrameRegistry(clock=clock)
    table = {"background": [0.4, 0.4, 0.4], "renderer": renderer,
             "bodies": [{"name": "tag", "kind": "target", "image": image,
                         ("square_size" if image.startswith("charuco") else "marker_size"): marker_size}]}
    world = SimWorld.from_config(table, seed=0, frames=frames, clock=clock)
    env = DeviceEnv(frames=frames, clock=clock, world_factory=lambda: world)
    cam = open_sim_camera("camera", {"width": size[0], "height": size[1], "K": K.tolist(), "xyz": [0, 0, 0],
                                     "rpy": [0, 0, 0], "calibration": "truth", "noise_sigma": 0.0,
                                     "dist": list(dist)}, env)
    return world, frames, cam.open()


K_SIM = np.array([[615.0, 0.0, 330.2], [0.0, 603.5, 231.8], [0.0, 0.0, 1.0]])  # off-centre, fx != fy


def _check_sim_marker(synth, seeds, renderer):
    world, frames, cam = _sim_world(L, K_SIM, renderer=renderer)
    try:
        for seed in seeds:
            T_true = synth.pose(np.random.default_rng(seed), distance=0.3)
            world.set_body_pose("tag", T_true)  # the camera sits at the world origin, OpenCV axes
            frame = cam.grab()
            np.testing.assert_allclose(frames.lookup("camera", "tag", stamp=frame.stamp), T_true, atol=1e-9)
            pose = _solve_single(frame.image, frame.K, 5)
            assert 1000 * translation_error(pose.T, T_true) < 1.0, f"seed {seed}"
            assert rotation_error_deg(pose.T, T_true) < 0.5, f"seed {seed}"
    finally:
        cam.close()
        world.close()


SIM_SEEDS = (10, 11, 12, 13, 14, 15)


def test_ippe_square_on_simulated_render_matches_truth_tiny(synth):
    """The issue's check: a marker placed by the simulation at 0.3 m, rendered with an off-centre K, no noise.

    Edges must not be clipped to white: a saturated ramp moves a black/white edge ~0.3 px into the black
    (seen with an earlier EGL gain: markers 0.5 % small, 1.1-1.9 mm too far at 0.3 m).
    """
    _check_sim_marker(synth, SIM_SEEDS, "tiny")


def test_ippe_square_on_simulated_render_matches_truth(synth):
    """The same with the world's default renderer (EGL where its plugin loads)."""
    _check_sim_marker(synth, SIM_SEEDS, "auto")


def test_marker_pose_through_real_lens_distortion(synth):
    """The sim applies true barrel distortion to the image; edges are straightened before the line fits."""
    dist = np.array([-0.25, 0.08, 0.0005, -0.0008, 0.0])
    world, frames, cam = _sim_world(L, K_SIM, dist=dist)
    try:
        for seed in (30, 31, 32):
            T_true = synth.pose(np.random.default_rng(seed), distance=0.3)
            T_true[:2, 3] = [0.07, -0.05]  # off axis, where the distortion is strong
            world.set_body_pose("tag", T_true)
            frame = cam.grab()
            np.testing.assert_allclose(frame.dist, dist)
            pose = _solve_single(frame.image, frame.K, 5, dist=frame.dist)
            rvec, _ = cv2.Rodrigues(T_true[:3, :3])
            true_px, _ = cv2.projectPoints(detection.marker_object_points(L), rvec, T_true[:3, 3], frame.K, dist)
            assert np.linalg.norm(pose.corners - true_px.reshape(4, 2), axis=1).mean() < 0.1, f"seed {seed}"
            assert 1000 * translation_error(pose.T, T_true) < 1.0, f"seed {seed}"
            # The resampled (distorted) image costs a few hundredths of a pixel, which a single 5 cm
            # marker's tilt amplifies: 1 degree here, against 0.5 without distortion.
            assert rotation_error_deg(pose.T, T_true) < 1.0, f"seed {seed}"
    finally:
        cam.close()
        world.close()


def test_charuco_board_pose_on_simulated_render_matches_truth(synth):
    """The board frame (OpenCV: top-left, y down, z in) maps to the target frame by T_centred_board."""
    spec = BoardSpec("b", "charuco", cols=5, rows=4, marker_length=0.7 * 0.025, square_length=0.025)
    world, frames, cam = _sim_world(0.025, K_SIM, image="charuco:5x4:DICT_4X4_50")
    try:
        d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
        board = spec.make(d)
        det = detection.make_detector(d)
        for seed in (20, 21, 22):
            T_target = synth.pose(np.random.default_rng(seed), distance=0.32, max_tilt_deg=30)
            world.set_body_pose("tag", T_target)
            frame = cam.grab()
            gray = cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY)
            corners, ids, _ = detection.detect(det, gray, edges=True)
            found = detection.board_pose("b", board, corners, ids, frame.K, frame.dist, gray,
                                         cv2.aruco.CharucoDetector(board))
            assert found is not None and len(found.object_points) >= 10
            T_true = T_target @ spec.T_centred_board()
            assert 1000 * translation_error(found.T, T_true) < 1.0
            assert rotation_error_deg(found.T, T_true) < 0.3
            assert found.reprojection_px < 0.3
    finally:
        cam.close()
        world.close()


def test_grid_board_pose_on_warped_image(synth, dictionary):
    """A 3x2 grid board rendered by homography from OpenCV's own board image."""
    spec = BoardSpec("g", "grid", cols=3, rows=2, marker_length=0.03, separation=0.01, first_id=10)
    board = spec.make(dictionary)
    w, h = spec.extent
    px_per_m = 8000
    margin = 40
    tex = board.generateImage((int(round(w * px_per_m)) + 2 * margin, int(round(h * px_per_m)) + 2 * margin),
                              marginSize=margin)
    width_m = tex.shape[1] / px_per_m
    rng = np.random.default_rng(5)
    T_target = synth.pose(rng, distance=0.3, max_tilt_deg=30)
    image = synth.warp_planar(tex, width_m, T_target, synth.K)
    corners, ids, _ = detection.detect(detection.make_detector(dictionary), cv2.cvtColor(image, cv2.COLOR_BGR2GRAY),
                                       edges=True)
    assert sorted(ids.tolist()) == list(range(10, 16))
    found = detection.board_pose("g", board, corners, ids, synth.K, np.zeros(5))
    T_true = T_target @ spec.T_centred_board()
    assert 1000 * translation_error(found.T, T_true) < 1.0
    assert rotation_error_deg(found.T, T_true) < 0.3


def test_side_lengths_on_plane_closed_form(synth):
    """A square of known side projected with distortion is measured back on its plane exactly."""
    K = synth.K
    dist = np.array([-0.1, 0.03, 0.001, -0.0005, 0.0])
    T = synth.pose(np.random.default_rng(3), distance=0.4)
    corners3 = detection.marker_object_points(0.037)
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    img, _ = cv2.projectPoints(corners3, rvec, T[:3, 3], K, dist)
    sides = detection.side_lengths_on_plane(img.reshape(4, 2), T, K, dist)
    np.testing.assert_allclose(sides, 0.037, rtol=1e-5)


def test_planar_ambiguity_is_reported(synth, dictionary):
    """Both IPPE solutions come back; a small, far, nearly frontal marker is ambiguous, a tilted near one is not."""
    tex, ratio = synth.marker_texture(dictionary, 3)
    near = synth.pose(np.random.default_rng(0), distance=0.25, max_tilt_deg=0)
    near[:3, :3] = near[:3, :3] @ cv2.Rodrigues(np.array([0.0, np.radians(40), 0.0]))[0]
    clear = _solve_single(synth.warp_planar(tex, 0.05 * ratio, near, synth.K), synth.K, 3)
    assert clear.T_alternative is not None and clear.ambiguity < 0.2
    assert rotation_error_deg(clear.T, near) < 0.5
    far = np.eye(4)
    far[:3, :3] = cv2.Rodrigues(np.array([np.pi, 0.0, 0.0]))[0] @ cv2.Rodrigues(np.array([0.0, np.radians(4), 0.0]))[0]
    far[:3, 3] = [0.0, 0.0, 1.2]
    image = synth.warp_planar(tex, 0.02 * ratio, far, synth.K)
    vague = _solve_single(image, synth.K, 3, length=0.02)
    assert vague.ambiguity > 0.3  # the two solutions explain the image about equally well
    assert rotation_error_deg(vague.T, vague.T_alternative) > 2.0


def test_frame_detector_picks_single_markers_and_board_markers_apart(synth, dictionary):
    """ids = (...) selects single markers; without it, ids that belong to a board are not single markers."""
    tex7, ratio = synth.marker_texture(dictionary, 7)
    tex9, _ = synth.marker_texture(dictionary, 9)
    T7, T9 = np.eye(4), np.eye(4)
    T7[:3, :3] = T9[:3, :3] = cv2.Rodrigues(np.array([np.pi, 0.0, 0.0]))[0]
    T7[:3, 3], T9[:3, 3] = [-0.05, 0.0, 0.3], [0.05, 0.0, 0.3]
    a = synth.warp_planar(tex7, L * ratio, T7, synth.K)
    b = synth.warp_planar(tex9, L * ratio, T9, synth.K)
    image = np.where(b != 110, b, a).astype(np.uint8)
    only7 = detection.FrameDetector(dictionary, L, ids=(7,))(image, synth.K, np.zeros(5))
    assert sorted(only7.ids.tolist()) == [7, 9] and [p.id for p in only7.markers] == [7]
    grid = BoardSpec("g", "grid", cols=2, rows=2, marker_length=L, separation=0.01, first_id=8)  # ids 8..11
    with_board = detection.FrameDetector(dictionary, L, (grid,))(image, synth.K, np.zeros(5))
    assert [p.id for p in with_board.markers] == [7]
    assert dict(with_board.poses()).keys() == {"marker_7"}  # one board marker: 4 < 6 points, no pose
    both = detection.FrameDetector(dictionary, L)(image, synth.K, np.zeros(5))
    poses = dict(both.poses())
    assert poses.keys() == {"marker_7", "marker_9"}
    assert 1000 * translation_error(poses["marker_9"], T9) < 1.0


@pytest.mark.parametrize("tilt_deg", [0.0, 45.0, 72.0])
def test_a_chessboard_grid_with_a_misplaced_or_merged_corner_is_no_view(tilt_deg):
    """Real views (perspective to 72 deg, a wide lens's distortion) pass the grid check; one corner moved off the
    grid by half a spacing, or merged into its neighbour, fails it (such a view would give a wrong correspondence)."""
    from scipy.spatial.transform import Rotation
    K = np.array([[540.0, 0, 320], [0, 540.0, 240], [0, 0, 1]])
    dist = np.array([-0.3, 0.12, 0.0, 0.0, -0.02])
    i, j = np.meshgrid(np.arange(1, 10), np.arange(1, 7))
    obj = np.stack([i.ravel() * 0.025, j.ravel() * 0.025, np.zeros(54)], axis=1)
    R = Rotation.from_euler("xz", [tilt_deg, 20], degrees=True).as_matrix()
    t = np.array([0.02, -0.01, 0.35]) - R @ obj.mean(axis=0)
    img = cv2.projectPoints(obj, cv2.Rodrigues(R)[0], t, K, dist)[0].reshape(-1, 2)
    assert detection._grid_is_regular(img, (9, 6))
    spacing = np.linalg.norm(img[1] - img[0])
    for k in (0, 13, 53):
        moved = img.copy()
        moved[k] += 0.5 * spacing * np.array([0.6, 0.8])
        assert not detection._grid_is_regular(moved, (9, 6)), k
    merged = img.copy()
    merged[22] = merged[23]
    assert not detection._grid_is_regular(merged, (9, 6))


def test_an_sb_grid_shifted_onto_the_boards_edge_is_no_view():
    """The squares around a chessboard's true corners alternate; a grid shifted by one row, its last row on the
    board's edge against the white margin (what findChessboardCornersSB returned for boards partly out of view),
    does not."""
    from surgapp.vision.boards import parse_board
    spec = parse_board({"kind": "chessboard", "cols": 9, "rows": 6, "square_length_m": 0.025}, "b")
    px_per_m = 4000.0
    tex = spec.render(px_per_m)
    m = (tex.shape[1] - spec.extent[0] * px_per_m) / 2
    A = np.array([[1 / px_per_m, 0, (0.5 - m) / px_per_m], [0, 1 / px_per_m, (0.5 - m) / px_per_m], [0, 0, 1]])
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.3, -0.2, 0.1]))[0]
    t = np.array([0.0, 0.0, 0.45]) - R @ np.array([*spec.extent, 0]) / 2
    H = K @ np.column_stack([R[:, 0], R[:, 1], t]) @ A
    img = cv2.warpPerspective(tex, H, (640, 480), flags=cv2.INTER_LINEAR, borderValue=120)
    true = cv2.projectPoints(spec.object_points(), cv2.Rodrigues(R)[0], t, K, None)[0].reshape(6, 9, 2)
    assert detection._squares_alternate(img, true.reshape(-1, 2), (9, 6))
    shifted = np.concatenate([true[1:], 2 * true[-1:] - true[-2:-1]])  # rows 2-6 and one on the board's edge
    assert not detection._squares_alternate(img, shifted.reshape(-1, 2), (9, 6))
