"""Binocular deprojection (paper 004 IV-A: points "deprojected ... using the endoscope's binocular vision"):
the pair calibrated with ``surgapp.vision.stereo.stereo_calibrate`` on static board views, then board corners
seen by both cameras undistorted and triangulated (``cv2.triangulatePoints``) into the left camera's frame C.

Depth from a 5 mm endoscope baseline at 12 cm is ~10x noisier than a many-corner PnP (sigma_z = z^2 / (f b)
sigma_px), which is why mono PnP stays the default and stereo is a measured option.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from surgapp.geometry import invert
from surgapp.vision.detection import detect_board
from surgapp.vision.stereo import StereoCalibration, common_points, stereo_calibrate


def calibrate_pair(views: list[tuple[Any, Any]], spec: Any, calib_l: Any, calib_r: Any) -> StereoCalibration:
    """Stereo calibration from (left frame, right frame) pairs of a static board."""
    obj, left, right = [], [], []
    for fl, fr in views:
        a, b = detect_board(fl.image, spec, calib_l), detect_board(fr.image, spec, calib_r)
        o, pl, pr = common_points(a.ids, a.image_points, b.ids, b.image_points, spec.object_points())
        if len(o) >= 8:
            obj.append(o)
            left.append(pl)
            right.append(pr)
    # copies: cv2.stereoCalibrate writes into K and dist (in/out arrays) and refuses a calibration's read-only ones
    K_l, d_l, K_r, d_r = (np.array(v, dtype=np.float64) for v in (calib_l.K, calib_l.dist, calib_r.K, calib_r.dist))
    return stereo_calibrate(obj, left, right, K_l, d_l, K_r, d_r, tuple(int(v) for v in calib_l.size))


def triangulate(ids_l: np.ndarray, px_l: np.ndarray, ids_r: np.ndarray, px_r: np.ndarray, calib_l: Any, calib_r: Any,
                pair: StereoCalibration) -> tuple[np.ndarray, np.ndarray]:
    """(ids, points in C (N, 3)) of the corners both cameras found."""
    common, il, ir = np.intersect1d(ids_l, ids_r, return_indices=True)
    if not len(common):
        return common, np.zeros((0, 3))
    nl = cv2.undistortPoints(px_l[il].reshape(-1, 1, 2), calib_l.K, calib_l.dist).reshape(-1, 2)
    nr = cv2.undistortPoints(px_r[ir].reshape(-1, 1, 2), calib_r.K, calib_r.dist).reshape(-1, 2)
    P_l = np.hstack([np.eye(3), np.zeros((3, 1))])
    P_r = invert(pair.T_left_right)[:3, :]  # left-camera coordinates into the right camera
    X = cv2.triangulatePoints(P_l, P_r, nl.T, nr.T)
    return common, (X[:3] / X[3]).T
