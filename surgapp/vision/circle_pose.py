"""The 3D pose of a circle of known radius from its image ellipse: the closed form with both solutions.

A circle's perspective image is an ellipse; the ellipse and the camera centre span an oblique cone, and
exactly two planes cut that cone in a circle (Safaee-Rad et al. 1992; Shiu & Ahmad).  Each gives one
centre and one normal; both project to the same ellipse, so the image alone cannot tell them apart.

Written by hand because no maintained library exposes the cone decomposition (OpenCV, scikit-image and
scikit-surgery fit ellipses but stop there).  The ellipse must be in *undistorted* pixels (``K`` maps
the normalised image to them): undistort the points first, then fit.

Conventions: camera frame (OpenCV: z forward), metres.  A normal is a plane's line direction: its sign is
arbitrary, ``normal_angle`` compares them as lines (0-90 degrees).  Each returned normal is chosen to
point toward the camera (``n . C < 0``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

_dot = np.ndarray.dot  # for 1-D and 2-D operands: the same BLAS call and bits as ``@``, without the matmul ufunc's
# dispatch (~0.4 us a small product; a stacked product stays ``@``); the method rather than ``np.dot``: the same C routine
# (``PyArray_MatrixProduct2``) without the array-function dispatch's Python-level dispatcher (~0.6 us a call, ~60 calls a
# tracked frame); its first operand must be an ndarray


@dataclass(frozen=True)
class Ellipse:
    """An image ellipse: centre (px), semi-axes a >= b (px), tilt of the major axis from the x axis (deg)."""

    cx: float
    cy: float
    a: float
    b: float
    theta_deg: float

    @classmethod
    def from_cv(cls, box: tuple) -> "Ellipse":
        """From ``cv2.fitEllipse*``'s ``((cx, cy), (full_w, full_h), angle_deg)`` (full axes, any order)."""
        (cx, cy), (w, h), angle = box
        if w >= h:
            return cls(float(cx), float(cy), float(w) / 2, float(h) / 2, float(angle) % 180.0)
        return cls(float(cx), float(cy), float(h) / 2, float(w) / 2, (float(angle) + 90.0) % 180.0)

    @property
    def center(self) -> np.ndarray:
        return np.array([self.cx, self.cy])

    def conic(self) -> np.ndarray:
        """The symmetric 3x3 conic C with [x y 1] C [x y 1]^T = 0 on the ellipse (pixels)."""
        t = math.radians(self.theta_deg)
        c, s = math.cos(t), math.sin(t)
        # q = R^T (p - centre): coordinates along the major and minor axes
        A = np.array([[c, s, -(c * self.cx + s * self.cy)],
                      [-s, c, -(-s * self.cx + c * self.cy)],
                      [0.0, 0.0, 1.0]])
        D = np.zeros((3, 3))  # (np.diag's matrix without its wrapper; np.dot: ``@``'s BLAS calls and bits)
        D[0, 0], D[1, 1], D[2, 2] = 1.0 / self.a ** 2, 1.0 / self.b ** 2, -1.0
        return _dot(_dot(A.T, D), A)

    def points(self, n: int = 64) -> np.ndarray:
        """``n`` points on the ellipse (px), (n, 2)."""
        phi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
        t = math.radians(self.theta_deg)
        R = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
        return (R @ np.vstack([self.a * np.cos(phi), self.b * np.sin(phi)])).T + self.center


@dataclass(frozen=True)
class CirclePose:
    """A circle in the camera frame: centre (m), unit plane normal (toward the camera), radius (m)."""

    center: np.ndarray
    normal: np.ndarray
    radius: float

    def points(self, angles: np.ndarray, ref: np.ndarray | None = None) -> np.ndarray:
        """Points on the circle at ``angles`` (rad) measured from ``ref`` (a direction in its plane)."""
        u, v = plane_basis(self.normal, ref)
        a = np.asarray(angles, dtype=float)[:, None]
        return self.center + self.radius * (np.cos(a) * u + np.sin(a) * v)


