"""Simulated camera: exact pinhole K on both renderers, textures, lens distortion, calibration, degradations."""

import cv2
import numpy as np
import pytest

from surgapp.session.clock import SimClock
from surgapp.devices.factory import DeviceEnv, open_device
from surgapp.errors import ConfigError
from surgapp.frames import FrameRegistry
from surgapp.sim.world import SimWorld, look_at, pose_T

# Off-centre principal point, fx != fy.
K = np.array([[612.0, 0.0, 301.7], [0.0, 571.0, 262.4], [0.0, 0.0, 1.0]])
SIZE = (640, 480)
RENDERERS = ["egl", "tiny"]


def _world_or_skip(renderer, **kw):
    try:
        return SimWorld(renderer=renderer, **kw)
    except ConfigError as e:
        pytest.skip(str(e))


def _project(points_world, T_world_cam, K, dist=None):
    T = np.linalg.inv(T_world_cam)
    rvec = cv2.Rodrigues(T[:3, :3])[0]
    return cv2.projectPoints(np.asarray(points_world, float), rvec, T[:3, 3], K, dist)[0].reshape(-1, 2)


def _match(detected, expected):
    d = np.linalg.norm(expected[:, None] - detected[None], axis=2)
    return detected[d.argmin(axis=1)] - expected


def _session(table, seed=0):
    clock = SimClock()
    frames = FrameRegistry(clock=clock)
    world = SimWorld.from_config(table, seed=seed, frames=frames, clock=clock)
    return world, DeviceEnv(frames=frames, clock=clock, seed=seed, world_factory=lambda: world)


@pytest.mark.parametrize("renderer", RENDERERS)
def test_sphere_centre_matches_project_points(renderer):
    with _world_or_skip(renderer) as w:
        T_cam = look_at([0.03, -0.05, 0.35], [0.0, 0.0, 0.0])
        centres = [[0.0, 0.0, 0.0], [0.06, 0.03, 0.01], [-0.07, -0.04, -0.02], [0.05, -0.06, 0.02]]
        for i, c in enumerate(centres):
            w.add_primitive(f"s{i}", "sphere", 0.01, pose_T(c))
        r = w.render_full(T_cam, K, SIZE)
        expected = _project(centres, T_cam, K)
        for i in range(len(centres)):
            ys, xs = np.nonzero(r.segmentation == w.body_id(f"s{i}"))
            assert len(xs) > 100
            err = np.hypot(xs.mean() - expected[i, 0], ys.mean() - expected[i, 1])
            assert err < 0.5, f"{renderer}: sphere {i} centre off by {err:.3f} px"


@pytest.mark.parametrize("renderer", RENDERERS)
def test_chessboard_texture_corners_match_project_points(renderer):
    with _world_or_skip(renderer) as w:
        T_tgt = pose_T([0.01, -0.005, 0.0], [12, -15, 5])
        w.add_textured_plane("chessboard:9x7", 0.22, T_tgt, "board")
        T_cam = pose_T([0.02, 0.0, 0.45], [180, 0, 0])
        img = w.render(T_cam, K, SIZE)
        tex = w.body("board").texture
        obj = tex.to_target(tex.meta["corners_px"], 0.22)
        expected = _project((T_tgt[:3, :3] @ obj.T).T + T_tgt[:3, 3], T_cam, K)
        g = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        ok, c = cv2.findChessboardCorners(g, (8, 6))
        assert ok
        c = cv2.cornerSubPix(g, c, (5, 5), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4))
        off = _match(c.reshape(-1, 2), expected)
        assert np.abs(off.mean(axis=0)).max() < 0.1  # no systematic offset
        assert np.sqrt((off ** 2).sum(axis=1).mean()) < (0.15 if renderer == "egl" else 0.5)


