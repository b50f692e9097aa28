"""Ours: a cut arc posed from the needle's own ends (the issue's "the arc's end points" among what a candidate must
explain; the paper's optional extra points).

A cut arc's centre line leaves a family of circles open: a short arc's ellipse is ill-conditioned, its closed-form
circles many mm / degrees off though the points fit.  Where the seen arc's two outer ends are the needle's tail and
tip (an arc in two pieces, the tissue hiding the wire between them; or a whole one) they fix the family's free
direction: both lie on the circle ``needle.arc`` apart (a diameter for a 180 deg needle).  So the circle (5 dof, the
radius known) and the needle's turn in its plane (where its tail lies) are fitted to the centre line's Sampson
distances and to the two ends as point terms (the needle model's end on the candidate circle projected into the
image against the seen end: px, the seen ends' own error at every tilt of the plane; their misses in the plane
grow as 1 / cos of its tilt from the ray), both ends' orders tried.  Whether the outer ends are the needle's, or
where the tissue cuts the wire, is not seen in the image (both end against tissue): the fit tests it, by how far it
must leave the ends from the model's (``end_miss_px``: the largest end residual).  Written by hand: a 6-parameter
least squares on the tracker's own Levenberg-Marquardt loop (``refine.levenberg_marquardt``), whose batched
evaluations scipy does not take.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from surgapp.vision.circle_pose import CirclePose, circle_conics, conic_distances, cross3, plane_basis
from surgapp_needle_ar.disambiguation import backproject
from surgapp_needle_ar import refine as _refine
from surgapp_needle_ar.refine import levenberg_marquardt, turned_normals

SIGMA_PX = _refine.refine.__kwdefaults__["sigma_px"]  # the centre line's Sampson distances' weight (px): refine's
FD_STEP = np.concatenate([_refine.FD_STEP, [1e-6]])  # refine's steps (m centre, rad the normal's turn), the tail's
# angle's as the normal's (rad: the same arc length along the needle's 8.5 mm as a turn of the plane)
ITERATIONS = 30  # Levenberg-Marquardt's cap, not its stop: the ends fits converge (cost moving < 1e-4 of itself) in
# 3-4 steps on tests/needle_ar/test_cut_ends.py's 24 fits, bench/needle.py's frame 11's two in 8 / 9 evaluations


@dataclass(frozen=True)
class EndsFit:
    """A circle fitted to a centre line with the needle's tail and tip at its seen ends: the pose, its 5x5
    covariance (centre m; the normal's small rotation rad about ``plane_basis(pose.normal)``'s u, v: as
    ``band_pose.offset``), the centre line's RMS Sampson distance (px), the largest end residual (px: the model's
    end projected against the seen end) and the fit's cost (squared normalised residuals)."""

    pose: CirclePose
    covariance: np.ndarray
    centre_rms_px: float
    end_miss_px: float
    cost: float


def ends_fit(start: CirclePose, points: np.ndarray, ends: np.ndarray, K: np.ndarray, radius: float, arc: float, *,
             sigma_end_px: float) -> EndsFit | None:
    """The circle through the centre line ``points`` (undistorted px) whose needle has its tail and tip at the
    two ``ends`` (undistorted px; either order), from ``start`` (a closed-form candidate); the ends weighted by
    ``sigma_end_px`` (their image error).  The better of the two orders; None when neither converges in front of
    the camera."""
    best = None
    for order in ((0.0, arc), (arc, 0.0)):
        out = _fit(start, points, ends, np.array(order), K, radius, sigma_end_px)
        if out is not None and (best is None or out.cost < best.cost):
            best = out
        if abs(arc - math.pi) < 1e-9:  # a half circle: the two orders are the same constraint
            break
    return best


