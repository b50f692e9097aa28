"""The board as the camera sees it: corners (surgapp.vision.detect_board) -> pose g_CD (solve_pnp), with the
checks the paper's pipeline needs: too few corners, a pose PnP finds ambiguous (IPPE's two solutions explain
the image about equally well: a planar board seen front-on at a distance), a bad fit.  Each refusal is a
reason string the callers count."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from surgapp.vision.detection import detect_board
from surgapp.vision.pnp import PnPError, solve_pnp, solve_pnp_both


@dataclass(frozen=True)
class BoardPose:
    T_C_D: np.ndarray
    rms_px: float
    ids: np.ndarray  # corner ids (indices into spec.object_points())
    object_points: np.ndarray
    image_points: np.ndarray | None = None
    points_C: np.ndarray | None = None  # the corners triangulated in C (stereo), else None: T_C_D @ object points

    def corner_C(self, i: int) -> np.ndarray:
        """Corner i in the camera frame C: triangulated (stereo) or from the board pose (mono PnP)."""
        if self.points_C is not None:
            return self.points_C[i]
        return (self.T_C_D @ np.append(self.object_points[i], 1.0))[:3]


class BoardView:
    def __init__(self, spec: Any, *, min_corners: int = 8, max_rms_px: float = 2.0, ambiguity_ratio: float = 0.8) -> None:
        self.spec, self.min_corners, self.max_rms_px, self.ambiguity_ratio = spec, min_corners, max_rms_px, ambiguity_ratio
        self.stereo: tuple | None = None  # (right camera's calibration, StereoCalibration) when deprojecting binocularly

    def __call__(self, frame: Any, calibration: Any) -> BoardPose | str:
        obs = detect_board(frame.image, self.spec, calibration)
        if len(obs) < self.min_corners:
            return "board not found" if not obs.found else f"fewer than {self.min_corners} corners"
        K, dist = calibration.K, calibration.dist
        try:
            both = solve_pnp_both(obs.object_points, obs.image_points, K, dist)
            if len(both) > 1 and both[0].rms_px > self.ambiguity_ratio * both[1].rms_px:
                return "ambiguous pose"
            pose = solve_pnp(obs.object_points, obs.image_points, K, dist, method="sqpnp", refine=True)
        except PnPError:
            return "no PnP pose"
        if pose.rms_px > self.max_rms_px:
            return f"reprojection above {self.max_rms_px} px"
        return BoardPose(pose.T, pose.rms_px, obs.ids, obs.object_points, obs.image_points)
