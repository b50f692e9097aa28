"""Simulation-only diagnosis of a pose estimate: were its RANSAC inliers true correspondences?

A wrong pose has one of two causes: RANSAC agreed on wrong matches (a false consensus), or the true
matches it kept constrain the pose poorly (few, clustered, noisy).  Only the simulator knows which: it
projects each matched model point with the true pose and the true lens, and refits a pose on the true
matches alone (the *oracle*, SQPnP with the pipeline's own calibration).  Table III's diagnosis
(``diagnose``) summarises both over the selected and rejected paths.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Mapping

import numpy as np

from surgapp.vision.pnp import PnPError, reprojection_errors, solve_pnp

from .accuracy import ACCURATE_ROT_DEG, ACCURATE_TRANS_MM, pose_errors
from .pipeline import PoseEstimate

__all__ = ["TRUE_MATCH_PX", "GROSS_ROT_DEG", "GROSS_TRANS_MM", "CorrespondenceTruth", "correspondence_truth",
           "diagnose"]

#: A match is true when its keypoint lies this close to the true projection of its model point (the
#: target's 1 mm sag and the rendering move true matches by ~1 px; the RANSAC threshold is 6 px).
TRUE_MATCH_PX = 4.0
#: A pose this far off is "gross" (the paper's rejected paths had a median of 16 deg / 40 mm).
GROSS_ROT_DEG = 10.0
GROSS_TRANS_MM = 20.0
_MIN_ORACLE_MATCHES = 6


@dataclass(frozen=True)
class CorrespondenceTruth:
    n_matches: int              # ratio-test matches
    n_true_matches: int         # of them, true correspondences
    n_inliers: int              # RANSAC inliers (0 without a pose)
    n_true_inliers: int         # of them, true correspondences
    oracle_rot_deg: float       # SQPnP on the true matches only, against the truth (NaN: < 6 true matches)
    oracle_trans_mm: float


def correspondence_truth(est: PoseEstimate, T_cam_model_true: np.ndarray, K_true: np.ndarray,
                         dist_true: np.ndarray, K_est: np.ndarray, dist_est: np.ndarray) -> CorrespondenceTruth:
    """Score one estimate's matches against the simulator's pose and lens (``*_true``); the oracle refit
    uses the calibration the pipeline had (``*_est``), so calibration error stays in it."""
    n = len(est.image_pts)
    true = np.zeros(n, bool)
    if n:
        T = np.asarray(T_cam_model_true, float)
        true = reprojection_errors(est.model_pts, est.image_pts, T, np.asarray(K_true, float),
                                   np.asarray(dist_true, float)) < TRUE_MATCH_PX
    oracle = (math.nan, math.nan)
    if true.sum() >= _MIN_ORACLE_MATCHES:
        try:
            fit = solve_pnp(est.model_pts[true], est.image_pts[true], np.asarray(K_est, float),
                            np.asarray(dist_est, float), method="sqpnp", refine=False)
            oracle = pose_errors(fit.T, T_cam_model_true)
        except PnPError:
            pass
    inliers = est.inliers if est.ok else np.empty(0, int)
    return CorrespondenceTruth(n, int(true.sum()), len(inliers), int(true[inliers].sum()),
                               float(oracle[0]), float(oracle[1]))


def diagnose(rows: Iterable[Mapping], roles: tuple[str, ...] = ("selected", "rejected")) -> dict:
    """Per Table III population (rows of ``table3_poses`` with the truth columns): how many of its poses
    rest on true inliers only, how many on a majority of wrong ones (a false consensus), how many are
    gross, and what the true matches alone would have given (the oracle's median errors)."""
    rows = [r for r in rows if r.get("ok") and not _nan(r.get("n_inliers"))]
    out = {}
    for role in roles:
        rs = [r for r in rows if r["table3"] == role]
        if not rs:
            out[role] = None
            continue
        col = lambda k: np.array([float(r[k]) for r in rs])  # noqa: E731
        inl, true_inl = col("n_inliers"), col("n_true_inliers")
        er, et = col("err_rot_deg"), col("err_trans_mm")
        gross = (er > GROSS_ROT_DEG) | (et > GROSS_TRANS_MM)
        all_true = true_inl == inl
        out[role] = {
            "poses": len(rs),
            "median_inliers": float(np.median(inl)),
            "all_inliers_true_pct": 100.0 * float(all_true.mean()),
            "majority_wrong_inliers_pct": 100.0 * float((true_inl < inl / 2).mean()),
            "gross_pct": 100.0 * float(gross.mean()),
            "gross_all_inliers_true_pct": 100.0 * float(all_true[gross].mean()) if gross.any() else math.nan,
            "gross_median_inliers": float(np.median(inl[gross])) if gross.any() else math.nan,
            "median_rot_deg": float(np.median(er)), "median_trans_mm": float(np.median(et)),
            "oracle_median_rot_deg": float(np.nanmedian(col("oracle_rot_deg"))),
            "oracle_median_trans_mm": float(np.nanmedian(col("oracle_trans_mm"))),
            "by_inliers": _by_inliers(inl, er, et),
        }
    out["true_match_px"] = TRUE_MATCH_PX
    out["gross"] = {"rot_deg": GROSS_ROT_DEG, "trans_mm": GROSS_TRANS_MM}
    return out


def _by_inliers(inl: np.ndarray, er: np.ndarray, et: np.ndarray) -> list[dict]:
    out = []
    for lo, hi in ((0, 10), (10, 20), (20, 50), (50, math.inf)):
        m = (inl >= lo) & (inl < hi)
        if m.any():
            out.append({"inliers": f"{lo}-{hi - 1:.0f}" if math.isfinite(hi) else f">={lo}", "poses": int(m.sum()),
                        "median_rot_deg": float(np.median(er[m])), "median_trans_mm": float(np.median(et[m])),
                        "within_tolerance_pct": 100.0 * float(np.mean((er[m] < ACCURATE_ROT_DEG)
                                                                     & (et[m] < ACCURATE_TRANS_MM)))})
    return out


def _nan(v) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))
