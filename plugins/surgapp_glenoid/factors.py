"""Pose-quality prediction factors (paper 001, III-C), computed from a recovered pose's inliers.

f1  number of RANSAC inliers (eq. 1).
f2  spread of the inliers in the target plane (eq. 2): the standard deviation of their
    perpendicular distances to the least-squares line through their target-frame points (x, y).
    "Least squares regression ... minimum distance from the regression fit to each feature" is read
    as the total-least-squares (orthogonal, PCA) line, the one that minimises exactly those
    perpendicular distances; an ordinary y-on-x fit would depend on how the target's axes happen
    to lie and break down for a vertical spread.  The distances are signed (side of the line), so
    f2 = sqrt(smallest eigenvalue of the 2x2 covariance): the RMS width of the inliers across their
    main axis.  (Unsigned distances would give f2 = 0 for two parallel rows of points, which are
    well spread.)  ``distances="unsigned"`` gives the literal reading for comparison.
    Reported in millimetres so that the unscaled SVM (the paper's setting) sees it at all.
f3  mean inlier reprojection error in pixels (eq. 3), clipped at the RANSAC reprojection threshold
    (III-D's feature clipping).
"""

from __future__ import annotations

import numpy as np

FACTOR_NAMES: tuple[str, ...] = ("f1_inliers", "f2_spread_mm", "f3_reproj_px")


def factors_from_inliers(inlier_points_m: np.ndarray, reproj_errors_px: np.ndarray,
                         ransac_reproj_px: float, *, distances: str = "signed") -> np.ndarray:
    """[f1, f2 (mm), f3 (px)] from the inliers' target-frame points and reprojection errors."""
    points = np.asarray(inlier_points_m, dtype=float).reshape(-1, 3)
    errors = np.asarray(reproj_errors_px, dtype=float).ravel()
    if len(points) != len(errors):
        raise ValueError(f"{len(points)} inlier points but {len(errors)} reprojection errors")
    if len(points) == 0:
        raise ValueError("quality factors need at least one inlier")
    f1 = float(len(points))
    f2 = 1000.0 * line_spread(points[:, :2], distances=distances)
    f3 = min(float(errors.mean()), float(ransac_reproj_px))
    return np.array([f1, f2, f3])


def line_spread(points_xy: np.ndarray, *, distances: str = "signed") -> float:
    """Standard deviation (ddof 0) of the points' perpendicular distances to their TLS line."""
    pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    if len(pts) < 2:
        return 0.0
    centred = pts - pts.mean(axis=0)
    # normal of the TLS line = eigenvector of the smallest eigenvalue of the scatter matrix
    _, vecs = np.linalg.eigh(centred.T @ centred)
    d = centred @ vecs[:, 0]
    if distances == "signed":
        return float(d.std())
    if distances == "unsigned":
        return float(np.abs(d).std())
    raise ValueError(f"distances must be 'signed' or 'unsigned', got {distances!r}")
