"""Synthetic marker images for the vision tests: a texture warped into a pinhole camera at a known pose."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

K_OFF_CENTRE = np.array([[610.0, 0.0, 331.3], [0.0, 604.0, 228.7], [0.0, 0.0, 1.0]])
SIZE = (640, 480)


def pose(rng: np.random.Generator, distance: float = 0.3, max_tilt_deg: float = 35.0) -> np.ndarray:
    """A random T_camera_marker: the marker ~``distance`` in front, facing the camera within ``max_tilt_deg``."""
    tilt = Rotation.from_rotvec(rng.normal(size=3) * np.radians(max_tilt_deg) / 2.5)
    facing = Rotation.from_euler("x", 180, degrees=True)  # marker z toward the camera
    T = np.eye(4)
    T[:3, :3] = (tilt * facing).as_matrix()
    T[:3, 3] = [rng.uniform(-0.04, 0.04), rng.uniform(-0.03, 0.03), distance + rng.uniform(-0.01, 0.01)]
    return T


def warp_planar(texture: np.ndarray, width_m: float, T_cam_plane: np.ndarray, K: np.ndarray,
                size: tuple[int, int] = SIZE, supersample: int = 4, background: int = 110) -> np.ndarray:
    """Render a planar texture (its centre at the plane origin, x right, y up, z out of the face) with
    pinhole ``K``: a homography per pixel, supersampled and area-averaged so edges are unbiased."""
    h_px, w_px = texture.shape[:2]
    s = width_m / w_px
    # Texture pixel (u, v) (centres at integers) -> plane metres.
    A = np.array([[s, 0.0, (0.5 - w_px / 2) * s], [0.0, -s, (h_px / 2 - 0.5) * s], [0.0, 0.0, 1.0]])
    n = supersample
    K_hi = np.array([[n * K[0, 0], n * K[0, 1], n * K[0, 2] + (n - 1) / 2],
                     [0.0, n * K[1, 1], n * K[1, 2] + (n - 1) / 2], [0.0, 0.0, 1.0]])
    H = K_hi @ np.column_stack([T_cam_plane[:3, 0], T_cam_plane[:3, 1], T_cam_plane[:3, 3]]) @ A
    hi = cv2.warpPerspective(texture, H, (size[0] * n, size[1] * n), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=background)
    img = cv2.resize(hi, size, interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img


def marker_texture(dictionary: cv2.aruco.Dictionary, marker_id: int, px: int = 400) -> tuple[np.ndarray, float]:
    """A marker image with a white margin of px/4 and the ratio (image width / marker side)."""
    m = cv2.aruco.generateImageMarker(dictionary, marker_id, px)
    pad = px // 4
    return cv2.copyMakeBorder(m, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255), (px + 2 * pad) / px


@pytest.fixture
def dictionary() -> cv2.aruco.Dictionary:
    return cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)


class Synth:
    """The helpers above, handed to tests as a fixture (conftest modules are not importable by name)."""

    K = K_OFF_CENTRE
    size = SIZE
    pose = staticmethod(pose)
    warp_planar = staticmethod(warp_planar)
    marker_texture = staticmethod(marker_texture)


@pytest.fixture
def synth() -> Synth:
    return Synth()