def plane_basis(normal: np.ndarray, ref: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal (u, v) spanning the plane of ``normal``, u along ``ref`` projected into it (u x v = n).
    On Python scalars: the same IEEE operations as the numpy form (3-vector dot products sum in order), at a
    fifth of its per-call cost (the needle tracker asks several times a frame)."""
    n0, n1, n2 = np.asarray(normal, dtype=float).tolist()
    k = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2) or math.nan  # (a zero vector: nan, as numpy's 0 / 0)
    n0, n1, n2 = n0 / k, n1 / k, n2 / k
    r0, r1, r2 = (1.0, 0.0, 0.0) if ref is None else np.asarray(ref, dtype=float).tolist()
    d = r0 * n0 + r1 * n1 + r2 * n2
    u0, u1, u2 = r0 - d * n0, r1 - d * n1, r2 - d * n2
    m = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    if m < 1e-9:
        d = 0.0 * n0 + 1.0 * n1 + 0.0 * n2
        u0, u1, u2 = 0.0 - d * n0, 1.0 - d * n1, 0.0 - d * n2
        m = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    m = m or math.nan
    u0, u1, u2 = u0 / m, u1 / m, u2 / m
    return np.array([u0, u1, u2]), np.array([n1 * u2 - n2 * u1, n2 * u0 - n0 * u2, n0 * u1 - n1 * u0])


def norm3(v: np.ndarray) -> float:
    """The length of one float 3-vector: ``np.linalg.norm``'s own arithmetic (sqrt of the dot product, the
    same bits) without its ~1.5 us of argument handling (called ~30 times a tracked frame)."""
    return math.sqrt(_dot(v, v) if isinstance(v, np.ndarray) else np.dot(v, v))


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross products of 3-vectors: one pair (3,), or row by row (B, 3) with either side broadcast
    (``np.cross`` costs ~15 us of axis handling; one pair is fastest on scalars, rows by ``take`` along the last axis:
    the fancy index ``a[..., _NEXT]``'s elements, C-ordered where the index left the last axis outermost in memory, so
    the products that follow run on contiguous rows: 1.8 % fewer instructions in a frame of bench/needle.py)."""
    if _ndim(a) == 1 and _ndim(b) == 1:  # on Python scalars (the same IEEE products, ~2x faster)
        a0, a1, a2 = a.tolist() if isinstance(a, np.ndarray) else a
        b0, b1, b2 = b.tolist() if isinstance(b, np.ndarray) else b
        return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])
    a, b = np.asarray(a), np.asarray(b)
    return a.take(_NEXT, axis=-1) * b.take(_PREV, axis=-1) - a.take(_PREV, axis=-1) * b.take(_NEXT, axis=-1)


_NEXT, _PREV = np.array([1, 2, 0]), np.array([2, 0, 1])


def _ndim(a) -> int:
    """``np.ndim(a)``, an array's own attribute read without the function's dispatch."""
    return a.ndim if isinstance(a, np.ndarray) else np.ndim(a)


def circle_poses(ellipse: Ellipse | np.ndarray, K: np.ndarray, radius: float) -> tuple[CirclePose, CirclePose]:
    """Both circles of ``radius`` (m) whose image under the pinhole ``K`` is ``ellipse`` (an Ellipse or a
    3x3 pixel conic).  ValueError when the conic is not a real ellipse in front of the camera."""
    if radius <= 0:
        raise ValueError(f"circle radius must be positive, got {radius}")
    C = ellipse.conic() if isinstance(ellipse, Ellipse) else np.asarray(ellipse, dtype=float)
    K = np.asarray(K, dtype=float)
    Q = _dot(_dot(K.T, C), K)  # the cone X^T Q X = 0 in camera coordinates
    Q = (Q + Q.T) / 2
    w, V = np.linalg.eigh(Q)
    l3, l2, l1 = w.tolist()
    if (l3 > 0) + (l2 > 0) + (l1 > 0) == 1:  # two positive, one negative eigenvalue: flip the sign so
        w, V = -w[::-1], V[:, ::-1]
        l3, l2, l1 = w.tolist()
    if not (l3 < 0 < l2 <= l1):
        raise ValueError("the conic is not an ellipse seen by this camera (cone eigenvalues have one sign)")
    # l1 >= l2 > 0 > l3
    e3, e1 = V[:, 0], V[:, 2]
    g1 = math.sqrt(max(l1 - l2, 0.0) / (l1 - l3))
    g3 = math.sqrt((l2 - l3) / (l1 - l3))
    Qinv = np.linalg.inv(Q)
    out = []
    for s in (1.0, -1.0):
        n = s * g1 * e1 + g3 * e3
        n /= norm3(n)
        c = _dot(Qinv, n) / _dot(_dot(n, Qinv), n)  # the section's centre at unit plane distance (n . c = 1)
        scale = radius / math.sqrt(max(-_dot(_dot(c, Q), c) / l2, 1e-300))
        c = c * scale
        if c[2] < 0:
            c = -c
        if _dot(n, c) > 0:
            n = -n
        out.append(CirclePose(c, n, float(radius)))
    return out[0], out[1]


