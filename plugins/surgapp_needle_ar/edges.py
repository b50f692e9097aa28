"""Ours: the needle's pose fitted to the wire's two outline edges instead of to its centre line.

The wire is a tube of radius rho = wire / 2 about the needle's circle.  Seen from the camera, its outline is
two curves: the points P + rho d of the tube whose viewing ray grazes it (d across the wire's tangent t,
with (P + rho d) . d = 0).  A circle pose (centre, normal; radius known) therefore predicts both edges, and
their separation carries the depth the centre line cannot (the image width of a 1 mm wire at the needle's
distance).  Each edge is measured at sub-pixel precision as the extremum of the "greenness" profile's
derivative along the predicted outline's normal (the half-way point of a blurred step for any symmetric
blur, so defocus does not shift it); the pose is then the Gauss-Newton / Levenberg-Marquardt minimum of the
edge points' distances to the predicted outline (their normal offsets), re-measured around the new
prediction once it has moved.  A whole arc is fitted with the tube's radius free (its ellipse fixes the
depth; a bias of the edges' separation, from blur, shading or the renderer, would otherwise become a depth
error: 2 % of the width is 1 mm at 50 mm) and the radius it shows is learned (``WireWidth``); a cut arc is
fitted with that radius fixed, where the separation is what pins the family of circles a short arc leaves.
Measured on needle-sim's suturing (58 mm, ~70 px radius): whole arcs 0.51 mm / 2.5 deg on the mask's centre
line -> 0.16 mm / 1.0 deg on the edges; tested against ray-cast tube images (tests/needle_ar/test_edges.py).

Written by hand because no library fits a projected tube outline: it is the moving-edges idea (measure along
the normals of a predicted contour, fit the model) applied to this model's five degrees of freedom.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from surgapp.vision.circle_pose import CirclePose, cross3, plane_basis
from surgapp_needle_ar.refine import (FD_STEP, fit_rms, levenberg_marquardt, prior_residuals, prior_terms,
                                     turned_normals)

_MIN_STEP = np.array([1e-6, 1e-6, 1e-6, 2e-5, 2e-5])  # converged: m (centre), rad (normal)
SAMPLE_PX = 0.5  # profile sample spacing along the normal (px)
MAX_EDGE_RMS_PX = 1.0  # an edge fit whose edge points lie farther off (RMS) is not taken (right fits: 0.2-0.6)
MAX_CENTRE_LINE_RISE_PX = 0.5  # ... nor one that moves the seen centre line's RMS up by more than this


@dataclass(frozen=True)
class EdgeFit:
    """The edge-fitted pose, the edge points used (undistorted px, (M, 2)), their side (+1 / -1), their
    angles on the circle (rad, in the pose's ``plane_basis(normal, ref)``), the RMS normal offset (px) and
    how many edge samples were measured / kept."""

    pose: CirclePose
    points: np.ndarray
    sides: np.ndarray
    angles: np.ndarray
    rms_px: float
    measured: int
    kept: int
    rho: float = math.nan  # the tube radius the outline was fitted with (m; fitted with ``free_width``)


@dataclass(frozen=True)
class EdgeImage:
    """The scalar the edges are measured in over a region of the frame: G - (R + B) / 2 (float32 grey levels;
    the green wire is bright, the red organ, the dark background, the grey gripper and white highlights are
    not), smoothed by a Gaussian of ``sigma`` px, and the region's top-left corner (x0, y0) in the frame."""

    values: np.ndarray
    x0: int
    y0: int


def edge_image(image: np.ndarray, box: tuple[int, int, int, int] | None = None, sigma: float = 1.5) -> EdgeImage:
    """The ``EdgeImage`` of a BGR frame inside ``box`` (x0, y0, x1, y1; None: all of it).  Why smoothed: the
    renderer's and many sensors' edges are aliased (a staircase whose phase shifts an edge by up to half a
    pixel over long stretches); a symmetric blur averages it along the edge and moves no edge of a wire much
    wider than it (measured on the sim's frames: whole-arc suturing poses 0.23 -> 0.17 mm from sigma 1 to
    1.5)."""
    h, w = image.shape[:2]
    x0, y0, x1, y1 = (0, 0, w, h) if box is None else box
    x0, y0, x1, y1 = max(int(x0), 0), max(int(y0), 0), min(int(x1), w), min(int(y1), h)
    b, g, r = cv2.split(image[y0:y1, x0:x1].astype(np.float32))
    v = g - 0.5 * (r + b)
    if sigma > 0:
        v = cv2.GaussianBlur(v, (0, 0), sigma)
    return EdgeImage(v, x0, y0)


def outline(centers: np.ndarray, normals: np.ndarray, radius: float, rho, angles: np.ndarray,
            ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both outline points of the tube (camera frame, m) at ``angles`` of B circles: (B, 2, N, 3), and the
    circle's axis points (B, N, 3).  Side +1 is index 0.  The in-plane basis follows ``ref`` (u along it);
    ``rho`` (m) is one tube radius or one per circle (B,)."""
    C = np.asarray(centers, dtype=float)
    N = np.asarray(normals, dtype=float)
    U = ref[None, :] - np.sum(ref[None, :] * N, axis=1, keepdims=True) * N
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    V = cross3(N, U)
    c, s = np.cos(angles)[None, :, None], np.sin(angles)[None, :, None]
    P = C[:, None, :] + radius * (c * U[:, None, :] + s * V[:, None, :])  # (B, N, 3)
    t = -s * U[:, None, :] + c * V[:, None, :]
    w = P - np.sum(P * t, axis=2, keepdims=True) * t
    D = np.linalg.norm(w, axis=2, keepdims=True)
    e1 = w / D
    e2 = cross3(t, e1)
    rho = np.reshape(rho, (-1, 1, 1)) if np.ndim(rho) else rho
    k = rho / D
    a, b = -k, np.sqrt(np.maximum(1 - k * k, 0.0))
    Q = np.stack([P + rho * (a * e1 + b * e2), P + rho * (a * e1 - b * e2)], axis=1)
    return Q, P


def measure_edges(green: EdgeImage, lens, pose: CirclePose, rho: float, angles: np.ndarray, ref: np.ndarray,
                  search_px: float = 4.0, min_step: float = 6.0) -> np.ndarray:
    """The wire's edges seen near the pose's predicted outline at ``angles``: for each angle and side, the
    sub-pixel extremum of the greenness profile's derivative within ``search_px`` of the prediction along its
    normal (leaving the wire on the outward side, entering it on the other).  Returns distorted px (2, N, 2)
    (nan where no edge: the extremum at the search's end, or weaker than ``min_step`` grey levels per px)."""
    Q, _ = outline(pose.center[None], pose.normal[None], pose.radius, rho, angles, ref)
    n = len(angles)
    q = lens.project(Q[0].reshape(-1, 3)).reshape(2, n, 2)
    m = q[0] - q[1]
    m /= np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-9)  # from side -1 to side +1
    ts = np.arange(-search_px, search_px + 1e-9, SAMPLE_PX)
    out = np.full((2, n, 2), np.nan)
    for side, sign in ((0, -1.0), (1, 1.0)):  # leaving the wire: greenness falls along +m on side +1
        pts = q[side][:, None, :] + ts[None, :, None] * m[:, None, :]  # (n, T, 2)
        prof = cv2.remap(green.values, (pts[..., 0] - green.x0).astype(np.float32),
                         (pts[..., 1] - green.y0).astype(np.float32), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))
        d = sign * np.diff(prof, axis=1) / SAMPLE_PX  # positive at the wanted edge
        d = np.where(np.isfinite(d), d, -np.inf)
        j = np.argmax(d, axis=1)
        ok = (j > 0) & (j < d.shape[1] - 1)
        jj = np.clip(j, 1, d.shape[1] - 2)
        rows = np.arange(n)
        y0, y1, y2 = d[rows, jj - 1], d[rows, jj], d[rows, jj + 1]
        ok &= np.isfinite(y0) & np.isfinite(y2) & (y1 >= min_step)
        with np.errstate(invalid="ignore", divide="ignore"):  # no edge (-inf) rows are dropped by ``ok``
            den = y0 - 2 * y1 + y2
            off = np.where(np.abs(den) > 1e-12, 0.5 * (y0 - y2) / np.where(den == 0, 1, den), 0.0)
        t_edge = ts[0] + (jj + 0.5 + np.clip(off, -0.5, 0.5)) * SAMPLE_PX
        e = q[side] + t_edge[:, None] * m
        out[side][ok] = e[ok]
    return out


def fit_edges(green: EdgeImage, lens, pose: CirclePose, rho: float, angles: np.ndarray, *,
              rounds: int = 3, iterations: int = 4, search_px: float = 6.0, prior=None, sigma_px: float = 0.5,
              lateral: float = 1.0, free_width: bool = False, max_angles: int = 40) -> EdgeFit:
    """The circle (5 dof, radius known; with ``free_width`` also the tube's radius) whose tube outline best
    explains the wire's measured edges at ``angles`` (rad, in ``plane_basis(pose.normal)``; at most
    ``max_angles`` of them, evenly picked), starting from ``pose``: ``rounds`` of (measure the edges within
    ``search_px`` of the current prediction, halved each round down to 2 px; Levenberg-Marquardt on their
    offsets along the outline's normals), stopping early when a round moves the circle by less than 10 um,
    and once more without the last round's outliers.  With a ``prior`` (a continuity Prediction) its centre (across the line of
    sight / ``lateral``) and normal terms are added as in ``refine.refine``.  ValueError when fewer than 10
    edge points are found."""
    K = np.asarray(lens.K, dtype=float)
    ref = plane_basis(pose.normal)[0]
    if len(angles) > max_angles:
        angles = angles[np.round(np.linspace(0, len(angles) - 1, max_angles)).astype(int)]
    cur, rho_fit = pose, rho
    measured = kept = 0
    for k in range(rounds):
        edges = measure_edges(green, lens, cur, rho_fit, angles, ref, search_px=max(search_px / 2 ** k, 2.0))
        ok = np.isfinite(edges[..., 0])
        measured = int(ok.sum())
        if measured < 10:
            raise ValueError(f"only {measured} wire edge points found")
        side_idx, ang_idx = np.nonzero(ok)
        data = _EdgeData(lens.undistort(edges[ok]), 1.0 - 2.0 * side_idx, angles[ang_idx])
        data = data.with_normals(cur, rho_fit, ref, K)
        prev = cur
        its = iterations if k == rounds - 1 else max(iterations // 2, 1)  # the early rounds only re-centre
        cur, res, rho_fit = _lm(cur, data, K, rho, ref, its, prior, sigma_px, lateral, free_width)
        last = k == rounds - 1 or (k > 0 and np.linalg.norm(cur.center - prev.center) < 1e-5)
        keep = np.abs(res) < max(3.0 * 1.4826 * np.median(np.abs(res)), 0.3)
        kept = int(keep.sum())
        if last:
            if 10 <= kept < measured:  # once more without the outliers (highlights, the gripper's edges)
                data = data.subset(keep)
                cur, res, rho_fit = _lm(cur, data, K, rho, ref, iterations, prior, sigma_px, lateral, free_width)
            break
    return EdgeFit(cur, data.E, data.sign.astype(int), data.angles, float(np.sqrt(np.mean(res ** 2))), measured,
                   kept, rho_fit)


@dataclass(frozen=True)
class _EdgeData:
    """Measured edge points (undistorted px), their side (+1 / -1), angle on the circle, and the predicted
    outline's unit normals there (fixed during a fit: the offsets are measured along them)."""

    E: np.ndarray
    sign: np.ndarray
    angles: np.ndarray
    m: np.ndarray | None = None

    def with_normals(self, pose: CirclePose, rho: float, ref: np.ndarray, K: np.ndarray) -> "_EdgeData":
        ca, sa, n = np.cos(self.angles), np.sin(self.angles), len(self.angles)
        q = _edge_px(pose.center[None], pose.normal[None], pose.radius, rho, np.tile(ca, 2), np.tile(sa, 2),
                     np.concatenate([self.sign, -self.sign]), ref, K)[0]  # this side, then the other
        m = self.sign[:, None] * (q[:n] - q[n:])
        return _EdgeData(self.E, self.sign, self.angles, m / np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-12))

    def subset(self, keep: np.ndarray) -> "_EdgeData":
        return _EdgeData(self.E[keep], self.sign[keep], self.angles[keep], self.m[keep])


def _edge_px(C: np.ndarray, N: np.ndarray, radius: float, rho, ca: np.ndarray, sa: np.ndarray, sign: np.ndarray,
             ref: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The pinhole image (B, M, 2) of the outline point on each measurement's side of B circles: ``outline``
    for one side per point, written out for the fit's inner loop.  With P = C + r (c u + s v) on the circle and
    t = -s u + c v its tangent, t x P = -s (u x C) + c (v x C) - r n, P . t = -s (C . u) + c (C . v) and
    D^2 = |P|^2 - (P . t)^2, the outline point P + rho (-k e1 +/- sqrt(1 - k^2) e2) (k = rho / D) is
    alpha P + beta t + gamma (t x P): a (B, M) combination of six vectors per circle."""
    U = ref - (N @ ref)[:, None] * N
    U /= np.sqrt(np.einsum("ij,ij->i", U, U))[:, None]
    V = cross3(N, U)
    cu, cv = np.einsum("ij,ij->i", C, U)[:, None], np.einsum("ij,ij->i", C, V)[:, None]
    c, s = ca[None, :], sa[None, :]
    pt = c * cv - s * cu
    D2 = np.einsum("ij,ij->i", C, C)[:, None] + 2 * radius * (c * cu + s * cv) + radius * radius - pt * pt
    rho = np.reshape(rho, (-1, 1)) if np.ndim(rho) else rho
    k2 = rho * rho / D2
    alpha = 1.0 - k2
    beta = k2 * pt
    gamma = sign[None, :] * rho * np.sqrt(np.maximum(1.0 - k2, 0.0) / D2)
    coef = np.empty(alpha.shape + (6,))  # (B, M, 6)
    coef[..., 0] = alpha
    coef[..., 1] = alpha * radius * c - beta * s
    coef[..., 2] = alpha * radius * s + beta * c
    coef[..., 3] = -gamma * s
    coef[..., 4] = gamma * c
    coef[..., 5] = -gamma * radius
    basis = np.empty((len(C), 6, 3))  # (B, 6, 3), through K
    basis[:, 0], basis[:, 1], basis[:, 2], basis[:, 5] = C, U, V, N
    basis[:, 3], basis[:, 4] = cross3(U, C), cross3(V, C)
    h = coef @ (basis @ K.T)
    return h[..., :2] / h[..., 2:3]


def _lm(pose: CirclePose, data: _EdgeData, K: np.ndarray, rho: float, ref: np.ndarray, iterations: int, prior,
        sigma_px: float, lateral: float, free_width: bool = False):
    """Levenberg-Marquardt over (centre, the normal's small rotation[, log of the tube radius's scale]) on the
    edge points' offsets along the outline's normals; returns the pose, the offsets (px) and the radius."""
    n0 = pose.normal / np.linalg.norm(pose.normal)
    u0, v0 = plane_basis(n0)
    ca, sa = np.cos(data.angles), np.sin(data.angles)
    terms = None if prior is None else prior_terms(prior.pose, n0, prior.sigma_m, prior.sigma_rad, lateral)

    def residuals(X: np.ndarray) -> np.ndarray:
        C_ = X[:, :3]
        N = turned_normals(X, n0, u0, v0)
        q = _edge_px(C_, N, pose.radius, rho * np.exp(X[:, 5]) if free_width else rho, ca, sa, data.sign, ref, K)
        r = np.sum((data.E[None] - q) * data.m[None], axis=2) / sigma_px
        r = np.where((C_[:, 2:3] > 1e-4) & np.isfinite(r), r, 1e3)
        return r if terms is None else np.concatenate([r, prior_residuals(C_, N, terms)], axis=1)

    x0 = np.concatenate([pose.center, [0.0, 0.0, 0.0] if free_width else [0.0, 0.0]])
    # converged also when the step is below a micrometre / 2e-5 rad
    x, r, _ = levenberg_marquardt(residuals, x0, np.append(FD_STEP, 1e-5) if free_width else FD_STEP, iterations,
                                  min_step=_MIN_STEP)
    N = turned_normals(x[None], n0, u0, v0)[0]
    out = CirclePose(x[:3].copy(), N if N @ x[:3] < 0 else -N, pose.radius)
    return out, r[: len(data.E)] * sigma_px, float(rho * math.exp(x[5]) if free_width else rho)


def region_edge_image(image: np.ndarray, box: tuple[float, float, float, float], margin: int = 12) -> EdgeImage:
    """The ``EdgeImage`` of the frame's region around the segmented pixels' bounding ``box`` (x0, y0, x1, y1,
    ends included; ``Segmentation.box``): built once a frame for every pose refined on it."""
    x0, y0, x1, y1 = (int(v) for v in box)
    return edge_image(image, (x0 - margin, y0 - margin, x1 + margin + 1, y1 + margin + 1))


def edge_pose(green: EdgeImage, fit, pose: CirclePose, lens, needle, *, prior=None,
              lateral: float = 1.0, drop: int = 2, free_width: bool = False, rho: float | None = None,
              rounds: int = 3) -> EdgeFit | None:
    """``pose`` refined on the wire's edges where its centre line was seen (``fit.points`` back-projected on
    ``pose``, ``drop`` bins at each end left out: the end caps), measured in ``green`` (``region_edge_image``);
    None when too few edges are found (the caller keeps its pose)."""
    angles = _where_seen(fit, pose, lens, drop)
    if angles is None:
        return None
    try:
        ef = fit_edges(green, lens, pose, needle.wire / 2 if rho is None else rho, angles, prior=prior,
                       lateral=lateral, free_width=free_width, rounds=rounds, search_px=2.0 * 2 ** (rounds - 1))
    except ValueError:
        return None
    # a fit that ran off (onto other edges, the width trading against the tilt of a thin ellipse: seen 5-22 mm
    # off) leaves the edges or the seen centre line; such a fit is not taken
    if ef.rms_px > MAX_EDGE_RMS_PX or fit_rms(ef.pose, fit.points, lens.K) > fit_rms(pose, fit.points, lens.K) + \
            MAX_CENTRE_LINE_RISE_PX or (free_width and not 0.7 <= ef.rho / (needle.wire / 2) <= 1.4):
        return None
    return ef


def _where_seen(fit, pose: CirclePose, lens, drop: int) -> np.ndarray | None:
    """The angles on ``pose`` (its ``plane_basis``) where ``fit``'s centre line saw the wire, ``drop`` bins at
    each end left out (the end caps); None when fewer than 5 remain."""
    from surgapp_needle_ar.disambiguation import arc_order, backproject
    X = backproject(fit.points, pose, lens.K)
    u, v = plane_basis(pose.normal)
    d = X[arc_order(X, pose)] - pose.center
    angles = np.unwrap(np.arctan2(d @ v, d @ u))[drop:len(d) - drop]
    return angles if len(angles) >= 5 else None


class WireWidth:
    """The wire's effective tube radius (m) as the edges show it: the median of the last ``keep`` whole arcs'
    fitted radii (a whole arc's ellipse fixes its depth, so its edges measure the width), the nominal
    ``wire / 2`` until there is one.  A cut arc is fitted with it fixed: there the width is what fixes the
    depth, and a width bias of the edge measurement (blur, shading, a real wire's finish) would become a
    depth error (2 % of width: 1 mm at 50 mm)."""

    def __init__(self, nominal: float, keep: int = 15, bounds: tuple[float, float] = (0.7, 1.4)) -> None:
        self.nominal, self.keep, self.bounds = nominal, keep, bounds
        self._seen: list[float] = []

    @property
    def value(self) -> float:
        return float(np.median(self._seen)) if self._seen else self.nominal

    def add(self, rho: float) -> None:
        """One whole arc's fitted radius (ignored outside ``bounds`` x nominal: a failed fit)."""
        if self.bounds[0] * self.nominal <= rho <= self.bounds[1] * self.nominal:
            self._seen = (self._seen + [float(rho)])[-self.keep:]
