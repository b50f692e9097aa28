"""Pose errors in one order and one unit: rotation (rad) then translation (m); mm and degrees only for reports.

``pose_error(T_est, T_true)`` is what every plugin and test compares an estimate with ground truth by:
the rotation angle of ``R_est^T R_true`` (the papers' E_r) and the distance between the translations
(the papers' E_t).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from surgapp.geometry import validate_T

#: Looser than the registry's check: an estimate from a solver may carry float32 round-off.
_TOL = 1e-5


@dataclass(frozen=True)
class PoseError:
    """How far an estimated pose is from the true one (SI units)."""

    rotation_rad: float
    translation_m: float

    @property
    def rotation_deg(self) -> float:
        return math.degrees(self.rotation_rad)

    @property
    def translation_mm(self) -> float:
        return 1000.0 * self.translation_m


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> PoseError:
    """Rotation angle of ``R_est^T R_true`` and ``|t_est - t_true|`` of two 4x4 rigid transforms.

    The angle is ``atan2(|axis part|, (tr - 1) / 2)`` rather than ``arccos((tr - 1) / 2)``, which loses half
    the digits near 0 (an error of 1e-8 rad reads as 1.5e-8 or 0).  A transform that is not rigid (NaN, a
    reflection, a scale) is a FrameError naming it.
    """
    A = validate_T(T_est, "T_est", tol=_TOL)
    B = validate_T(T_true, "T_true", tol=_TOL)
    M = A[:3, :3].T @ B[:3, :3]
    s = 0.5 * math.hypot(M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1])
    c = 0.5 * (np.trace(M) - 1.0)
    return PoseError(float(math.atan2(s, c)), float(np.linalg.norm(A[:3, 3] - B[:3, 3])))
