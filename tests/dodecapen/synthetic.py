"""Synthetic views of a pen: its true corners projected through a pinhole with Gaussian corner noise (no
rendering), the independent ground truth of the calibration and tracking tests."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.sim.pen import dodecahedron_layout, pen_geometry

K = np.array([[900.0, 0, 640.0], [0, 900.0, 360.0], [0, 0, 1]])
DIST = np.zeros(5)


def true_pen(seed: int = 0, glue_offset: float = 0.0003, glue_rotation: float = 1.0):
    layout = dodecahedron_layout(0.022)
    return pen_geometry(layout, tuple(range(11)), 0.020, "DICT_4X4_50", 0.12, glue_offset=glue_offset,
                        glue_rotation_deg=glue_rotation, rng=np.random.default_rng(seed))


def random_pose(rng: np.random.Generator, distance: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
    T[:3, 3] = [rng.uniform(-0.03, 0.03), rng.uniform(-0.02, 0.02), distance]
    return T


def view(geometry, T_cam_body: np.ndarray, rng: np.random.Generator, sigma_px: float = 0.1,
         max_oblique_deg: float = 70.0):
    """(ids, corners (N, 4, 2)) of the markers facing the camera within ``max_oblique_deg``."""
    ids, corners = [], []
    for k, m in enumerate(geometry.ids):
        P = geometry.corners[k] @ T_cam_body[:3, :3].T + T_cam_body[:3, 3]
        n = T_cam_body[:3, :3] @ geometry.T_body_marker[k][:3, 2]
        c = P.mean(axis=0)
        if np.degrees(np.arccos(np.clip(-n @ c / np.linalg.norm(c), -1, 1))) > max_oblique_deg:
            continue
        px = P @ K.T
        ids.append(m)
        corners.append(px[:, :2] / px[:, 2:] + rng.normal(0, sigma_px, (4, 2)))
    return tuple(ids), np.array(corners).reshape(-1, 4, 2)


def render(model, T_cam_pen: np.ndarray, K: np.ndarray = K, size: tuple[int, int] = (1280, 720)) -> np.ndarray:
    """A BGR image of the pen's markers facing the camera, each marker image warped onto its projected corners
    (exact pinhole geometry, no lighting) on a light background: real input for the tracker without pybullet."""
    import cv2
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, model.dictionary))
    img = np.full((size[1], size[0]), 215, np.uint8)
    side = 240
    src = np.float32([[0, 0], [side, 0], [side, side], [0, side]]) - 0.5  # pixel edges of the marker image
    for k, m in enumerate(model.ids):
        P = model.corners[k] @ T_cam_pen[:3, :3].T + T_cam_pen[:3, 3]
        n = np.cross(P[1] - P[0], P[3] - P[0])  # -z of the marker: into the pen
        if n @ P.mean(axis=0) <= 0.2 * np.linalg.norm(n) * np.linalg.norm(P.mean(axis=0)):
            continue  # facing away, or seen nearly edge-on
        px = P @ K.T
        dst = (px[:, :2] / px[:, 2:]).astype(np.float32)
        H = cv2.getPerspectiveTransform(src, dst)
        marker = cv2.aruco.generateImageMarker(d, int(m), side)
        warped = cv2.warpPerspective(marker, H, size, flags=cv2.INTER_AREA, borderValue=255)
        mask = cv2.warpPerspective(np.full_like(marker, 255), H, size, flags=cv2.INTER_NEAREST)
        img = np.where(mask > 0, (warped.astype(np.float32) * 0.8 + 20).astype(np.uint8), img)
    return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
