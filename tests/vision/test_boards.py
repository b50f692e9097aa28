"""Board specs and detect_board: every kind rendered by ``spec.render``, warped into a pinhole camera at a
known pose (a homography, no OpenCV pose code), detected, and compared with the true projections."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from surgapp.errors import ConfigError
from surgapp.vision.boards import BoardSpec, parse_board, parse_boards
from surgapp.vision.calibration import CameraCalibration
from surgapp.vision.detection import detect_board
from surgapp.vision.errors import pose_error
from surgapp.vision.pnp import solve_pnp

TABLES = {
    "chessboard": {"kind": "chessboard", "cols": 9, "rows": 6, "square_length_m": 0.012},
    "charuco": {"kind": "charuco", "cols": 7, "rows": 5, "square_length_m": 0.015, "marker_length_m": 0.011,
                "dictionary": "DICT_4X4_50"},
    "charuco_legacy": {"kind": "charuco", "cols": 7, "rows": 6, "square_length_m": 0.014, "marker_length_m": 0.01,
                       "dictionary": "DICT_5X5_100", "legacy": True},
    "circles": {"kind": "circles", "cols": 4, "rows": 11, "square_length_m": 0.006, "marker_length_m": 0.004},
    "grid": {"kind": "grid", "cols": 4, "rows": 3, "marker_length_m": 0.02, "separation_m": 0.005,
             "dictionary": "DICT_4X4_50", "first_id": 10},
    "aruco": {"kind": "aruco", "marker_length_m": 0.04, "first_id": 3, "dictionary": "DICT_4X4_50"},
}
#: Corner accuracy of each detector on these exact renders (px, max over the points).
TOLERANCE_PX = {"chessboard": 0.25, "charuco": 0.25, "charuco_legacy": 0.25, "circles": 0.15, "grid": 0.2,
                "aruco": 0.15}
PX_PER_M = 4000.0


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("name", list(TABLES))
def test_detect_rendered_board_at_known_pose(synth, name, seed):
    spec = parse_board(TABLES[name], name)
    texture = spec.render(PX_PER_M)
    rng = np.random.default_rng(seed)
    T_cam_plane = synth.pose(rng, distance=0.3)
    image = synth.warp_planar(texture, texture.shape[1] / PX_PER_M, T_cam_plane, synth.K)
    calib = CameraCalibration(synth.K, np.zeros(5), synth.size)
    found = detect_board(image, spec, calib)
    assert found.found
    expected_n = {"charuco": 24, "charuco_legacy": 30, "grid": 48, "aruco": 4}.get(name, len(spec.object_points()))
    assert len(found) == expected_n
    assert np.array_equal(found.object_points, spec.object_points()[found.ids])
    T_cam_board = T_cam_plane @ spec.T_centred_board()
    truth = cv2.projectPoints(found.object_points, cv2.Rodrigues(T_cam_board[:3, :3])[0], T_cam_board[:3, 3],
                              synth.K, None)[0].reshape(-1, 2)
    err = np.linalg.norm(found.image_points - truth, axis=1)
    assert err.max() < TOLERANCE_PX[name], f"{name}: max corner error {err.max():.3f} px"
    pose = solve_pnp(found.object_points, found.image_points, synth.K, None, method="ippe")
    assert pose_error(pose.T, T_cam_board).translation_mm < 1.0


@pytest.mark.parametrize("name", list(TABLES))
def test_nothing_found_is_an_empty_observation(name):
    spec = parse_board(TABLES[name], name)
    blank = np.full((480, 640), 128, np.uint8)
    found = detect_board(blank, spec)
    assert not found.found and found.object_points.shape == (0, 3) and found.image_points.shape == (0, 2)


def test_object_points_match_opencvs_boards():
    for name in ("charuco", "charuco_legacy", "grid", "aruco"):
        spec = parse_board(TABLES[name], name)
        board = spec.cv_board()
        cv_points = np.asarray(board.getChessboardCorners() if spec.kind == "charuco" else board.getObjPoints())
        assert np.allclose(spec.object_points(), cv_points.reshape(-1, 3), atol=1e-7), name
    # The asymmetric circle grid of OpenCV's calibration sample: ((2 j + i % 2) s, i s).
    spec = parse_board(TABLES["circles"], "circles")
    s, r = spec.square_length, spec.marker_length / 2
    ref = [((2 * j + i % 2) * s + r, i * s + r, 0.0) for i in range(spec.rows) for j in range(spec.cols)]
    assert np.allclose(spec.object_points(), ref)


def test_render_scale_and_margin():
    spec = parse_board(TABLES["chessboard"], "c")
    img = spec.render(PX_PER_M)
    w, h = spec.extent
    assert img.shape == (round(h * PX_PER_M) + 2 * 48, round(w * PX_PER_M) + 2 * 48)
    assert img[48 + 5, 48 + 5] == 0 and img[2, 2] == 255  # black top-left square, white quiet zone
    with pytest.raises(ValueError, match="whole pixels"):
        parse_board(TABLES["charuco"], "c").render(1234.5)


def test_parse_board_refuses_bad_tables():
    cases = [
        ({"kind": "chesboard", "cols": 9, "rows": 6, "square_length_m": 0.02}, "chessboard"),
        ({"kind": "chessboard", "cols": 9, "rows": 6, "square_length_m": 25}, "square_length_m"),
        ({"kind": "chessboard", "cols": 9, "rows": 6, "square_length_m": float("inf")}, "square_length_m"),
        ({"kind": "chessboard", "cols": 9, "rows": 6}, "square_length_m"),
        ({"kind": "chessboard", "cols": 10 ** 8, "rows": 6, "square_length_m": 0.001}, "cols"),
        ({"kind": "charuco", "cols": 5, "rows": 7, "square_length_m": 0.02, "marker_length_m": 0.03}, "smaller"),
        ({"kind": "charuco", "cols": 5, "rows": 7, "square_length_m": 0.04, "marker_length_m": 0.02,
          "dictionary": "DICT_6X6_25O"}, "DICT_6X6_250"),
        ({"kind": "charuco", "cols": 12, "rows": 12, "square_length_m": 0.01, "marker_length_m": 0.007,
          "dictionary": "DICT_4X4_50"}, "ids"),
        ({"kind": "chessboard", "cols": 9, "rows": 6, "square_length_m": 0.02, "legacy": True}, "legacy"),
        ({"kind": "grid", "cols": 2, "rows": 2, "marker_length_m": 0.02, "separation_m": -1}, "separation_m"),
    ]
    for table, needle in cases:
        with pytest.raises(ConfigError, match=needle):
            parse_board(table, "params.board")


def test_parse_boards_for_the_markers_plugin(dictionary):
    specs = parse_boards([{"name": "a", "kind": "grid", "cols": 2, "rows": 2, "marker_length_m": 0.02,
                           "separation_m": 0.005},
                          {"name": "b", "kind": "charuco", "cols": 4, "rows": 3, "square_length_m": 0.02,
                           "marker_length_m": 0.014, "first_id": 4}], dictionary)
    assert [s.name for s in specs] == ["a", "b"] and specs[1].ids.tolist() == list(range(4, 10))
    with pytest.raises(ConfigError, match="share marker ids"):
        parse_boards([{"name": "a", "kind": "grid", "cols": 2, "rows": 2, "marker_length_m": 0.02,
                       "separation_m": 0.005},
                      {"name": "b", "kind": "grid", "cols": 2, "rows": 2, "marker_length_m": 0.02,
                       "separation_m": 0.005}], dictionary)
    with pytest.raises(ConfigError, match="kind"):
        parse_boards([{"name": "c", "kind": "chessboard", "cols": 9, "rows": 6, "square_length_m": 0.02}])


def test_table_round_trip():
    for name, table in TABLES.items():
        spec = parse_board(table, name)
        assert parse_board(spec.to_table(), name) == spec
    assert isinstance(spec, BoardSpec)


@pytest.mark.parametrize("name", ["charuco", "chessboard"])
def test_edge_refined_saddles_beat_opencvs(synth, name):
    """Chessboard corners re-fitted on the square edges: ~0.015 px on exact renders, a quarter of OpenCV's own
    (cornerSubPix inside the ChArUco detector, findChessboardCornersSB), also with sensor noise."""
    spec = parse_board(TABLES[name], name)
    texture = spec.render(PX_PER_M)
    errors = {"edges": [], "none": []}
    for seed in range(6):
        rng = np.random.default_rng(100 + seed)
        T_cam_board = (T := synth.pose(rng, distance=0.3)) @ spec.T_centred_board()
        image = synth.warp_planar(texture, texture.shape[1] / PX_PER_M, T, synth.K)
        image = np.clip(image + rng.normal(scale=2.0, size=image.shape), 0, 255).astype(np.uint8)
        for refine in errors:
            found = detect_board(image, spec, refine=refine)
            truth = cv2.projectPoints(found.object_points, cv2.Rodrigues(T_cam_board[:3, :3])[0], T_cam_board[:3, 3],
                                      synth.K, None)[0].reshape(-1, 2)
            errors[refine].extend(np.linalg.norm(found.image_points - truth, axis=1))
    edges, plain = np.mean(errors["edges"]), np.mean(errors["none"])
    assert edges < 0.03 and edges < 0.4 * plain, (edges, plain)
    assert np.percentile(errors["edges"], 90) < 0.06


def test_edge_refined_charuco_through_lens_distortion(synth):
    """A ChArUco board the simulation renders through true barrel distortion, off axis: with the calibration
    the lines are straightened first; corners within 0.06 px of the true projections on average."""
    dist = np.array([-0.25, 0.08, 0.0005, -0.0008, 0.0])
    spec = parse_board({"kind": "charuco", "cols": 7, "rows": 5, "square_length_m": 0.02, "marker_length_m": 0.014,
                        "dictionary": "DICT_4X4_50"}, "b")
    world, cam = _sim_board_camera("charuco:7x5:DICT_4X4_50", 0.02, dist)
    errors = {"edges": [], "none": []}
    try:
        for seed in range(4):
            T = synth.pose(np.random.default_rng(seed), distance=0.35)
            T[:2, 3] += [0.03, -0.02]
            world.set_body_pose("tag", T)
            frame = cam.grab()
            T_cam_board = T @ spec.T_centred_board()
            for refine in errors:
                found = detect_board(frame.image, spec, cam.calibration, refine=refine)
                truth = cv2.projectPoints(found.object_points, cv2.Rodrigues(T_cam_board[:3, :3])[0],
                                          T_cam_board[:3, 3], cam.K_true, cam.dist_true)[0].reshape(-1, 2)
                errors[refine].extend(np.linalg.norm(found.image_points - truth, axis=1))
    finally:
        cam.close()
        world.close()
    assert np.mean(errors["edges"]) < 0.06 and np.mean(errors["edges"]) < 0.75 * np.mean(errors["none"])


def _sim_board_camera(image: str, square: float, dist: np.ndarray):
    """A pybullet world holding one board target, seen by a sim camera at the origin (OpenCV axes)."""
    from surgapp.devices.factory import DeviceEnv
    from surgapp.frames import FrameRegistry
    from surgapp.session.clock import SimClock
    from surgapp.sim.camera import open_sim_camera
    from surgapp.sim.world import SimWorld

    clock = SimClock()
    frames = FrameRegistry(clock=clock)
    world = SimWorld.from_config({"background": [0.4, 0.4, 0.4], "bodies": [
        {"name": "tag", "kind": "target", "image": image, "square_size": square}]}, seed=0, frames=frames, clock=clock)
    env = DeviceEnv(frames=frames, clock=clock, world_factory=lambda: world)
    K = [[615.0, 0.0, 330.2], [0.0, 603.5, 231.8], [0.0, 0.0, 1.0]]
    cam = open_sim_camera("camera", {"width": 640, "height": 480, "K": K, "xyz": [0, 0, 0], "rpy": [0, 0, 0],
                                     "calibration": "truth", "noise_sigma": 0.0, "dist": list(dist)}, env)
    return world, cam.open()


@pytest.mark.parametrize("condition", ["tilt60", "blur", "uneven_light", "far"])
@pytest.mark.parametrize("name", ["charuco", "chessboard"])
def test_edge_refinement_holds_up_on_harder_images(synth, name, condition):
    """What real photos have and exact renders lack: a board at 60 degrees, defocus blur, light falling
    off across the image, small squares at 0.6 m.  The refined corners are no worse than OpenCV's."""
    from scipy.spatial.transform import Rotation

    spec = parse_board(TABLES[name], name)
    texture = spec.render(PX_PER_M)
    errors = {"edges": [], "none": []}
    for seed in range(4):
        rng = np.random.default_rng(200 + seed)
        axis = np.array([*rng.normal(size=2), 0.0])
        tilt = np.radians(60 if condition == "tilt60" else 30)
        T = np.eye(4)
        T[:3, :3] = (Rotation.from_rotvec(tilt * axis / np.linalg.norm(axis)) *
                     Rotation.from_euler("x", 180, degrees=True)).as_matrix()
        T[:3, 3] = [rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 0.6 if condition == "far" else 0.3]
        image = synth.warp_planar(texture, texture.shape[1] / PX_PER_M, T, synth.K).astype(np.float64)
        if condition == "blur":
            image = cv2.GaussianBlur(image, (0, 0), 1.5)
        if condition == "uneven_light":
            image *= np.linspace(0.35, 1.0, image.shape[1])[None, :, None]
        image = np.clip(image + rng.normal(scale=2.0, size=image.shape), 0, 255).astype(np.uint8)
        T_cam_board = T @ spec.T_centred_board()
        for refine in errors:
            found = detect_board(image, spec, refine=refine)
            if found.found:
                truth = cv2.projectPoints(found.object_points, cv2.Rodrigues(T_cam_board[:3, :3])[0],
                                          T_cam_board[:3, 3], synth.K, None)[0].reshape(-1, 2)
                errors[refine].extend(np.linalg.norm(found.image_points - truth, axis=1))
    assert len(errors["edges"]) == len(errors["none"]) > 0
    assert np.mean(errors["edges"]) <= np.mean(errors["none"]) + 1e-9, errors


def test_fast_chessboard_detection(synth):
    """``fast`` (live previews): the classic detector alone with its quick rejection; same corners."""
    spec = parse_board(TABLES["chessboard"], "chessboard")
    texture = spec.render(PX_PER_M)
    image = synth.warp_planar(texture, texture.shape[1] / PX_PER_M, synth.pose(np.random.default_rng(9)), synth.K)
    fast, full = detect_board(image, spec, fast=True), detect_board(image, spec)
    assert fast.found and np.array_equal(fast.image_points, full.image_points)
    assert not detect_board(np.full((480, 640), 128, np.uint8), spec, fast=True).found
