"""Stereo pair calibration with OpenCV: ``cv2.stereoCalibrate`` (intrinsics kept) and ``cv2.stereoRectify``.

Given each camera's calibration and the board views both cameras saw at once, returns the pose of the right
camera in the left one (``T_left_right``, registry order), the baseline, the essential and fundamental
matrices, the rectification (R1, R2, P1, P2, Q) and the stereo RMS.  Points must be the same board points
in both images of a view (``common_points`` intersects two detections by point id).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from surgapp.errors import ConfigError
from surgapp.geometry import invert

MIN_STEREO_VIEWS = 3


@dataclass(frozen=True)
class StereoCalibration:
    """The pair: ``T_left_right`` (maps right-camera coordinates into the left camera), baseline (m),
    E, F, rectification and stereo RMS (px)."""

    T_left_right: np.ndarray
    baseline_m: float
    E: np.ndarray
    F: np.ndarray
    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    rms_px: float
    views: int

    def to_dict(self) -> dict:
        return {"T_left_right": self.T_left_right.tolist(), "baseline_m": self.baseline_m, "E": self.E.tolist(),
                "F": self.F.tolist(), "R1": self.R1.tolist(), "R2": self.R2.tolist(), "P1": self.P1.tolist(),
                "P2": self.P2.tolist(), "Q": self.Q.tolist(), "rms_px": self.rms_px, "views": self.views}


def common_points(ids_l: np.ndarray, img_l: np.ndarray, ids_r: np.ndarray, img_r: np.ndarray,
                  object_points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(board points, left pixels, right pixels) of the point ids both detections hold."""
    common, il, ir = np.intersect1d(np.asarray(ids_l), np.asarray(ids_r), return_indices=True)
    return np.asarray(object_points)[common], np.asarray(img_l)[il], np.asarray(img_r)[ir]


def stereo_calibrate(object_points: Sequence[np.ndarray], left_points: Sequence[np.ndarray],
                     right_points: Sequence[np.ndarray], K_l: np.ndarray, dist_l: np.ndarray, K_r: np.ndarray,
                     dist_r: np.ndarray, size: tuple[int, int]) -> StereoCalibration:
    """Both cameras' intrinsics fixed; ConfigError when too few views or OpenCV refuses them."""
    if len(object_points) < MIN_STEREO_VIEWS:
        raise ConfigError(f"stereo: only {len(object_points)} views with the board seen by both cameras at once; "
                          f"at least {MIN_STEREO_VIEWS} needed (show the board where both cameras see it)")
    o = [np.asarray(p, dtype=np.float32).reshape(-1, 1, 3) for p in object_points]
    l = [np.asarray(p, dtype=np.float32).reshape(-1, 1, 2) for p in left_points]
    r = [np.asarray(p, dtype=np.float32).reshape(-1, 1, 2) for p in right_points]
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-9)
    # OpenCV writes into the intrinsics it is given even when they are fixed; a CameraCalibration's are read-only
    K_l, dist_l, K_r, dist_r = (np.array(a, dtype=np.float64) for a in (K_l, dist_l, K_r, dist_r))
    try:
        rms, _, _, _, _, R, T, E, F = cv2.stereoCalibrate(o, l, r, K_l, dist_l, K_r, dist_r, tuple(size),
                                                          flags=cv2.CALIB_FIX_INTRINSIC, criteria=criteria)
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K_l, dist_l, K_r, dist_r, tuple(size), R, T, alpha=0)
    except cv2.error as exc:
        raise ConfigError(f"cv2.stereoCalibrate refused the {len(o)} views: "
                          f"{str(exc).strip().splitlines()[-1][:120]}") from None
    T_right_left = np.eye(4)
    T_right_left[:3, :3], T_right_left[:3, 3] = R, np.asarray(T).ravel()
    return StereoCalibration(invert(T_right_left), float(np.linalg.norm(T)), E, F, R1, R2, P1, P2, Q, float(rms),
                             len(o))