def test_aruco_marker_corners_and_id():
    with _world_or_skip("egl") as w:
        T_m = pose_T([0.0, 0.01, 0.0], [20, 10, 30])
        w.add_body("target", "m", T_m, image="aruco:DICT_4X4_50:7", marker_size=0.05)
        T_cam = look_at([0.05, -0.1, 0.3], [0, 0, 0])
        img = w.render(T_cam, K, SIZE)
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params)
        corners, ids, _ = det.detectMarkers(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
        assert ids is not None and ids.ravel().tolist() == [7]
        L = 0.05  # OpenCV's marker frame: TL (-L/2, L/2), TR, BR, BL; z out of the face == our target frame
        obj = np.array([[-L / 2, L / 2, 0], [L / 2, L / 2, 0], [L / 2, -L / 2, 0], [-L / 2, -L / 2, 0]])
        expected = _project((T_m[:3, :3] @ obj.T).T + T_m[:3, 3], T_cam, K)
        assert np.abs(corners[0].reshape(4, 2) - expected).max() < 0.5


def test_lens_distortion_matches_project_points_with_dist():
    table = {"bodies": [{"name": "cb", "kind": "target", "image": "chessboard:9x7", "square_size": 0.025,
                         "rpy": [5, -8, 3]}]}
    world, env = _session(table)
    dist = [-0.25, 0.09, 0.001, -0.0005, 0.0]
    params = {"backend": "sim", "width": 640, "height": 480, "fx": 600.0, "fy": 585.0, "cx": 330.2, "cy": 228.9,
              "dist": dist, "xyz": [0.02, -0.01, 0.36], "look_at": [0, 0, 0]}
    with world, open_device("cam", "camera", params, env) as cam:
        f = cam.grab()
        b = world.body("cb")
        obj = b.texture.to_target(b.texture.meta["corners_px"], b.size_m[0])
        T_w_cb = world.body_pose("cb")
        pts = (T_w_cb[:3, :3] @ obj.T).T + T_w_cb[:3, 3]
        T_cam = env.frames.lookup("world", "cam")
        expected = _project(pts, T_cam, cam.K_true, np.array(dist))
        undistorted_model = _project(pts, T_cam, cam.K_true)
        g = cv2.cvtColor(f.image, cv2.COLOR_BGR2GRAY)
        ok, c = cv2.findChessboardCorners(g, (8, 6))
        assert ok
        c = cv2.cornerSubPix(g, c, (5, 5), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4))
        off = _match(c.reshape(-1, 2), expected)
        assert np.sqrt((off ** 2).sum(axis=1).mean()) < 0.2
        # the distortion is really there: the pinhole-only projection is much further off
        assert np.abs(_match(c.reshape(-1, 2), undistorted_model)).max() > 10 * np.abs(off).max()


def test_simulated_calibration_is_realistic_and_seeded():
    params = {"backend": "sim", "fx": 600.0, "fy": 585.0, "cx": 330.2, "cy": 228.9,
              "dist": [-0.2, 0.05, 0, 0, 0], "calibration": "simulated", "look_at": [0, 0, 1]}
    Ks = []
    for seed in (5, 5, 6):
        world, env = _session(None, seed=seed)
        with world, open_device("cam", "camera", params, env) as cam:
            Ks.append(cam.K.copy())
            dK = np.abs(cam.K - cam.K_true)[[0, 1, 0, 1], [0, 1, 2, 2]]
            assert 0.005 < dK.max() < 5.0, f"calibration error {dK} px is not realistic"
            assert 0.15 < cam.calibration.rms_px < 0.45  # ~ sqrt(2) * 0.2 px corner noise
            assert np.abs(cam.dist[:2] - [-0.2, 0.05]).max() < 0.1
            assert not np.allclose(cam.K, cam.K_true)
            assert np.array_equal(cam.grab().K, cam.K)  # frames carry the estimate, not the truth
    assert np.array_equal(Ks[0], Ks[1])
    assert not np.array_equal(Ks[0], Ks[2])


def test_frames_are_deterministic_and_noise_has_the_configured_sigma():
    table = {"background": [0.5, 0.5, 0.5],
             "bodies": [{"name": "t", "kind": "target", "image": "skimage:ihc", "size": 0.2}]}
    params = {"backend": "sim", "width": 320, "height": 240, "xyz": [0, 0, 0.4], "rpy": [180, 0, 0],
              "noise_sigma": 4.0}
    imgs = []
    for seed in (1, 1, 2):
        world, env = _session(table, seed=seed)
        with world, open_device("cam", "camera", params, env) as cam:
            imgs.append(cam.grab().image)
            clean, _ = cam.render_clean(env.frames.lookup("world", "cam"))
    assert np.array_equal(imgs[0], imgs[1])
    assert not np.array_equal(imgs[0], imgs[2])
    diff = imgs[0].astype(float) - clean.astype(float)
    unsaturated = (clean > 20) & (clean < 235)
    assert diff[unsaturated].std() == pytest.approx(4.0, rel=0.1)


