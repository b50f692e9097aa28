"""The simulated pen: rendered markers are detected with the right ids where the true geometry projects."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp.errors import ConfigError
from surgapp.sim.world import SimWorld, look_at
from surgapp.vision.detection import detect, make_detector

K = np.array([[900.0, 0, 319.5], [0, 900.0, 239.5], [0, 0, 1]])


def test_rendered_markers_match_the_true_geometry():
    with SimWorld.from_config({"renderer": "auto", "bodies": [{"name": "pen", "kind": "pen"}]}, seed=4) as w:
        g = w.body("pen").meta["pen"]
        assert len(g.ids) == 11 and g.corners.shape == (11, 4, 3)
        T_world_cam = look_at([0, -0.2, 0], [0, 0, 0])
        det = make_detector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), "edges")
        errors, seen = [], set()
        for k in range(3):
            T = np.eye(4)
            T[:3, :3] = Rotation.random(random_state=k).as_matrix()
            w.set_body_pose("pen", T)
            gray = cv2.cvtColor(w.render(T_world_cam, K, (640, 480)), cv2.COLOR_BGR2GRAY)
            corners, ids, _ = detect(det, gray, edges=True)
            T_cam_body = np.linalg.inv(T_world_cam) @ T
            for c, m in zip(corners, ids):
                P = g.corners[g.ids.index(m)] @ T_cam_body[:3, :3].T + T_cam_body[:3, 3]
                px = P @ K.T
                errors.append(np.linalg.norm(c - px[:, :2] / px[:, 2:], axis=1).max())
                seen.add(int(m))
        assert len(seen) >= 5 and np.median(errors) < 0.5, (seen, errors)


def test_gluing_errors_are_seeded_and_bad_keys_refused():
    def corners(seed):
        with SimWorld.from_config({"renderer": "tiny", "bodies": [{"name": "pen", "kind": "pen"}]}, seed=seed) as w:
            return w.body("pen").meta["pen"].corners
    assert np.array_equal(corners(3), corners(3)) and not np.array_equal(corners(3), corners(4))
    with pytest.raises(ConfigError, match="does not fit"):
        SimWorld.from_config({"renderer": "tiny", "bodies": [{"name": "p", "kind": "pen", "marker_size": 0.03}]})
    with pytest.raises(ConfigError, match="not in DICT_4X4_50"):
        SimWorld.from_config({"renderer": "tiny", "bodies": [{"name": "p", "kind": "pen", "ids": [0, 99]}]})


def test_egl_images_wider_than_its_window_render_exactly():
    """1280x720 (the pen camera's size) is wider than pybullet's 1024x768 EGL window: rendered in tiles, a
    marker's corners land where K projects them (resampled, they were 0.2-0.5 px off in x)."""
    W, H = 1280, 720
    Kw = np.array([[1000.0, 0, (W - 1) / 2], [0, 1000.0, (H - 1) / 2], [0, 0, 1]])
    table = {"renderer": "auto", "bodies": [{"name": "t", "kind": "target", "image": "aruco:DICT_4X4_50:3",
                                             "marker_size": 0.02}]}
    with SimWorld.from_config(table, seed=1) as w:
        if w.renderer != "egl":
            pytest.skip("EGL is not available (or held by another world) here")
        det = make_detector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), "edges")
        T_world_cam = look_at([0, 0, 0.3], [0, 0, 0], up=(0, 1, 0))
        for x in (-0.1, 0.0, 0.07):
            T = np.eye(4)
            T[0, 3] = x
            w.set_body_pose("t", T)
            gray = cv2.cvtColor(w.render(T_world_cam, Kw, (W, H)), cv2.COLOR_BGR2GRAY)
            corners, _, _ = detect(det, gray, edges=True)
            h = 0.01
            P = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]]) + [x, 0, 0]
            T_cam_world = np.linalg.inv(T_world_cam)
            px = (P @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]) @ Kw.T
            assert np.abs(corners[0] - px[:, :2] / px[:, 2:]).max() < 0.15
