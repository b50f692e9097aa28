"""Least-squares fits of 3D primitives to measured points: plane, line, sphere, circle.

Used to recover joint axes from tracked-marker sweeps (paper 004 IV-C: an arc per revolute joint ->
circle, wrist sweeps -> spheres, sphere centres or an insertion -> line).  Each fit returns a frozen
result with the residual RMS (m) of the *geometric* distances, so a sweep that does not look like its
primitive is visible in the number.  Plane and line are the closed-form total least squares (SVD of the
centred points); sphere and circle start from the algebraic (Kasa) solution and are refined on the
geometric distances with ``scipy.optimize.least_squares``.  Written here because scikit-spatial fits
spheres and circles only algebraically and has no 3D circle; numpy/scipy do the numerical work.

Orientation: with ``ordered=True`` (points in the order of increasing joint value) a circle's normal
follows the right-hand rule of the motion and a line's direction points from the first to the last
point, which is what rebuilding joint axes needs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from surgapp.errors import SurgappError


class FitError(ValueError, SurgappError):
    """Too few points, or points too degenerate for the primitive (the message says which)."""


@dataclass(frozen=True)
class PlaneFit:
    point: np.ndarray  # (3,) the centroid, on the plane
    normal: np.ndarray  # (3,) unit
    rms: float  # RMS point-to-plane distance (m)
    n: int

    def distances(self, points: np.ndarray) -> np.ndarray:
        """Signed distances of points (N, 3) from the plane along the normal."""
        return (np.asarray(points, float) - self.point) @ self.normal


@dataclass(frozen=True)
class LineFit:
    point: np.ndarray  # (3,) the centroid, on the line
    direction: np.ndarray  # (3,) unit
    rms: float  # RMS point-to-line distance (m)
    n: int

    def distances(self, points: np.ndarray) -> np.ndarray:
        """Distances of points (N, 3) from the line."""
        d = np.asarray(points, float) - self.point
        return np.linalg.norm(d - np.outer(d @ self.direction, self.direction), axis=1)


@dataclass(frozen=True)
class SphereFit:
    centre: np.ndarray  # (3,)
    radius: float
    rms: float  # RMS of |p - centre| - radius (m)
    n: int


@dataclass(frozen=True)
class CircleFit:
    centre: np.ndarray  # (3,)
    normal: np.ndarray  # (3,) unit, the axis through the centre
    radius: float
    rms: float  # RMS 3D distance of the points from the circle (m)
    rms_plane: float  # RMS distance from the circle's plane (m)
    arc_deg: float  # the angle the points span about the centre
    n: int


def _points(points: np.ndarray, minimum: int, what: str) -> np.ndarray:
    P = np.asarray(points, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3:
        raise FitError(f"{what} fit: expected an (N, 3) array of points, got shape {P.shape}")
    if not np.all(np.isfinite(P)):
        raise FitError(f"{what} fit: the points contain NaN or infinite values")
    if len(P) < minimum:
        raise FitError(f"{what} fit: needs at least {minimum} points, got {len(P)}")
    return P


def _principal(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centroid, singular values and right singular vectors (rows, largest first) of the centred points."""
    c = P.mean(axis=0)
    _, s, Vt = np.linalg.svd(P - c, full_matrices=False)
    return c, s, Vt


def _rms(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(r)))) if r.size else 0.0


def fit_plane(points: np.ndarray) -> PlaneFit:
    """Total-least-squares plane through >= 3 non-collinear points."""
    P = _points(points, 3, "plane")
    c, s, Vt = _principal(P)
    if s[1] < 1e-9 * max(s[0], 1e-300):
        raise FitError("plane fit: the points are collinear (or identical); a plane needs a 2D spread")
    normal = Vt[2]
    return PlaneFit(point=c, normal=normal, rms=_rms((P - c) @ normal), n=len(P))


def fit_line_3d(points: np.ndarray, *, ordered: bool = False) -> LineFit:
    """Total-least-squares line through >= 2 distinct points (direction first -> last when ``ordered``)."""
    P = _points(points, 2, "line")
    c, s, Vt = _principal(P)
    if s[0] < 1e-12:
        raise FitError("line fit: all points are identical; a line needs at least two distinct points")
    d = Vt[0]
    if ordered and (P[-1] - P[0]) @ d < 0:
        d = -d
    fit = LineFit(point=c, direction=d, rms=0.0, n=len(P))
    return LineFit(point=c, direction=d, rms=_rms(fit.distances(P)), n=len(P))


