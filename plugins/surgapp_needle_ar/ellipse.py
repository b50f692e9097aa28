"""The needle's image ellipse (paper 003, "Needle tracking"): undistort the segmented pixels, fit
Fitzgibbon's direct ellipse ("paper"), or fit it to the wire's centre line ("ours").

Why the centre line: the mask of a 1 mm wire is a band 5-15 px wide; a least-squares conic through all of its
pixels is pulled off the wire's axis (an algebraic fit weighs the outer edge more), which biases a, b and so
the depth.  Binning the band along the arc and taking each bin's centroid gives points on the axis
(the mid-points between the two edges); the ellipse through them is unbiased, and the bins' widths (pixels
per unit arc length) measure the wire's apparent thickness, a depth cue the disambiguation uses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from surgapp.vision.circle_pose import Ellipse, fit_ellipse
from surgapp_needle_ar.arc_angles import eccentric_anomalies, largest_gap, sorted_anomalies


class Lens:
    """A camera's lens model for this plugin: distorted pixels <-> undistorted pinhole pixels of the same K."""

    def __init__(self, calibration) -> None:
        self.calibration = calibration
        self.K = np.asarray(calibration.K, dtype=float)
        self._K2_inv = np.linalg.inv(self.K[:2, :2])
        self._radial = _radial_model(calibration, self.K)

    def undistort(self, px: np.ndarray) -> np.ndarray:
        """Undistorted pixels (N, 2) of distorted pixels: the fixed-point inversion (``cv2.undistortPoints``),
        stopped at 1e-6 of the normalised image (~0.0005 px) or 20 iterations rather than the calibration's
        100-iteration default (the same pixels to 2e-6 px, ~1.4x faster on a needle's 2,000 pixels)."""
        if len(px) == 0:
            return np.zeros((0, 2))
        if self.calibration.fisheye:
            xy = self.calibration.undistort_points(px)
            return xy @ self.K[:2, :2].T + self.K[:2, 2]
        pts = np.asarray(px, dtype=np.float64).reshape(-1, 1, 2)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-6)
        return cv2.undistortPoints(pts, self.K, self.calibration.dist, P=self.K, criteria=criteria).reshape(-1, 2)

    def project(self, points_camera: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) of camera-frame points (N, 3): ``cv2.projectPoints``' pixels, from
        ``PROJECT_NUMPY_FROM`` points on by its own formula in numpy (``_project_radial``)."""
        if self._radial is not None and len(points_camera) >= PROJECT_NUMPY_FROM:
            out = _project_radial(np.asarray(points_camera, dtype=np.float64).reshape(-1, 3), self._radial)
            if out is not None:
                return out
        return self.calibration.project(points_camera)

    def distort_px(self, undistorted_px: np.ndarray) -> np.ndarray:
        """Distorted pixels of undistorted ones (through their rays at unit depth)."""
        pts = np.asarray(undistorted_px, dtype=float).reshape(-1, 2)
        rays = np.empty((len(pts), 3))  # (np.ones' values without its Python-level wrapper)
        rays.fill(1.0)
        rays[:, :2] = (pts - self.K[:2, 2]) @ self._K2_inv.T
        return self.project(rays)


#: ``Lens.project`` by ``_project_radial`` from this many points on: ``cv2.projectPoints`` costs ~0.3-0.4 us a point
#: (its per-point overhead, distortion or not) and the numpy form ~35 us whatever the count; measured even at ~110
PROJECT_NUMPY_FROM = 160


def _radial_model(calibration, K: np.ndarray) -> tuple[float, ...] | None:
    """(k1, k2, p1, p2, k3, fx, fy, cx, cy) of a pinhole calibration whose distortion is OpenCV's radial and
    tangential model alone (at most 5 coefficients, or the rational, thin-prism and tilt ones all zero), else
    None (``cv2.projectPoints`` then)."""
    if calibration.fisheye:
        return None
    d = np.asarray(calibration.dist, dtype=float).ravel()
    if len(d) < 4 or not np.isfinite(d).all() or (len(d) > 5 and d[5:].any()):
        return None
    k1, k2, p1, p2 = d[:4].tolist()
    k3 = float(d[4]) if len(d) > 4 else 0.0
    return k1, k2, p1, p2, k3, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])


def _project_radial(P: np.ndarray, model: tuple[float, ...]) -> np.ndarray | None:
    """``cv2.projectPoints(P, 0, 0, K, dist)`` of camera-frame points (N, 3) for the ``_radial_model``: its
    arithmetic written out in its order (x = X (1 / Z), r2 = x x + y y, cdist = 1 + k1 r2 + k2 r4 + k3 r6, xd = x cdist
    + p1 (2 x) y + p2 (r2 + (2 x) x), u = xd fx + cx; its rational factor and tilt are then exactly 1 and the
    identity), so the same pixels to the bit; None for a point at Z = 0 (OpenCV's own convention there)."""
    k1, k2, p1, p2, k3, fx, fy, cx, cy = model
    z = P[:, 2]
    if not z.all():
        return None
    xy = P[:, :2].T * (1.0 / z)  # rows x, y
    r2 = xy[0] * xy[0] + xy[1] * xy[1]
    r4 = r2 * r2
    cdist = 1.0 + k1 * r2 + k2 * r4 + k3 * (r4 * r2)
    t = 2.0 * xy  # rows 2 x, 2 y
    a1 = t[0] * xy[1]
    a23 = r2 + t * xy  # rows r2 + (2 x) x, r2 + (2 y) y
    d = xy * cdist
    out = np.empty((len(P), 2))
    np.multiply(d[0] + p1 * a1 + p2 * a23[0], fx, out=out[:, 0])
    np.multiply(d[1] + p1 * a23[1] + p2 * a1, fy, out=out[:, 1])
    out[:, 0] += cx
    out[:, 1] += cy
    return out


@dataclass(frozen=True)
class ArcFit:
    """An ellipse (undistorted px) and what the fit saw of the arc: the points it was fitted to, per-bin wire
    widths (px; empty for the paper's fit), the arc's two end points (undistorted px) and its angular span."""

    ellipse: Ellipse
    points: np.ndarray
    widths: np.ndarray
    ends: np.ndarray
    span_rad: float


def fit_paper(pixels_undist: np.ndarray) -> ArcFit:
    """The paper's fit: ``cv2.fitEllipseDirect`` to every segmented (undistorted) pixel."""
    e = fit_ellipse(pixels_undist)
    ends, span = arc_ends(e, pixels_undist)
    return ArcFit(e, pixels_undist, np.zeros(0), ends, span)


def fit_centre_line(lens: Lens, pixels_raw: np.ndarray, *, bin_px: float = 4.0, iterations: int = 2,
                    min_per_bin: int = 6, clip: tuple[int, int] | None = None) -> ArcFit:
    """Ours: the ellipse (undistorted px) through the wire's centre line, ValueError when too few bins remain.

    The band is binned along the arc in the raw (distorted) image, around an ellipse fitted to the raw
    pixels and then to the raw centroids (``iterations`` times); only the bins' centroids are undistorted
    (within a 4 px bin the lens is affine to far below a pixel, so this is the centroid of the undistorted
    pixels, at a fiftieth of the undistortion work).  The widths are measured in raw pixels too, where the
    lens model predicts them.  (Binning around the last frame's centre line instead, one round a tracked
    frame, was tried: seeds 3 / 7 / 11 suturing 0.27 / 0.30 / 0.18 -> 0.32 / 0.33 / 0.21 mm.)  ``clip``: the
    image size (w, h); bins holding a pixel within 1 px of its border are left out while 8 others remain (the
    border cuts their band: their centroids lie 2-11 px off the wire's axis).  The tracker does not pass it:
    passed, it gained seeds 11 / 23 and cost seeds 3 / 7 / 13 frames or wrong normals (MEASUREMENTS.md, session 13,
    border and gates)."""
    at_border = _at_border(pixels_raw, clip)
    raw_e = fit_ellipse(pixels_raw)
    # the pixels' coordinates as contiguous columns, once for both rounds' binning (strided columns cost a copy
    # in each of their uses)
    cols = (np.ascontiguousarray(pixels_raw[:, 0]), np.ascontiguousarray(pixels_raw[:, 1]))
    for k in range(iterations):
        last = k + 1 == iterations  # the earlier rounds only bin for the next one: no widths
        raw_c, widths = _centre_line(raw_e, pixels_raw, bin_px, min_per_bin, widths=last, at_border=at_border,
                                     cols=cols)
        if len(raw_c) < 8:
            raise ValueError(f"the wire's centre line has {len(raw_c)} bins; at least 8 are needed")
        points = lens.undistort(raw_c)
        points32 = points.astype(np.float32)  # what each fit of a subset converts its points to (once)
        e = fit_ellipse(points32)
        inner = _inner(e, points)  # the bins at the wire's ends hold its end caps: off the axis
        e = fit_ellipse(points32[inner])
        res = _residuals(e, points)
        keep = inner & (res < 3.0 * max(median(res[inner]), 0.05))
        if not last:  # this round only gives the next one its binning reference
            raw_e = fit_ellipse(raw_c[keep])
            continue
        e = fit_ellipse(points32[keep])
    ends, span = arc_ends(e, points)
    return ArcFit(e, points, widths, ends, span)


def _inner(e: Ellipse, points: np.ndarray, drop: int = 2) -> np.ndarray:
    """All but the ``drop`` points nearest each end of the arc (by position along the ellipse)."""
    psi = eccentric_anomalies(e, points)
    order = psi.argsort()  # (the array methods: np.argsort's, np.partition's, np.sort's own work without their wrappers)
    n = len(order)
    g = largest_gap(psi[order])  # the arc starts after it
    keep = np.empty(n, bool)  # (np.ones' values without its Python-level wrapper)
    keep.fill(True)
    keep[[order[(g + 1 + j) % n] for j in range(-drop, drop)]] = False  # the last ``drop`` and the first ``drop``
    return keep


def median(x: np.ndarray) -> float:
    """``np.median`` of a 1-D array (by partition: np.median's own overhead is most of its cost here)."""
    n = len(x)
    if n % 2:
        p = np.array(x)  # (np.partition's copy and partition, without its wrapper)
        p.partition(n // 2)
        return float(p[n // 2])
    p = np.array(x)
    p.partition((n // 2 - 1, n // 2))
    return float(0.5 * (p[n // 2 - 1] + p[n // 2]))


def _residuals(e: Ellipse, points: np.ndarray) -> np.ndarray:
    """Sampson distances (px) of points to the ellipse: ``conic_distances(e.conic(), points)``'s first-order
    geometric distance written in the ellipse's own axes (f = x^2 / a^2 + y^2 / b^2 - 1 over |grad f|; the
    rotation keeps the gradient's length), the same to rounding at a third of the operations."""
    t = math.radians(e.theta_deg)
    c, s = math.cos(t), math.sin(t)
    dx, dy = points[:, 0] - e.cx, points[:, 1] - e.cy
    ia2, ib2 = 1.0 / (e.a * e.a), 1.0 / (e.b * e.b)
    x, y = c * dx + s * dy, c * dy - s * dx
    gx, gy = x * ia2, y * ib2
    return np.abs(x * gx + y * gy - 1.0) / np.maximum(2.0 * np.sqrt(gx * gx + gy * gy), 1e-12)


def ellipse_angles(e: Ellipse, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each point's eccentric anomaly on ``e`` (rad) and normalised radius (1 on the ellipse)."""
    t = math.radians(e.theta_deg)
    d = np.asarray(pts, dtype=float) - e.center
    u = (d[:, 0] * math.cos(t) + d[:, 1] * math.sin(t)) / e.a
    v = (-d[:, 0] * math.sin(t) + d[:, 1] * math.cos(t)) / e.b
    return np.arctan2(v, u), np.hypot(u, v)


def ellipse_point(e: Ellipse, psi: np.ndarray) -> np.ndarray:
    """Points (N, 2) of ``e`` at eccentric anomalies ``psi``."""
    t = math.radians(e.theta_deg)
    x, y = e.a * np.cos(psi), e.b * np.sin(psi)
    out = np.empty((len(x), 2))
    out[:, 0] = e.cx + x * math.cos(t) - y * math.sin(t)
    out[:, 1] = e.cy + x * math.sin(t) + y * math.cos(t)
    return out


def centre_line(e: Ellipse, pts: np.ndarray, *, bin_px: float = 4.0, min_per_bin: int = 6,
                clip: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Centroids of the band's pixels in bins ``bin_px`` long along ``e`` (points on the wire's axis) and each
    bin's width (pixel count / bin length along the arc), in the pixels' own coordinates; with ``clip`` (the
    image size), the bins that hold a pixel within 1 px of the image border left out while 8 others remain."""
    return _centre_line(e, pts, bin_px, min_per_bin, at_border=_at_border(pts, clip))


def _at_border(pts: np.ndarray, clip: tuple[int, int] | None) -> np.ndarray | None:
    """Which pixels lie within 1 px of the border of an image of size ``clip`` (w, h); None when none does."""
    if clip is None:
        return None
    x, y = pts[:, 0], pts[:, 1]
    at = (x <= 1) | (y <= 1) | (x >= clip[0] - 2) | (y >= clip[1] - 2)
    return at if at.any() else None


def _centre_line(e: Ellipse, pts: np.ndarray, bin_px: float, min_per_bin: int, *, widths: bool = True,
                 at_border: np.ndarray | None = None, cols: tuple[np.ndarray, np.ndarray] | None = None
                 ) -> tuple[np.ndarray, np.ndarray | None]:
    """``centre_line``; the widths only when asked (None otherwise); ``at_border``: the pixels whose bins are
    left out (``_at_border``); ``cols``: ``pts``' two columns as contiguous arrays (the same values, cheaper)."""
    xs, ys = (pts[:, 0], pts[:, 1]) if cols is None else cols
    psi = eccentric_anomalies(e, pts, cols=(xs, ys))
    n_bins = max(8, int(math.pi * (e.a + e.b) / bin_px))  # the ellipse's circumference in bins
    # (psi in [-pi, pi]: the bin position is in [0, n_bins], so truncation is its floor, and ``% n_bins`` only takes
    # psi = pi's n_bins to 0: done by a mask, a third of the integer modulo's cost)
    k = ((psi + math.pi) / (2 * math.pi) * n_bins).astype(int)
    k[k == n_bins] = 0
    counts = np.bincount(k, minlength=n_bins)
    sx = np.bincount(k, weights=xs, minlength=n_bins)
    sy = np.bincount(k, weights=ys, minlength=n_bins)
    ok = counts >= min_per_bin
    if at_border is not None:
        clipped = np.bincount(k[at_border], minlength=n_bins) > 0
        if np.count_nonzero(ok & ~clipped) >= 8:
            ok &= ~clipped
    c = counts[ok]
    centres = np.empty((len(c), 2))
    centres[:, 0] = sx[ok] / c
    centres[:, 1] = sy[ok] / c
    if not widths:
        return centres, None
    mid = (ok.nonzero()[0] + 0.5) / n_bins * 2 * math.pi - math.pi
    speed = np.hypot(e.a * np.sin(mid), e.b * np.cos(mid))  # arc length of a bin: |dP/dpsi| dpsi
    return centres, c / (speed * 2 * math.pi / n_bins)


def arc_ends(e: Ellipse, pts: np.ndarray) -> tuple[np.ndarray, float]:
    """The arc's two end points on ``e`` (the borders of the largest empty angular gap) and the span (rad)."""
    psi = sorted_anomalies(e, pts)  # (``ellipse_angles``' anomalies, the same values, without the radii; remembered)
    g = largest_gap(psi)
    n = len(psi)
    start, end = float(psi[(g + 1) % n]), float(psi[g])
    gap = (start + 2 * math.pi if g == n - 1 else start) - end
    return ellipse_point(e, np.array([start, end])), float(2 * math.pi - gap)
