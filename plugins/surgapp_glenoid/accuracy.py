"""Pose error against ground truth and the paper's accuracy label (IV-C: E_t < 4 mm and E_r < 10 deg).

The thresholds are the errors that define a malpositioned glenoid implant.  Errors are taken in the
camera frame, as in the paper: E_r the angle of R_est^T R_gt, E_t the distance between the two
translations (both T_cam_target).
"""

from __future__ import annotations

import numpy as np

from surgapp.geometry import rotation_error_deg, translation_error

ACCURATE_TRANS_MM = 4.0
ACCURATE_ROT_DEG = 10.0


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(E_r in degrees, E_t in millimetres) of an estimated T_cam_target against the true one."""
    T_est = np.asarray(T_est, dtype=float)
    T_gt = np.asarray(T_gt, dtype=float)
    if T_est.shape != (4, 4) or T_gt.shape != (4, 4):
        raise ValueError(f"pose_errors needs two 4x4 transforms, got {T_est.shape} and {T_gt.shape}")
    if not (np.all(np.isfinite(T_est)) and np.all(np.isfinite(T_gt))):
        raise ValueError("pose_errors got a non-finite transform (a frame without a pose has no error)")
    rot = rotation_error_deg(T_est[:3, :3], T_gt[:3, :3])
    trans = 1000.0 * float(translation_error(T_est[:3, 3], T_gt[:3, 3]))
    return float(rot), trans


def is_accurate(err_trans_mm, err_rot_deg):
    """True where E_t < 4 mm and E_r < 10 deg (NaN errors, i.e. no pose, are not accurate).

    Works on scalars (returns bool) and on arrays (returns a bool array)."""
    t = np.asarray(err_trans_mm, dtype=float)
    r = np.asarray(err_rot_deg, dtype=float)
    with np.errstate(invalid="ignore"):
        out = (t < ACCURATE_TRANS_MM) & (r < ACCURATE_ROT_DEG)
    return bool(out) if out.ndim == 0 else out
