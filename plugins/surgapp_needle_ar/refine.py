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

import functools
import math

import cv2
import numpy as np

from surgapp.vision.circle_pose import (CirclePose, circle_conic, circle_conics, conic_distances, cross3, norm3,
                                       plane_basis)

FD_STEP = np.array([1e-7, 1e-7, 1e-7, 1e-6, 1e-6])  # finite-difference steps: m (centre), rad (normal)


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
    n0 = pose.normal / norm3(pose.normal)
    u0, v0 = plane_basis(n0)
    terms = None if prior is None else prior_terms(prior, n0, sigma_m, sigma_rad, lateral)

    def residuals(X: np.ndarray) -> np.ndarray:  # (B, 5) parameter sets -> (B, M) residuals
        return _residuals(X, pts, K, pose.radius, n0, u0, v0, sigma_px, terms)

    x, r, moved = levenberg_marquardt(residuals, np.concatenate([pose.center, [0.0, 0.0]]), FD_STEP, iterations)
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
    return r if terms is None else prior_residuals(C_, N, terms, head=r)


def prior_terms(prior: CirclePose, n0: np.ndarray, sigma_m: float, sigma_rad: float, lateral: float) -> tuple:
    """What ``prior_residuals`` needs of a prior pose: its centre, its normal on ``n0``'s side, its line of
    sight, the sigmas, and the normal's components in ``cross3``'s order for the rows' cross products."""
    pn = prior.normal if prior.normal @ n0 >= 0 else -prior.normal
    return (prior.center, pn, prior.center / norm3(prior.center), sigma_m, sigma_rad, lateral, pn.take(_NEXT),
            pn.take(_PREV))


def prior_residuals(C: np.ndarray, N: np.ndarray, terms: tuple, head: np.ndarray | None = None) -> np.ndarray:
    """(B, 6) prior residuals of centres C (B, 3) and normals N (B, 3): the centre's change along the prior's
    line of sight (/ sigma_m), across it (/ lateral sigma_m) and the normal's small-angle change (/ sigma_rad);
    after the columns of ``head`` (B, H) when given (a caller's data residuals, divided by 1: the same values).
    One concatenation and one division by a row of the sigmas (the same IEEE divisions as one per term)."""
    pc, pn, ray, s_m, s_rad, lateral, pn_next, pn_prev = terms
    d = C - pc
    along = d @ ray
    across = (d - along[:, None] * ray)[:, :2] / lateral
    cross = pn_next * N.take(_PREV, axis=1) - pn_prev * N.take(_NEXT, axis=1)  # ``cross3(pn, N)``
    if head is None:
        return np.concatenate([along[:, None], across, cross], axis=1) / _divisor(0, s_m, s_rad)
    return np.concatenate([head, along[:, None], across, cross], axis=1) / _divisor(head.shape[1], s_m, s_rad)


@functools.lru_cache(maxsize=64)
def _divisor(ones: int, s_m: float, s_rad: float) -> np.ndarray:
    """``prior_residuals``' row of divisors: ``ones`` ones (a head's columns), s_m three times, s_rad three times."""
    out = np.concatenate([np.ones(ones), [s_m] * 3, [s_rad] * 3])
    out.flags.writeable = False
    return out


_NEXT, _PREV = np.array([1, 2, 0]), np.array([2, 0, 1])  # ``cross3``'s component orders


def levenberg_marquardt(residuals, x: np.ndarray, steps: np.ndarray, iterations: int, *,
                        min_step: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, bool]:
    """Minimise |residuals(x)|^2 from ``x``: ``residuals`` maps (B, P) parameter sets to (B, M) residuals, and
    each evaluation batches a point with its forward-difference neighbours (``steps`` (P,)), so an accepted
    step brings its Jacobian along.  Stops when the cost moves by < 1e-4 of itself, when an accepted step's
    first len(``min_step``) components are each below ``min_step``, or after ``iterations``.  Returns x, its
    residuals and whether any step was taken.  Hand-written (not scipy's ``least_squares``, the tests'
    oracle): a few unknowns, and scipy's per-evaluation overhead was most of a tracked frame."""
    D = np.diag(steps)
    R = residuals(np.vstack([x, x + D]))
    r, J = R[0], (R[1:] - R[0]) / steps[:, None]
    cost = float(r.dot(r))  # (``ndarray.dot``: ``@``'s BLAS call and bits for 1-D / 2-D operands, cheaper dispatch)
    if not np.isfinite(cost):
        return x, r, False
    lam, moved = 1e-3, False
    for _ in range(iterations):
        A, g = J.dot(J.T), J.dot(r)
        improved, small = False, False
        for _ in range(6):
            dx = damped_step(A, g, lam, A.diagonal() + 1e-12)
            if dx is None:
                return x, r, moved
            R = residuals(np.vstack([x + dx, x + dx + D]))
            c_new = float(R[0].dot(R[0]))
            if np.isfinite(c_new) and c_new < cost:
                small = cost - c_new < 1e-4 * cost or \
                    (min_step is not None and bool((np.abs(dx[:len(min_step)]) < min_step).all()))
                x, r, cost, lam, improved, moved = x + dx, R[0], c_new, max(lam / 10, 1e-7), True, True
                J = (R[1:] - r) / steps[:, None]
                break
            lam *= 10
        if not improved or small:
            break
    return x, r, moved


def damped_step(A: np.ndarray, g: np.ndarray, lam: float, damp: np.ndarray) -> np.ndarray | None:
    """The Levenberg-Marquardt step -(A + lam diag(damp))^-1 g of a small normal-equation system, None when
    it is singular: OpenCV's Cholesky (~5 us; numpy's ``linalg.solve`` costs ~20 us of call overhead on a
    5x5 system, several times a fit), numpy's LU where the damped matrix is not positive definite."""
    D = np.zeros(A.shape)  # (np.diag's construction without its wrapper)
    D.flat[::len(D) + 1] = lam * damp
    M = A + D
    ok, dx = cv2.solve(M, g[:, None], flags=cv2.DECOMP_CHOLESKY)
    if ok:
        return -dx[:, 0]
    try:
        return -np.linalg.solve(M, g)
    except np.linalg.LinAlgError:
        return None


def fit_rms(pose: CirclePose, points: np.ndarray, K: np.ndarray) -> float:
    """RMS Sampson distance (px) of points (undistorted px) to the circle's image."""
    return float(np.sqrt(np.mean(conic_distances(circle_conic(pose, K), points) ** 2)))