def fit_ellipse(points_px: np.ndarray) -> Ellipse:
    """Fitzgibbon's direct least-squares ellipse (``cv2.fitEllipseDirect``) of (N >= 5, 2) points."""
    pts = np.asarray(points_px, dtype=np.float32).reshape(-1, 2)
    if len(pts) < 5:
        raise ValueError(f"an ellipse fit needs at least 5 points, got {len(pts)}")
    e = Ellipse.from_cv(cv2.fitEllipseDirect(pts))
    if not (math.isfinite(e.cx) and math.isfinite(e.cy) and math.isfinite(e.a) and math.isfinite(e.b) and e.b > 0):
        raise ValueError("the points do not determine an ellipse")
    return e


def normal_angle(n1: np.ndarray, n2: np.ndarray) -> float:
    """Angle between two plane normals as lines (rad, 0..pi/2) (on Python scalars, the numpy form's operations)."""
    a0, a1, a2 = np.asarray(n1, dtype=float).tolist()
    b0, b1, b2 = np.asarray(n2, dtype=float).tolist()
    ka = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2) or math.nan  # (a zero vector: nan, as numpy's 0 / 0)
    kb = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2) or math.nan
    a0, a1, a2, b0, b1, b2 = a0 / ka, a1 / ka, a2 / ka, b0 / kb, b1 / kb, b2 / kb
    c0, c1, c2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    return float(math.atan2(math.sqrt(c0 * c0 + c1 * c1 + c2 * c2), abs(a0 * b0 + a1 * b1 + a2 * b2)))


def circle_conic(pose: CirclePose, K: np.ndarray) -> np.ndarray:
    """The image conic (pinhole px) of a circle: H^-T diag(1, 1, -1) H^-1 with H = K [r u, r v, C]
    (``circle_conics``' arithmetic on one circle, without the batch's broadcasting: ~3x faster)."""
    n = np.asarray(pose.normal, dtype=float)
    n = n / norm3(n)
    ref = _X_AXIS if abs(n[0]) < 0.9 else _Y_AXIS
    u = ref - float(np.add.reduce(ref * n)) * n  # (np.sum's reduction without its wrapper)
    u /= math.sqrt(float(np.add.reduce(u * u)))
    M = np.empty((3, 3))
    M[:, 0], M[:, 1], M[:, 2] = pose.radius * u, pose.radius * cross3(n, u), pose.center
    Hi = np.linalg.inv(_dot(np.asarray(K, dtype=float), M))
    return _dot(Hi.T, _CONIC_SIGNS[:, None] * Hi)


def circle_conics(centers: np.ndarray, normals: np.ndarray, radius: float, K: np.ndarray) -> np.ndarray:
    """The image conics (B, 3, 3) of B circles of one radius, centres and unit normals (B, 3):
    ``circle_conic`` of each (a refinement's Jacobian columns are one call)."""
    N = np.asarray(normals, dtype=float)
    ref = np.where(np.abs(N[:, :1]) < 0.9, _X_AXIS, _Y_AXIS)
    U = ref - np.add.reduce(ref * N, axis=1, keepdims=True) * N
    U /= np.sqrt(np.add.reduce(U * U, axis=1, keepdims=True))
    M = np.empty((len(N), 3, 3))
    M[:, :, 0], M[:, :, 1], M[:, :, 2] = radius * U, radius * cross3(N, U), centers
    Hi = np.linalg.inv(np.asarray(K, dtype=float) @ M)
    return np.transpose(Hi, (0, 2, 1)) @ (_CONIC_SIGNS[None, :, None] * Hi)


_X_AXIS, _Y_AXIS, _CONIC_SIGNS = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), np.array([1.0, 1.0, -1.0])


def conic_distances(C: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Signed Sampson distances (px) of points (N, 2) to the conic C (3, 3), the first-order geometric
    distance: (N,); or to each of a batch of conics (B, 3, 3): (B, N)."""
    pts = np.asarray(points, dtype=float)
    h = np.empty((len(pts), 3))
    h[:, :2], h[:, 2] = pts, 1.0
    T = _dot(h, C) if np.ndim(C) == 2 else h @ C  # h^T C for each point (C symmetric: the gradient of h^T C h is
    # 2 (C h)[:2])
    q = np.add.reduce(T * h, axis=-1)
    return q / np.maximum(2 * np.hypot(T[..., 0], T[..., 1]), 1e-12)


def project_center(pose: CirclePose, K: np.ndarray) -> np.ndarray:
    """The pinhole image (px) of the circle's centre."""
    x = _dot(np.asarray(K, dtype=float), pose.center)
    return x[:2] / x[2]
