"""Ours: the chosen circle refined against the wire's centre line with a motion prior.

An ellipse from a short arc (the needle half in the tissue, cut by the image border) is ill-conditioned: its
closed-form circles can be many degrees off although the points fit.  Refining the circle itself (centre
and normal, radius known) on the centre-line points' Sampson distances, with a Gaussian prior on the change
from the last tracked pose, keeps such frames near the track while a well-seen arc is decided by its points.
scipy's ``least_squares`` does the work on the core's circle conic and Sampson distances.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy.optimize import least_squares

from surgapp.vision.circle_pose import CirclePose, circle_conic, conic_distances, cross3, plane_basis


def refine(pose: CirclePose, points: np.ndarray, K: np.ndarray, *, prior=None,
           sigma_px: float = 0.3, sigma_m: float = 0.002, sigma_rad: float = math.radians(8.0),
           lateral: float = 1.0) -> CirclePose:
    """The circle minimising the points' Sampson distances (/ ``sigma_px``) plus, with a ``prior`` (a
    CirclePose, or a continuity Prediction carrying its own sigmas), its change in centre (/ ``sigma_m``;
    across the line of sight / ``lateral * sigma_m``: a short arc fixes where the needle is in the image well,
    its depth and tilt badly) and normal (/ ``sigma_rad``).  Starts from ``pose``; returns it unchanged when
    the solver fails."""
    if prior is not None and hasattr(prior, "sigma_m"):
        prior, sigma_m, sigma_rad = prior.pose, prior.sigma_m, prior.sigma_rad
    n0 = pose.normal
    u0, v0 = plane_basis(n0)
    if prior is not None:
        pn = prior.normal if prior.normal @ n0 >= 0 else -prior.normal
        ray = prior.center / np.linalg.norm(prior.center)

    def unpack(x: np.ndarray) -> CirclePose:
        n = cv2.Rodrigues(x[3] * u0 + x[4] * v0)[0] @ n0
        return CirclePose(x[:3], n, pose.radius)

    def residuals(x: np.ndarray) -> np.ndarray:
        p = unpack(x)
        if p.center[2] <= 1e-4:
            return np.full(len(points) + (6 if prior is not None else 0), 1e3)
        r = conic_distances(circle_conic(p, K), points) / sigma_px
        if prior is None:
            return r
        ang = cross3(pn, p.normal)  # small-angle change of the normal
        d = p.center - prior.center
        along = d @ ray
        dc = np.concatenate([[along], (d - along * ray)[:2] / lateral]) / sigma_m
        return np.concatenate([r, dc, ang / sigma_rad])

    x0 = np.concatenate([pose.center, [0.0, 0.0]])
    try:
        sol = least_squares(residuals, x0, method="lm", x_scale=[1e-3, 1e-3, 1e-3, 0.05, 0.05], max_nfev=30,
                            ftol=1e-5, xtol=1e-5)  # ~1e-5 of a pose: far below its noise, a third of the work
    except (ValueError, np.linalg.LinAlgError):
        return pose
    if not sol.success and sol.status <= 0:
        return pose
    out = unpack(sol.x)
    if out.normal @ out.center > 0:
        out = CirclePose(out.center, -out.normal, out.radius)
    return out


def fit_rms(pose: CirclePose, points: np.ndarray, K: np.ndarray) -> float:
    """RMS Sampson distance (px) of points (undistorted px) to the circle's image."""
    return float(np.sqrt(np.mean(conic_distances(circle_conic(pose, K), points) ** 2)))