def _fit(start: CirclePose, points: np.ndarray, ends: np.ndarray, phis: np.ndarray, K: np.ndarray, radius: float,
         sigma_end_px: float) -> EndsFit | None:
    """One order of the ends (``phis``: their angles along the needle from its tail)."""
    pts = np.asarray(points, dtype=float)
    K = np.asarray(K, dtype=float)
    n0 = start.normal / np.linalg.norm(start.normal)
    residuals, psi0 = _residuals(start.center, n0, pts, ends, phis, K, radius, sigma_end_px)
    x, _, _ = levenberg_marquardt(residuals, np.concatenate([start.center, [0.0, 0.0, psi0]]), FD_STEP, ITERATIONS)
    u0, v0 = plane_basis(n0)
    pose = CirclePose(x[:3].copy(), turned_normals(x[None], n0, u0, v0)[0], radius)
    if not pose.center[2] > 1e-3:
        return None
    if pose.normal @ pose.center > 0:  # (the normal toward the camera, as ``circle_poses`` gives it)
        pose = CirclePose(pose.center, -pose.normal, radius)
        phis = -phis  # about the flipped normal the needle's angles run the other way
    # the covariance about the fit itself (the normal's turn in its own plane basis, as the offsets are read); the
    # tail's angle is re-read where the first end's ray meets the fitted plane, not kept from the fit: the whole
    # tangential misfit lands on the second end (at the fitted angle the wrong readings' misses halve too and pass
    # END_MISS_PX: MEASUREMENTS, session 18, the ends fit's miss in the image)
    n1 = pose.normal
    res1, psi1 = _residuals(pose.center, n1, pts, ends, phis, K, radius, sigma_end_px)
    x1 = np.concatenate([pose.center, [0.0, 0.0, psi1]])
    R = res1(np.vstack([x1, x1 + np.diag(FD_STEP)]))
    r, J = R[0], ((R[1:] - R[0]) / FD_STEP[:, None]).T
    if not np.all(np.isfinite(J)):
        return None
    m = len(pts)
    dof = max(len(r) - 6, 1)
    scale = max(1.0, float(r @ r) / dof)  # residuals wider than their weights: the covariance grows with them
    try:
        C = np.linalg.inv(J.T @ J)[:5, :5] * scale  # the tail's angle marginalised out
    except np.linalg.LinAlgError:
        return None
    cl = r[:m] * SIGMA_PX
    miss = r[m:].reshape(-1, 2) * sigma_end_px
    return EndsFit(pose, C, float(np.sqrt(np.mean(cl * cl))), float(np.max(np.linalg.norm(miss, axis=1))),
                   float(r @ r))


def _residuals(center: np.ndarray, n0: np.ndarray, pts: np.ndarray, ends: np.ndarray, phis: np.ndarray,
               K: np.ndarray, radius: float, sigma_end_px: float):
    """The residual function over (B, 6) parameter sets (centre; the normal's turn from ``n0``; the tail's angle in
    ``plane_basis(n0)``) and the tail's angle that puts the first end where ``center`` / ``n0``'s plane sees it."""
    u0, v0 = plane_basis(n0)
    seen = np.asarray(ends, dtype=float)
    KT = np.asarray(K, dtype=float).T
    X0 = backproject(ends[:1], CirclePose(center, n0, radius), K)[0] - center
    psi0 = math.atan2(float(X0 @ v0), float(X0 @ u0)) - float(phis[0])

    def residuals(X: np.ndarray) -> np.ndarray:
        C = X[:, :3]
        N = turned_normals(X, n0, u0, v0)
        with np.errstate(all="ignore"):
            r = conic_distances(circle_conics(C, N, radius, K), pts) / SIGMA_PX
            out = np.concatenate([r, end_terms(C, N, X[:, 5])], axis=1)
        return np.where(np.isfinite(out) & (C[:, 2:3] > 1e-4), out, 1e3)  # (also a model end behind the camera)

    def end_terms(C: np.ndarray, N: np.ndarray, psi: np.ndarray) -> np.ndarray:
        """(B, 2 E) the ends' misses in the image (/ ``sigma_end_px``): each parameter set's model end projected
        with ``K`` against the seen end (px), all rows at once (a per-row loop was ~90 % of an ends fit).  In the
        image, not in the needle's plane: an image error of d px moves the ray's cut by d z / (f cos alpha) with
        the plane alpha from the ray, so an in-plane miss is the ends' image error only face-on."""
        # the in-plane basis carried along the normal's turn (the nearest to n0's: the tail's angle stays put)
        u = u0 - np.dot(N, u0)[:, None] * N
        u /= np.sqrt(np.add.reduce(u * u, axis=1, keepdims=True))
        v = cross3(N, u)
        ang = psi[:, None] + phis  # (B, E)
        model = C[:, None, :] + radius * (np.cos(ang)[:, :, None] * u[:, None, :] +
                                          np.sin(ang)[:, :, None] * v[:, None, :])
        h = model @ KT  # (B, E, 3)
        z = h[:, :, 2:]
        px = np.where(z > 1e-9, h[:, :, :2] / np.where(z > 1e-9, z, 1.0), np.nan)  # behind the camera: no image
        return ((px - seen[None]) / sigma_end_px).reshape(len(C), -1)

    return residuals, psi0