def test_camera_follows_a_moving_mount_and_advances_the_clock():
    table = {"bodies": [{"name": "arm", "kind": "primitive", "shape": "box", "size": 0.02, "xyz": [0, 0, 0.5],
                         "collision": False,
                         "motion": {"kind": "sine", "axis": [1, 0, 0], "amplitude": 0.05, "frequency": 1.0}}]}
    world, env = _session(table)
    params = {"backend": "sim", "width": 64, "height": 48, "mount": "arm", "xyz": [0, 0, 0.02], "fps": 4.0}
    with world, open_device("cam", "camera", params, env) as cam:
        stamps = [cam.grab().stamp for _ in range(3)]
        assert stamps == pytest.approx([0.0, 0.25, 0.5])
        # at t = 0.75 s the mount is at x = -0.05 (three quarters of a 1 Hz sine)
        f = cam.grab()
        assert f.stamp == pytest.approx(0.75)
        T = env.frames.lookup("world", "cam", stamp=0.75)
        np.testing.assert_allclose(T[:3, 3], [-0.05, 0, 0.52], atol=1e-9)
        assert f.frame == "cam" and f.image.shape == (48, 64, 3)


def test_endoscope_preset_and_depth_of_field():
    table = {"bodies": [
        {"name": "near", "kind": "target", "image": "skimage:ihc", "size": 0.03, "xyz": [-0.017, 0, 0.05],
         "rpy": [180, 0, 0]},
        {"name": "far", "kind": "target", "image": "skimage:ihc", "size": 0.09, "xyz": [0.05, 0, 0.15],
         "rpy": [180, 0, 0]}]}
    world, env = _session(table)
    with world, open_device("endo", "camera", {"backend": "sim", "model": "endoscope", "noise_sigma": 0.0}, env) as cam:
        assert cam.size == (800, 600) and cam.fps == 30.0
        f = cam.grab()
        clean, _ = cam.render_clean(env.frames.lookup("world", "endo"))

        # compare blur on each target's pixels: in focus (5 cm) nearly untouched, 15 cm strongly blurred
        u_near = cv2.projectPoints(np.zeros((1, 3)), np.zeros(3), np.array([-0.017, 0, 0.05]), cam.K_true,
                                   cam.dist_true)[0].ravel()
        u_far = cv2.projectPoints(np.zeros((1, 3)), np.zeros(3), np.array([0.05, 0, 0.15]), cam.K_true,
                                  cam.dist_true)[0].ravel()

        def lap(img, u):
            x, y = int(u[0]), int(u[1])
            patch = cv2.cvtColor(img[y - 40:y + 40, x - 40:x + 40], cv2.COLOR_BGR2GRAY)
            return cv2.Laplacian(patch, cv2.CV_64F).var()

        # ratios against the same render without sensor effects (vignetting only scales contrast a little)
        assert lap(f.image, u_near) / lap(clean, u_near) > 0.7
        assert lap(f.image, u_far) / lap(clean, u_far) < 0.1


@pytest.mark.parametrize("params, key", [
    ({"widht": 640}, "width"),
    ({"noise_sigma": "lots"}, "noise_sigma"),
    ({"model": "endoscop"}, "endoscope"),
    ({"calibration": "simulate"}, "calibration"),
    ({"dist": [0.1, 0.2, 0.3]}, "dist"),
    ({"rpy": [0, 0, 0], "look_at": [0, 0, 1]}, "look_at"),
])
def test_bad_camera_params_raise_config_error(params, key):
    world, env = _session(None)
    with world, pytest.raises(ConfigError, match=key):
        open_device("cam", "camera", {"backend": "sim", **params}, env)


def test_camera_on_the_panda_wrist_sees_a_marker_where_the_robot_says():
    """Mounted on a robot link: the render uses the registry pose (FK), so a marker's projected centre
    through T_world_cam = T_world_base @ fk @ T_link_camera lands where it is drawn."""
    pytest.importorskip("surgapp.sim.panda")
    table = {"bodies": [{"name": "m", "kind": "target", "image": "aruco:DICT_4X4_50:3", "marker_size": 0.06,
                         "xyz": [0.5, 0.0, 0.0]}]}
    world, env = _session(table)
    with world, open_device("arm", "robot", {"backend": "sim-panda"}, env) as arm, \
            open_device("cam", "camera", {"backend": "sim", "mount": "panda_wrist_camera", "width": 640,
                                          "height": 480}, env) as cam:
        T = arm.fk()["panda_hand"].copy()
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # hand z (the camera's viewing axis) pointing down
        T[:3, 3] = [0.45, 0.0, 0.35]
        arm.move_to_pose(T)
        f = cam.grab()
        T_world_cam = env.frames.lookup("world", "cam")
        det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50),
                                      cv2.aruco.DetectorParameters())
        corners, ids, _ = det.detectMarkers(cv2.cvtColor(f.image, cv2.COLOR_BGR2GRAY))
        assert ids is not None and ids.ravel().tolist() == [3]
        expected = _project([[0.5, 0.0, 0.0]], T_world_cam, cam.K_true)[0]
        assert np.linalg.norm(corners[0].reshape(4, 2).mean(axis=0) - expected) < 1.0
