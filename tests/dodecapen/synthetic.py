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