def fit_sphere(points: np.ndarray) -> SphereFit:
    """Geometric least-squares sphere through >= 4 non-coplanar points."""
    P = _points(points, 4, "sphere")
    _, s, _ = _principal(P)
    if s[2] < 1e-7 * s[0]:
        raise FitError("sphere fit: the points are coplanar; sweep two joints so they cover a patch of sphere")
    # Kasa: |p|^2 = 2 c.p + (r^2 - |c|^2), linear in (c, k)
    A = np.column_stack([2 * P, np.ones(len(P))])
    sol, *_ = np.linalg.lstsq(A, np.sum(P * P, axis=1), rcond=None)
    c0 = sol[:3]
    r0 = float(np.sqrt(max(sol[3] + c0 @ c0, 0.0)))

    def residuals(x: np.ndarray) -> np.ndarray:
        return np.linalg.norm(P - x[:3], axis=1) - x[3]

    res = least_squares(residuals, np.append(c0, r0), method="lm")
    return SphereFit(centre=res.x[:3].copy(), radius=abs(float(res.x[3])), rms=_rms(residuals(res.x)), n=len(P))


def fit_circle_3d(points: np.ndarray, *, ordered: bool = False) -> CircleFit:
    """Geometric least-squares circle in 3D through >= 3 non-collinear points (an arc is enough).

    The plane comes first (SVD), then the circle in it (Kasa), then centre, radius and normal are
    refined together on the 3D point-to-circle distances.  ``ordered``: the normal follows the
    right-hand rule of the points' order.
    """
    P = _points(points, 3, "circle")
    plane = fit_plane(P)
    u = np.cross(plane.normal, [1.0, 0.0, 0.0])
    if np.linalg.norm(u) < 0.1:
        u = np.cross(plane.normal, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(plane.normal, u)
    xy = np.column_stack([(P - plane.point) @ u, (P - plane.point) @ v])
    A = np.column_stack([2 * xy, np.ones(len(P))])
    sol, *_ = np.linalg.lstsq(A, np.sum(xy * xy, axis=1), rcond=None)
    c0 = plane.point + sol[0] * u + sol[1] * v
    r0 = float(np.sqrt(max(sol[2] + sol[:2] @ sol[:2], 0.0)))
    n0 = plane.normal

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        # normal as n0 tilted by (a, b) along u, v: two parameters, no gauge freedom
        n = n0 + x[3] * u + x[4] * v
        return x[:3], n / np.linalg.norm(n), x[5]

    def distances(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, n, r = unpack(x)
        d = P - c
        h = d @ n
        radial = np.linalg.norm(d - np.outer(h, n), axis=1)
        return radial - r, h

    def residuals(x: np.ndarray) -> np.ndarray:  # squared sum = squared 3D distances to the circle
        return np.concatenate(distances(x))

    res = least_squares(residuals, np.concatenate([c0, [0.0, 0.0], [r0]]), method="lm")
    c, n, r = unpack(res.x)
    radial, h = distances(res.x)
    if ordered:
        turn = np.cross(P[:-1] - c, P[1:] - c).sum(axis=0)
        if turn @ n < 0:
            n = -n
    ang = np.arctan2((P - c) @ v, (P - c) @ u)
    arc = float(np.degrees(np.ptp(np.unwrap(ang)))) if ordered else float(np.degrees(_arc_span(ang)))
    return CircleFit(centre=c.copy(), normal=n, radius=abs(float(r)), rms=_rms(np.hypot(radial, h)),
                     rms_plane=_rms(h), arc_deg=arc, n=len(P))


def _arc_span(angles: np.ndarray) -> float:
    """The smallest arc (rad) containing all angles (unordered points)."""
    a = np.sort(np.mod(angles, 2 * np.pi))
    gaps = np.diff(np.append(a, a[0] + 2 * np.pi))
    return float(2 * np.pi - gaps.max())
