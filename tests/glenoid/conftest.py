"""Closed-form synthetic views of a planar target for the glenoid method tests.

A textured target of known width is rendered with cv2.warpPerspective through the exact plane
homography H = K [r1 r2 t] A (A maps texture pixels to target-frame metres, target_model.py's
convention), so the true T_cam_target of every image is known exactly.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import skimage.data

K_TEST = np.array([[615.0, 0.0, 330.5], [0.0, 615.0, 236.0], [0.0, 0.0, 1.0]])
IMAGE_SIZE = (640, 480)
TARGET_WIDTH_M = 0.15


def look_at(distance: float, tilt_deg: float, yaw_deg: float, centre) -> np.ndarray:
    """T_cam_target of a camera ``distance`` from ``centre`` (target frame), viewing it from the front
    (target z < 0 side) tilted about the target x and y axes, image x roughly along target x."""
    c = np.asarray(centre, float)
    a, b = np.radians(tilt_deg), np.radians(yaw_deg)
    cam = c + distance * np.array([np.sin(b) * np.cos(a), np.sin(a), -np.cos(a) * np.cos(b)])
    z = (c - cam) / np.linalg.norm(c - cam)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_target_cam = np.column_stack([x, y, z])
    T = np.eye(4)
    T[:3, :3] = R_target_cam.T
    T[:3, 3] = -R_target_cam.T @ cam
    return T


def render_plane(texture: np.ndarray, width_m: float, T_cam_target: np.ndarray, K: np.ndarray = K_TEST,
                 size=IMAGE_SIZE, background: int = 60) -> np.ndarray:
    """The texture printed ``width_m`` wide at T_cam_target, as a pinhole camera with K sees it."""
    s = width_m / texture.shape[1]
    A = np.array([[s, 0, 0.5 * s], [0, s, 0.5 * s], [0, 0, 1.0]])
    H = K @ np.column_stack([T_cam_target[:3, 0], T_cam_target[:3, 1], T_cam_target[:3, 3]]) @ A
    border = (background,) * (1 if texture.ndim == 2 else 3)
    return cv2.warpPerspective(texture, H, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                               borderValue=border)


@pytest.fixture(scope="session")
def ihc_bgr() -> np.ndarray:
    """scikit-image's packaged immunohistochemistry photo (rich texture), BGR."""
    return cv2.cvtColor(skimage.data.immunohistochemistry(), cv2.COLOR_RGB2BGR)


@pytest.fixture(scope="session")
def retina_bgr() -> np.ndarray:
    """scikit-image's packaged retina photo (plain texture), BGR, resized to 512 px wide."""
    img = cv2.cvtColor(skimage.data.retina(), cv2.COLOR_RGB2BGR)
    return cv2.resize(img, (512, 512), interpolation=cv2.INTER_AREA)


@pytest.fixture(scope="session")
def models(ihc_bgr):
    """SIFT and KAZE target models of the ihc texture (built once)."""
    from surgapp_glenoid.target_model import build_target_model
    return {d: build_target_model(ihc_bgr, TARGET_WIDTH_M, d) for d in ("SIFT", "KAZE", "AKAZE", "ORB")}


@pytest.fixture(scope="session")
def synth():
    """The closed-form renderer and its constants: K, size, width_m, look_at(...), render(...)."""
    from types import SimpleNamespace
    return SimpleNamespace(K=K_TEST, size=IMAGE_SIZE, width_m=TARGET_WIDTH_M, look_at=look_at, render=render_plane,
                           centre=(TARGET_WIDTH_M / 2, TARGET_WIDTH_M / 2, 0.0))
