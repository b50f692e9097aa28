"""Ours: the chosen circle refined against the wire's centre line with a motion prior.

An ellipse from a short arc (the needle half in the tissue, cut by the image border) is ill-conditioned: its
closed-form circles can be many degrees off although the points fit.  Refining the circle itself (centre
and normal, radius known: 5 degrees of freedom) on the centre-line points' Sampson distances, with a Gaussian
prior on the change from the last tracked pose, keeps such frames near the track while a well-seen arc is
decided by its points.

Written as a small Levenberg-Marquardt loop rather than scipy's ``least_squares``: the problem has 5
unknowns and ~40 residuals, and scipy's per-call and per-evaluation overhead (one Python call per
finite-difference column, ~70 evaluations) was ~60 % of a tracked frame; here the five Jacobian columns are
evaluated as one batch of conics, and a handful of iterations reach the same minimum.
"""

from __future__ import annotations

import math

import numpy as np

from surgapp.vision.circle_pose import CirclePose, circle_conic, circle_conics, conic_distances, cross3, plane_basis

_STEP = np.array([1e-7, 1e-7, 1e-7, 1e-6, 1e-6])  # finite-difference steps: m (centre), rad (normal)


def refine(pose: CirclePose, points: np.ndarray, K: np.ndarray, *, prior=None,
           sigma_px: float = 0.3, sigma_m: float = 0.002, sigma_rad: float = math.radians(8.0),
           lateral: float = 1.0, iterations: int = 8) -> CirclePose:
    """The circle minimising the points' Sampson distances (/ ``sigma_px``) plus, with a ``prior`` (a
    CirclePose, or a continuity Prediction carrying its own sigmas), its change in centre (/ ``sigma_m``;
    across the line of sight / ``lateral * sigma_m``: a short arc fixes where the needle is in the image well,
    its depth and tilt badly) and normal (/ ``sigma_rad``).  Starts from ``pose``; returns that very object
    when no step lowers the cost."""
    if prior is not None and hasattr(prior, "sigma_m"):
        prior, sigma_m, sigma_rad = prior.pose, prior.sigma_m, prior.sigma_rad
    pts = np.asarray(points, dtype=float)
    K = np.asarray(K, dtype=float)
    n0 = pose.normal / np.linalg.norm(pose.normal)
    u0, v0 = plane_basis(n0)
    terms = None
    if prior is not None:
        pn = prior.normal if prior.normal @ n0 >= 0 else -prior.normal
        ray = prior.center / np.linalg.norm(prior.center)
        terms = (prior.center, pn, ray, sigma_m, sigma_rad, lateral)

    def residuals(X: np.ndarray) -> np.ndarray:  # (B, 5) parameter sets -> (B, M) residuals
        return _residuals(X, pts, K, pose.radius, n0, u0, v0, sigma_px, terms)

    x = np.concatenate([pose.center, [0.0, 0.0]])
    r = residuals(x[None])[0]
    cost = float(r @ r)
    if not np.isfinite(cost):
        return pose
    lam, moved = 1e-3, False
    for _ in range(iterations):
        J = (residuals(x[None] + np.diag(_STEP)) - r) / _STEP[:, None]  # (5, M): d r / d x_k
        A = J @ J.T
        g = J @ r
        improved = False
        for _ in range(6):
            try:
                dx = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
            except np.linalg.LinAlgError:
                return pose
            r_new = residuals((x + dx)[None])[0]
            c_new = float(r_new @ r_new)
            if np.isfinite(c_new) and c_new < cost:
                x, r, lam, improved, moved = x + dx, r_new, max(lam / 10, 1e-7), True, True
                small = cost - c_new < 1e-4 * cost  # far below the points' noise
                cost = c_new
                break
            lam *= 10
        if not improved or small:
            break
    if not moved:
        return pose
    out = _unpack(x, n0, u0, v0, pose.radius)
    if out.normal @ out.center > 0:
        out = CirclePose(out.center, -out.normal, out.radius)
    return out


def turned_normals(X: np.ndarray, n0: np.ndarray, u0: np.ndarray, v0: np.ndarray) -> np.ndarray:
    """Unit normals (B, 3): n0 turned by the rotation vector a u0 + b v0 (perpendicular to n0, so Rodrigues'
    formula reduces to cos(t) n0 + sin(t) / t (b u0 - a v0))."""
    a, b = X[:, 3:4], X[:, 4:5]
    t = np.sqrt(a * a + b * b)
    s = np.where(t > 1e-12, np.sin(t) / np.maximum(t, 1e-12), 1.0)
    return np.cos(t) * n0 + s * (b * u0 - a * v0)


def _unpack(x: np.ndarray, n0, u0, v0, radius: float) -> CirclePose:
    return CirclePose(x[:3].copy(), turned_normals(x[None], n0, u0, v0)[0], radius)


def _residuals(X: np.ndarray, pts: np.ndarray, K: np.ndarray, radius: float, n0, u0, v0, sigma_px: float,
               terms) -> np.ndarray:
    """Sampson distances of the points to each parameter set's circle image (/ sigma_px), then the prior's
    centre (along the prior's line of sight, and across it / lateral) and normal terms."""
    C_ = X[:, :3]
    N = turned_normals(X, n0, u0, v0)
    with np.errstate(all="ignore"):
        r = conic_distances(circle_conics(C_, N, radius, K), pts) / sigma_px
    r = np.where((C_[:, 2:3] > 1e-4) & np.isfinite(r), r, 1e3)
    if terms is None:
        return r
    pc, pn, ray, s_m, s_rad, lateral = terms
    d = C_ - pc
    along = d @ ray
    across = (d - along[:, None] * ray)[:, :2] / lateral
    ang = cross3(pn, N)  # the normal's small-angle change
    return np.concatenate([r, along[:, None] / s_m, across / s_m, ang / s_rad], axis=1)


def fit_rms(pose: CirclePose, points: np.ndarray, K: np.ndarray) -> float:
    """RMS Sampson distance (px) of points (undistorted px) to the circle's image."""
    return float(np.sqrt(np.mean(conic_distances(circle_conic(pose, K), points) ** 2)))
