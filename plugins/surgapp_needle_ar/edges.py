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

import bisect
import collections
import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from surgapp.vision.circle_pose import CirclePose, circle_conics, conic_distances, cross3, norm3, plane_basis
from surgapp_needle_ar.arc_angles import largest_gap, unwrapped_from
from surgapp_needle_ar.disambiguation import seen_angles
from surgapp_needle_ar.ellipse import median
from surgapp_needle_ar.refine import FD_STEP, damped_step, prior_residuals, prior_terms

_dot = np.ndarray.dot  # for 1-D and 2-D operands: the same BLAS call and bits as ``@`` (checked on this module's shapes),
# without the matmul ufunc's ~0.4-2 us of dispatch a call; the method: ``np.dot``'s C routine without the array-function
# dispatch's Python-level dispatcher (~0.6 us a call; its first operand an ndarray)
try:  # what ``np.einsum`` (no ``optimize``) calls, without its Python wrapper and dispatcher (~3 us a call)
    from numpy._core.multiarray import c_einsum as _einsum
except ImportError:  # (another numpy's layout: the public function, the same values)
    _einsum = np.einsum
_MIN_STEP = np.array([1e-6, 1e-6, 1e-6, 2e-5, 2e-5])  # converged: m (centre), rad (normal)
_MIN_STEP_L = _MIN_STEP.tolist()  # (compared on Python floats: numpy's abs / less / all cost ~3 calls an accepted step)
_FD_STEP_WIDTH = np.append(FD_STEP, 1e-5)  # ... the finite-difference steps with the log of the tube radius's scale
_GREENNESS = np.array([[-0.5, 1.0, -0.5]], np.float32)  # G - (R + B) / 2 of a BGR pixel
SAMPLE_PX = 0.5  # profile sample spacing along the normal (px)
MIN_EDGE_STEP = 6.0  # an edge's greenness derivative must reach this (grey levels per px)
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
    # the pose the kept points were measured at (the offsets are along its outline's normals) and the in-plane
    # direction the angles are measured from: what a check of the fit needs to write out the same objective
    measured_at: CirclePose | None = None
    ref: np.ndarray | None = None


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
    # one cv2.transform (channels B, G, R weighted -1/2, 1, -1/2; exact on 8-bit values): splitting the region
    # and combining the planes in numpy cost ~9x as much (fresh allocations)
    v = cv2.transform(image[y0:y1, x0:x1].astype(np.float32), _GREENNESS)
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
    U = ref[None, :] - np.add.reduce(ref[None, :] * N, axis=1, keepdims=True) * N
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    V = cross3(N, U)
    c, s = np.cos(angles)[None, :, None], np.sin(angles)[None, :, None]
    P = C[:, None, :] + radius * (c * U[:, None, :] + s * V[:, None, :])  # (B, N, 3)
    t = -s * U[:, None, :] + c * V[:, None, :]
    w = P - np.add.reduce(P * t, axis=2, keepdims=True) * t
    D = np.linalg.norm(w, axis=2, keepdims=True)
    e1 = w / D
    e2 = cross3(t, e1)
    rho = np.reshape(rho, (-1, 1, 1)) if np.ndim(rho) else rho
    k = rho / D
    a, b = -k, np.sqrt(np.maximum(1 - k * k, 0.0))
    Q = np.stack([P + rho * (a * e1 + b * e2), P + rho * (a * e1 - b * e2)], axis=1)
    return Q, P


def measure_edges(green: EdgeImage, lens, pose: CirclePose, rho: float, angles: np.ndarray, ref: np.ndarray,
                  search_px: float = 4.0, min_step: float = MIN_EDGE_STEP) -> np.ndarray:
    """The wire's edges seen near the pose's predicted outline at ``angles``: for each angle and side, the
    sub-pixel extremum of the greenness profile's derivative within ``search_px`` of the prediction along its
    normal (leaving the wire on the outward side, entering it on the other).  Returns distorted px (2, N, 2)
    (nan where no edge: the extremum at the search's end, or weaker than ``min_step`` grey levels per px)."""
    return _measure(green, lens, pose, rho, angles, ref, search_px, min_step)[0]


def _outline_one(pose: CirclePose, rho: float, angles: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``outline`` of one circle as (2N, 3) camera points, side +1 first: written in the circle's frame
    (``_CircleFrame``'s alpha P + beta t +/- gamma (t x P)) on scalars, ~3x cheaper than the batched form."""
    W = _basis(pose.normal, ref)
    cu, cv, cn = _dot(pose.center, W).tolist()
    r = pose.radius
    n = len(angles)
    c, s = np.cos(angles), np.sin(angles)
    pt = c * cv - s * cu
    cc = c * cu + s * cv
    D2 = (cu * cu + cv * cv + cn * cn + r * r) + 2 * r * cc - pt * pt
    k2 = rho * rho / D2
    alpha = 1.0 - k2
    beta = k2 * pt
    g = rho * np.sqrt(np.maximum(alpha, 0.0) / D2)
    base, off = np.empty((3, n)), np.empty((3, n))  # the coordinates as rows (no column_stack / vstack)
    base[0] = alpha * (cu + r * c) - beta * s
    base[1] = alpha * (cv + r * s) + beta * c
    base[2] = alpha * cn
    off[0], off[1], off[2] = c * cn, s * cn, -(cc + r)
    off *= g
    out = np.empty((2 * n, 3))
    out[:n], out[n:] = (base + off).T, (base - off).T
    return _dot(out, W.T)


def _basis(normal: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """A circle's frame W (3, 3), camera <- circle: columns u (``ref`` in the circle's plane, unit), v = n x u, n
    (``normal`` made unit).  On Python scalars: numpy's operations on these 3-vectors (their dot products sum in
    order: the same bits), without ~12 numpy calls."""
    n0, n1, n2 = np.asarray(normal, dtype=float).tolist()
    k = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    n0, n1, n2 = n0 / k, n1 / k, n2 / k
    r0, r1, r2 = np.asarray(ref, dtype=float).tolist()
    d = r0 * n0 + r1 * n1 + r2 * n2
    u0, u1, u2 = r0 - d * n0, r1 - d * n1, r2 - d * n2
    k = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    u0, u1, u2 = u0 / k, u1 / k, u2 / k
    return np.array([[u0, n1 * u2 - n2 * u1, n0],
                     [u1, n2 * u0 - n0 * u2, n1],
                     [u2, n0 * u1 - n1 * u0, n2]])


def _measure(green: EdgeImage, lens, pose: CirclePose, rho: float, angles: np.ndarray, ref: np.ndarray,
             search_px: float, min_step: float) -> tuple[np.ndarray, np.ndarray]:
    """``measure_edges`` and the predicted outline's unit normals in the pinhole image (N, 2), from side -1 to
    side +1 (the direction each side's offset is measured along in the fit).  Both sides' profiles are one
    ``cv2.remap``."""
    n = len(angles)
    Q = _outline_one(pose, rho, angles, ref)
    q = lens.project(Q)  # (2n, 2): side +1, then side -1
    m = q[:n] - q[n:]
    m /= np.maximum(np.sqrt(np.add.reduce(m * m, axis=1, keepdims=True)), 1e-9)  # from side -1 to side +1
    h = _dot(Q, np.asarray(lens.K, dtype=float).T)
    mp = h[:n, :2] / h[:n, 2:] - h[n:, :2] / h[n:, 2:]
    mp /= np.maximum(np.sqrt(np.add.reduce(mp * mp, axis=1, keepdims=True)), 1e-12)
    ts = _samples(search_px)
    mm = np.concatenate([m, m])  # each row's normal (both sides along +m)
    # the profiles' sample points (2n, T), both sides in one ``cv2.remap``
    mx = (q[:, 0:1] + ts * mm[:, 0:1] - green.x0).astype(np.float32)
    my = (q[:, 1:2] + ts * mm[:, 1:2] - green.y0).astype(np.float32)
    prof = cv2.remap(green.values, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=float("nan"))
    # leaving the wire: greenness falls along +m on side +1 (index 0), rises on side -1; positive at the edge
    d = (prof[:, 1:] - prof[:, :-1]).astype(np.float64)  # (float32 differences; the sub-pixel peak in float64)
    d[:n] *= -1.0 / SAMPLE_PX
    d[n:] *= 1.0 / SAMPLE_PX
    d[np.isnan(d)] = -np.inf  # (a difference of finite samples is finite)
    jj, off, ok = derivative_peaks(d, min_step)
    t_edge = ts[0] + (jj + 0.5 + np.minimum(np.maximum(off, -0.5), 0.5)) * SAMPLE_PX
    out = q + t_edge[:, None] * mm
    out[~ok] = np.nan
    return out.reshape(2, n, 2), mp


@functools.lru_cache(maxsize=16)
def _samples(search_px: float) -> np.ndarray:
    """The profile's sample offsets along the normal (px), -``search_px`` .. ``search_px`` every ``SAMPLE_PX``
    (read-only; the same few half-widths every frame)."""
    out = np.arange(-search_px, search_px + 1e-9, SAMPLE_PX)
    out.flags.writeable = False
    return out


def derivative_peaks(d: np.ndarray, min_step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each row's maximum of a profile derivative ``d`` (R, T) (-inf where a sample is missing): its index kept
    one sample off the row's ends (R,), the parabola's sub-sample offset through it and its two neighbours (not
    clipped; meaningless where not ``ok``), and whether it is an edge (not at the row's end, both neighbours
    present, at least ``min_step``).  Shared by the edge measurement and ``arc_fit``'s wire profile."""
    j = d.argmax(axis=1)  # (the array methods: np.argmax's, np.nonzero's, np.sort's own work without their wrappers)
    last = d.shape[1] - 1
    ok = (j > 0) & (j < last)
    jj = np.minimum(np.maximum(j, 1), last - 1)
    flat = np.arange(0, d.shape[0] * d.shape[1], d.shape[1]) + jj  # each row's peak in the flat array (``take``
    y0, y1, y2 = d.take(flat - 1), d.take(flat), d.take(flat + 1)  # costs a third of the (rows, jj) fancy index)
    ok &= (y0 > -np.inf) & (y2 > -np.inf) & (y1 >= min_step)
    with np.errstate(invalid="ignore", divide="ignore"):  # no edge (-inf) rows are dropped by ``ok``
        den = y0 - 2 * y1 + y2
        off = np.where(np.abs(den) > 1e-12, 0.5 * (y0 - y2) / den, 0.0)  # (den 0: the inf / nan not taken)
    return jj, off, ok


def fit_edges(green: EdgeImage, lens, pose: CirclePose, rho: float, angles: np.ndarray, *,
              rounds: int = 3, iterations: int = 4, search_px: float = 6.0, prior=None, sigma_px: float = 0.5,
              lateral: float = 1.0, free_width: bool = False, max_angles: int = 40) -> EdgeFit:
    """The circle (5 dof, radius known; with ``free_width`` also the tube's radius) whose tube outline best
    explains the wire's measured edges at ``angles`` (rad, in ``plane_basis(pose.normal)``; at most
    ``max_angles`` of them, evenly picked), starting from ``pose``: ``rounds`` of (measure the edges within
    ``search_px`` of the current prediction, halved each round down to 2 px; Levenberg-Marquardt on their
    offsets along the outline's normals), stopping early when a round moves the circle by less than 10 um,
    and going on without the last round's outliers (highlights, the gripper's edges).  With a ``prior`` (a
    continuity Prediction) its centre (across the line of sight / ``lateral``) and normal terms are added as
    in ``refine.refine``.  ValueError when fewer than 10 edge points are found."""
    K = np.asarray(lens.K, dtype=float)
    ref = plane_basis(pose.normal)[0]
    if len(angles) > max_angles:
        angles = angles[_evenly(len(angles), max_angles)]
    cur, rho_fit = pose, rho
    for k in range(rounds):
        at = cur
        edges, m = _measure(green, lens, cur, rho_fit, angles, ref, max(search_px / 2 ** k, 2.0), MIN_EDGE_STEP)
        ok = np.isfinite(edges[..., 0])
        measured = int(np.add.reduce(ok, None))  # (``ok.sum()`` without its Python-level wrapper)
        if measured < 10:
            raise ValueError(f"only {measured} wire edge points found")
        side_idx, ang_idx = ok.nonzero()
        data = _EdgeData(lens.undistort(edges[ok]), 1.0 - 2.0 * side_idx, angles[ang_idx], m[ang_idx])
        final = k == rounds - 1
        its = iterations if final else max(iterations // 2, 1)  # the early rounds only re-centre
        # the last round, or one after the first that moved the circle < 10 um: its outliers left out, then done
        cur, res, rho_fit, keep, done = _lm(cur, data, K, rho, ref, its, prior, sigma_px, lateral, free_width,
                                            reject=final or k > 0, moved_below=math.inf if final else 1e-5)
        if done:
            break
    data, res = data.subset(keep), res[keep]
    return EdgeFit(cur, data.E, data.sign.astype(int), data.angles, float(np.sqrt(np.add.reduce(res ** 2) / len(res))), measured,
                   int(np.add.reduce(keep, None)), rho_fit, at, ref)


@functools.lru_cache(maxsize=256)
def _evenly(n: int, k: int) -> np.ndarray:
    """``k`` indices evenly spread over ``range(n)`` (the same picks every time a fit sees ``n`` angles)."""
    out = np.round(np.linspace(0, n - 1, k)).astype(int)
    out.flags.writeable = False
    return out


@dataclass(frozen=True)
class _EdgeData:
    """Measured edge points (undistorted px), their side (+1 / -1), angle on the circle, and the predicted
    outline's unit normals there (fixed during a fit: the offsets are measured along them)."""

    E: np.ndarray
    sign: np.ndarray
    angles: np.ndarray
    m: np.ndarray | None = None

    def with_normals(self, pose: CirclePose, rho: float, ref: np.ndarray, K: np.ndarray) -> "_EdgeData":
        n = len(self.angles)
        frame = _CircleFrame(pose, ref, K)
        q = frame.pixels(np.append(pose.center, [0.0, 0.0])[None], rho, np.tile(self.angles, 2),
                         np.concatenate([self.sign, -self.sign]))[0]
        m = self.sign[:, None] * (q[:n] - q[n:])  # this side's outline point minus the other side's
        m /= np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-12)
        return _EdgeData(self.E, self.sign, self.angles, m)

    def subset(self, keep: np.ndarray) -> "_EdgeData":
        return _EdgeData(self.E[keep], self.sign[keep], self.angles[keep], self.m[keep])


class _CircleFrame:
    """A circle pose's own frame (u along ``ref`` in its plane, v = n x u, n) and the pinhole image of its tube
    outline for B small changes of the pose: centre (m) and the normal's rotation a u + b v (rad), the frame
    turned with it (Rodrigues).  Written in the turned frame, the outline point on a measurement's side at
    angle phi (P = C + r (c u + s v) on the circle, t = -s u + c v, D^2 = |P|^2 - (P . t)^2, k = rho / D) is
    P + rho (-k e1 +/- sqrt(1 - k^2) e2) = alpha P + beta t + gamma (t x P), whose coordinates are scalars
    of the centre's coordinates (cu, cv, cn): one evaluation is ~35 array operations on (B, M) arrays, so a
    step and its finite-difference Jacobian are one batched call (what numpy's per-call overhead favours over
    an analytic Jacobian, which would be ~3x the operations)."""

    def __init__(self, pose: CirclePose, ref: np.ndarray, K: np.ndarray) -> None:
        self.W = _basis(pose.normal, ref)  # camera <- circle frame (columns u, v = n x u, n)
        self.KW = _dot(np.asarray(K, dtype=float), self.W)
        self.radius = r = pose.radius
        self._radius_terms = np.array(2 * r), np.array(r * r), np.array(r)  # 2 r, r^2, r
        self._angles, self._sign, self._full, self._trig, self._Q, self._H = None, None, None, None, None, None

    def turn(self, X: np.ndarray) -> np.ndarray:
        """The turned frames (B, 3, 3) in the start frame's coordinates (columns u, v, n).  On Python scalars,
        row by row (the same IEEE operations as numpy's on the rows: ~2x faster on a batch of 7), each distinct
        rotation once: a point's centre and width neighbours share its rotation (3 of a fit's 7 rows are distinct;
        equal floats are equal bits here: a batch's rows are a point plus +0.0 or a step, never -0.0)."""
        rows, done = [], {}
        for a, b in X[:, 3:5].tolist():
            m = done.get((a, b))
            if m is None:
                t2 = a * a + b * b
                t = math.sqrt(t2)
                cs = math.cos(t)
                sc = math.sin(t) / max(t, 1e-12) if t > 1e-12 else 1.0
                q = (1.0 - cs) / max(t2, 1e-30) if t > 1e-4 else 0.5 - t2 / 24.0
                qab = q * a * b
                m = done[a, b] = (cs + q * a * a, qab, sc * b, qab, cs + q * b * b, -sc * a, -sc * b, sc * a, cs)
            rows += m
        return np.fromiter(rows, float, len(rows)).reshape(-1, 3, 3)  # (no list's type and shape discovery)

    def normals(self, R: np.ndarray) -> np.ndarray:
        """Camera-frame unit normals (B, 3) of turned frames."""
        return _dot(R[:, :, 2], self.W.T)

    def homogeneous(self, X: np.ndarray, R: np.ndarray, rho, angles: np.ndarray, sign: np.ndarray) -> np.ndarray:
        """K times the outline points (B, M, 3) of the B changes ``X`` (frames ``R``), tube radius ``rho``
        (scalar or (B, 1)), at ``angles`` on the sides ``sign`` (+1 / -1): ``image``'s rows as a view (valid until
        the frame's next ``image`` / ``homogeneous`` call, which overwrites it)."""
        return np.transpose(self.image(X, R, rho, angles, sign), (1, 2, 0))

    def image(self, X: np.ndarray, R: np.ndarray, rho, angles: np.ndarray, sign: np.ndarray) -> np.ndarray:
        """``homogeneous``'s three coordinates as rows (3, B, M), each C-contiguous (the edge fit's offsets read
        them without strides), in a buffer the frame reuses: valid until its next call (copy what must outlive it).
        Terms alike in two formulas run as one stack (2, B, M): pt and cc, and the two image coordinates x and y
        (their common factors alpha, beta, gamma broadcast over the stack), the signs folded into the per-angle terms
        (x - y s is x + y (-s) in IEEE arithmetic: the same bits); the centre's coordinates are copied once into full
        arrays (``_ROWS``) beside those terms (``_stacks``); constants are 0-d arrays.  ~15 numpy calls fewer an
        evaluation than one array a term (measured in instructions: a stack of every term, alpha .. gamma doubled
        too, costs more than it saves)."""
        p = _einsum("bji,bj->bi", R, _dot(X[:, :3], self.W))  # the centre in each turned frame
        r = self.radius
        full = (len(X), len(angles))
        if angles is not self._angles or sign is not self._sign or full != self._full:  # a fit's evaluations
            self._angles, self._sign, self._full = angles, sign, full  # share them
            self._trig = _stacks(full, angles, sign, r)
            self._Q, self._H = np.empty((5,) + full), np.empty((2, 3) + full)
        trig8, rcs, sc, cs, sg = self._trig
        Q, (H, O) = self._Q, self._H
        Q[...] = p.T[_ROWS][:, :, None]  # cv, cu, cu, cv, cn (``np.copyto``'s broadcast store without its dispatcher)
        prod = trig8 * Q[:4]  # c cv, c cu, -s cu, s cv
        pt, cc = prod[:2] + prod[2:]  # pt = P . t, cc = c cu + s cv
        cn = Q[4]
        r2, rr, r0 = self._radius_terms  # (0-d arrays: a Python float operand costs numpy a conversion each call)
        D2 = np.add.reduce(p * p, axis=1, keepdims=True) + r2 * cc + rr - pt * pt
        k2 = rho * rho / D2
        alpha = _ONE - k2
        beta = k2 * pt
        gamma = sg * rho * np.sqrt(np.maximum(alpha, _ZERO) / D2)
        np.add(alpha * (Q[2:4] + rcs) + beta * sc, gamma * cs * cn, out=H[:2])  # x, y
        np.subtract(alpha * cn, gamma * (cc + r0), out=H[2])
        np.matmul(self.KW @ R, H.transpose(1, 0, 2), out=O.transpose(1, 0, 2))
        return O

    def pixels(self, X: np.ndarray, rho, angles: np.ndarray, sign: np.ndarray) -> np.ndarray:
        """Pinhole pixels (B, M, 2) of the outline points of B changes ``X`` (see ``homogeneous``)."""
        h = self.homogeneous(X, self.turn(X), rho, angles, sign)
        return h[..., :2] / h[..., 2:3]


def _filled(shape: tuple, row: np.ndarray) -> np.ndarray:
    """A new C-contiguous array of ``shape`` with ``row`` broadcast into it: ``np.ascontiguousarray(np.broadcast_to(row,
    shape))``'s values at a third of its cost (~1.7 against ~4.7 us: broadcast_to's Python-level machinery)."""
    out = np.empty(shape)
    out[...] = row
    return out


_ONE, _ZERO, _TWO, _TINY = np.array(1.0), np.array(0.0), np.array(2.0), np.array(1e-12)  # (0-d operands: see
# ``_CircleFrame.image``)
_ROWS = np.array([1, 0, 0, 1, 2])  # ``_CircleFrame.image``'s stack of the centre's coordinates (cu, cv, cn): cv, cu,
# cu, cv, cn (each next to the per-angle terms it meets)


def _stacks(full: tuple, angles: np.ndarray, sign: np.ndarray, r: float) -> tuple[np.ndarray, ...]:
    """``_CircleFrame.image``'s per-angle terms as contiguous stacks of ``full`` (B, M) arrays, c = cos(angle),
    s = sin(angle): (c, c, -s, s), r (c, s), (-s, c), (c, s), and the side (B, M)."""
    c, s = np.cos(angles), np.sin(angles)
    out = np.empty((11,) + full)
    out[...] = np.array([c, c, -s, s, r * c, r * s, -s, c, c, s, sign])[:, None, :]
    return out[:4], out[4:6], out[6:8], out[8:10], out[10]


def _lm(pose: CirclePose, data: _EdgeData, K: np.ndarray, rho: float, ref: np.ndarray, iterations: int, prior,
        sigma_px: float, lateral: float, free_width: bool = False, *, reject: bool = False,
        moved_below: float = math.inf):
    """Levenberg-Marquardt over (centre, the normal's small rotation[, log of the tube radius's scale]) on the
    edge points' offsets along the outline's normals; returns the pose, the offsets (px), the radius, which
    points were kept and whether outliers were looked for (``reject``, once the centre moved less than
    ``moved_below``: then the points beyond 3 robust sigmas and 0.3 px are left out and the fit goes on)."""
    frame = _CircleFrame(pose, ref, K)
    terms = None if prior is None else prior_terms(prior.pose, frame.W[:, 2], prior.sigma_m, prior.sigma_rad,
                                                   lateral)
    n = len(data.E)
    B = 7 if free_width else 6  # a point and its forward-difference neighbours
    # the offsets' fixed terms as full contiguous arrays (see ``_CircleFrame.image``): the outline's normals
    # (2, B, M) and each point's position along its normal (B, M)
    m2 = _filled((2, B, n), data.m.T[:, None, :])
    Em = _filled((B, n), np.add.reduce(data.E * data.m, axis=1))
    angles, sign = data.angles, data.sign
    inv_sigma = np.array(1.0 / sigma_px)  # (a 0-d array: no conversion each evaluation)

    def residuals(X: np.ndarray) -> np.ndarray:
        R = frame.turn(X)
        h = frame.image(X, R, rho * np.exp(X[:, 5:6]) if free_width else rho, angles, sign)
        xy = h[:2] * m2
        r = (Em - (xy[0] + xy[1]) / h[2]) * inv_sigma
        # a centre behind the camera, or no image (a nan depth makes r nan; a sum of finite values is finite but
        # where it overflows, and there ``where`` keeps every value)
        if not (min(X[:, 2].tolist()) > 1e-4 and math.isfinite(np.add.reduce(r, None))):  # (``r.sum()``'s reduction
            # without its Python-level wrapper)
            r = np.where((X[:, 2:3] > 1e-4) & np.isfinite(r), r, 1e3)
        return r if terms is None else prior_residuals(X[:, :3], frame.normals(R), terms, head=r)

    x0 = np.concatenate([pose.center, [0.0, 0.0, 0.0] if free_width else [0.0, 0.0]])
    x, r, keep, rejected = _least_squares(residuals, x0, _FD_STEP_WIDTH if free_width else FD_STEP,
                                          iterations, len(data.E), 0.3 / sigma_px if reject else None, moved_below)
    N = frame.normals(frame.turn(x[None]))[0]
    out = CirclePose(x[:3].copy(), N if _dot(N, x[:3]) < 0 else -N, pose.radius)
    return out, r[: len(data.E)] * sigma_px, float(rho * math.exp(x[5]) if free_width else rho), keep, rejected


def _least_squares(residuals, x: np.ndarray, steps: np.ndarray, iterations: int, n_data: int,
                   reject: float | None, moved_below: float = math.inf
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """``refine.levenberg_marquardt``'s loop (each evaluation a point with its forward-difference neighbours),
    then, with ``reject`` (a px floor / sigma) and once the centre has moved less than ``moved_below`` (m) in
    all, the data's outliers left out (rows beyond 3 robust sigmas and the floor get weight 0 when at least 10
    rows remain) and up to ``iterations`` more steps from where it stands (its Jacobian is at hand: no restart;
    none when the outliers make < 5 % of the cost).
    A loop stops when an accepted step moves the centre < ``_MIN_STEP`` and the normal < its angle, when the
    cost moves by < 1e-4 of itself, or after ``iterations``.  Returns x, its residuals, the data rows kept and
    whether the outliers were looked for."""
    D = np.zeros((len(x) + 1, len(x)))  # a point and its forward-difference neighbours
    D.flat[len(x)::len(x) + 1] = steps  # (D[1:] = np.diag(steps), without np.diag's wrapper)
    inv_steps = (1.0 / steps)[:, None]
    R = residuals(x + D)
    r, J = R[0], (R[1:] - R[0]) * inv_steps
    w = np.empty(len(r))
    w.fill(1.0)
    cost = float(_dot(r, r))
    if not math.isfinite(cost):
        return x, r, w[:n_data] > 0, False
    x0, lam, rejected = x, 1e-3, False
    weighted = False  # w all ones until outliers are left out (R[0] * w would change nothing; J * w stays: J @ J.T
    # of one buffer is BLAS's syrk, whose rounding differs from the gemm of two)
    while True:
        for _ in range(iterations):
            Jw = J * w
            A, g = _dot(Jw, J.T), _dot(Jw, r)
            damp = A.diagonal() + _TINY
            improved = small = False
            for _ in range(6):
                dx = damped_step(A, g, lam, damp)
                if dx is None:
                    break
                if -(_dot(_TWO * g, dx) + _dot(_dot(dx, A), dx)) < 1e-4 * cost:  # the linear model's gain is below
                    break  # the stop: done
                R = residuals(x + dx + D)
                c_new = float(_dot(R[0] * w, R[0]) if weighted else _dot(R[0], R[0]))
                if c_new < cost:  # (nan compares False)
                    small = cost - c_new < 1e-4 * cost or all(abs(d) < m for d, m in zip(dx[:5].tolist(), _MIN_STEP_L))
                    x, r, cost, lam, improved = x + dx, R[0], c_new, max(lam / 10, 1e-7), True
                    J = (R[1:] - r) * inv_steps
                    break
                lam *= 10
            if not improved or small:
                break
        if rejected or reject is None or norm3(x[:3] - x0[:3]) >= moved_below:
            return x, r, w[:n_data] > 0, rejected
        rejected = True
        a = np.abs(r[:n_data])
        keep = a < max(3.0 * 1.4826 * median(a), reject)
        if not 10 <= np.add.reduce(keep, None) < n_data:
            return x, r, w[:n_data] > 0, rejected
        if float(_dot(a[~keep], a[~keep])) < 0.05 * cost:  # the outliers hardly pull: no further steps (seeds 3, 7, 11:
            return x, r, keep, rejected  # every pose within 5 um of going on; ~1 evaluation fewer a whole arc)
        w[:n_data] = keep
        weighted = True
        cost = float(_dot(r * w, r))


def region_edge_image(image: np.ndarray, box: tuple[float, float, float, float], margin: int = 12) -> EdgeImage:
    """The ``EdgeImage`` of the frame's region around the segmented pixels' bounding ``box`` (x0, y0, x1, y1,
    ends included; ``Segmentation.box``): built once a frame for every pose refined on it."""
    x0, y0, x1, y1 = (int(v) for v in box)
    return edge_image(image, (x0 - margin, y0 - margin, x1 + margin + 1, y1 + margin + 1))


def edge_pose(green: EdgeImage, fit, pose: CirclePose, lens, needle, *, prior=None,
              lateral: float = 1.0, drop: int = 2, free_width: bool = False, rho: float | None = None,
              rounds: int = 3, max_rise_px: float = MAX_CENTRE_LINE_RISE_PX) -> EdgeFit | None:
    """``pose`` refined on the wire's edges where its centre line was seen (``fit.points`` back-projected on
    ``pose``, ``drop`` bins at each end left out: the end caps), measured in ``green`` (``region_edge_image``);
    None when too few edges are found (the caller keeps its pose), or the fit raised the seen centre line's RMS by
    more than ``max_rise_px`` (a caller whose centre line is not the wire's axis, a thin ellipse's, passes inf)."""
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
    if ef.rms_px > MAX_EDGE_RMS_PX or (free_width and not 0.7 <= ef.rho / (needle.wire / 2) <= 1.4):
        return None
    after, before = _centre_line_rms((ef.pose, pose), fit.points, lens.K)
    return None if after > before + max_rise_px else ef


def shared_edge_costs(fits: tuple[EdgeFit, ...], rho: float, K: np.ndarray, prior=None, lateral: float = 1.0,
                      sigma_px: float = 0.5, miss_px: float = 2.0) -> np.ndarray:
    """The objective ``fit_edges`` minimises (the edge points' normal offsets / ``sigma_px``, squared, plus the
    ``prior``'s terms) for each fit's pose, over the SAME points: all the fits' kept edge points, each scored
    on every pose at the angle where that pose's plane meets its viewing ray.  Why: a fit's own ``rms_px`` is
    over the points it kept after its own outlier rejection, at angles back-projected on its own start, without
    the prior, so two fits' RMS do not compare (one that kept fewer, or cleaner wrong, edges wins).  An offset is
    capped at ``miss_px`` (the last round's search half-width: a pose would not measure an edge farther off, so
    such a point is a miss, the same for every pose) -- the fits' robust rejection, in the same units."""
    E = np.concatenate([f.points for f in fits])
    sign = np.concatenate([f.sides for f in fits]).astype(float)
    rays = np.column_stack([E, np.ones(len(E))]) @ np.linalg.inv(np.asarray(K, dtype=float)).T
    out = np.empty(len(fits))
    for i, f in enumerate(fits):
        pose = f.pose
        ref = plane_basis(pose.normal)[0]
        frame = _CircleFrame(pose, ref, K)
        u, v, n = frame.W[:, 0], frame.W[:, 1], frame.W[:, 2]
        X = rays * (_dot(pose.center, n) / _dot(rays, n))[:, None] - pose.center  # on the plane, from the centre
        angles, m = np.arctan2(_dot(X, v), _dot(X, u)), len(E)
        q = frame.pixels(np.append(pose.center, [0.0, 0.0])[None], rho, np.tile(angles, 2),
                         np.concatenate([sign, -sign]))[0]  # each point's side, then the other side
        normal = sign[:, None] * (q[:m] - q[m:])  # along which ``fit_edges`` measures the offset
        normal /= np.maximum(np.sqrt(np.add.reduce(normal * normal, axis=1, keepdims=True)), 1e-12)
        off = np.minimum(np.abs(np.add.reduce((E - q[:m]) * normal, axis=1)), miss_px) / sigma_px
        cost = float(_dot(off, off))
        if prior is not None:
            terms = prior_terms(prior.pose, n, prior.sigma_m, prior.sigma_rad, lateral)
            cost += float(np.add.reduce(prior_residuals(pose.center[None], n[None], terms)[0] ** 2))
        out[i] = cost
    return out


def _centre_line_rms(poses: tuple[CirclePose, ...], points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``refine.fit_rms`` of several poses (one batch of conics, each ``_scaled_conic``: the same distances to
    rounding; ``edge_pose`` only compares them with a threshold)."""
    Kl = np.asarray(K, dtype=float).tolist()
    d = conic_distances(np.array([_scaled_conic(p, Kl) for p in poses]).reshape(-1, 3, 3), points)
    return np.sqrt(np.add.reduce(d * d, axis=1) / d.shape[1])  # (np.mean's sum and division)


def _scaled_conic(pose: CirclePose, K: list) -> list[float]:
    """A positive multiple of a circle's image conic (``circle_conic``'s H^-T diag(1, 1, -1) H^-1, H = K [r u, r v, C]),
    row by row, on Python scalars: H's adjugate in place of its inverse (its rows are the cross products of H's
    columns, det(H) H^-1), scaled to a largest entry of 1.  A positive factor moves no Sampson distance
    (``conic_distances`` divides the conic's value by its gradient's length); ~2x cheaper for the two poses
    ``edge_pose`` checks than ``circle_conics``' batch with its LAPACK inverse."""
    n0, n1, n2 = np.asarray(pose.normal, dtype=float).tolist()
    k = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    n0, n1, n2 = n0 / k, n1 / k, n2 / k
    e0, e1 = (1.0, 0.0) if abs(n0) < 0.9 else (0.0, 1.0)  # (``circle_conic``'s in-plane reference)
    t = e0 * n0 + e1 * n1
    u0, u1, u2 = e0 - t * n0, e1 - t * n1, -t * n2
    m = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    u0, u1, u2 = u0 / m, u1 / m, u2 / m
    v0, v1, v2 = n1 * u2 - n2 * u1, n2 * u0 - n0 * u2, n0 * u1 - n1 * u0
    r = pose.radius
    h0, h1, h2 = ([row[0] * x + row[1] * y + row[2] * z for row in K]  # H's columns: K r u, K r v, K C
                  for x, y, z in ((r * u0, r * u1, r * u2), (r * v0, r * v1, r * v2),
                                  tuple(np.asarray(pose.center, dtype=float).tolist())))
    rows = [_cross(h1, h2), _cross(h2, h0), _cross(h0, h1)]  # the adjugate's rows
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = rows
    out = [a0 * a0 + b0 * b0 - c0 * c0, a0 * a1 + b0 * b1 - c0 * c1, a0 * a2 + b0 * b2 - c0 * c2,
           0.0, a1 * a1 + b1 * b1 - c1 * c1, a1 * a2 + b1 * b2 - c1 * c2,
           0.0, 0.0, a2 * a2 + b2 * b2 - c2 * c2]
    out[3], out[6], out[7] = out[1], out[2], out[5]
    scale = max(abs(v) for v in out) or 1.0
    return [v / scale for v in out]


def _cross(a: list[float], b: list[float]) -> tuple[float, float, float]:
    """a x b of two 3-vectors as Python floats."""
    return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]


def _where_seen(fit, pose: CirclePose, lens, drop: int) -> np.ndarray | None:
    """The angles on ``pose`` (its ``plane_basis``) where ``fit``'s centre line saw the wire, ``drop`` bins at
    each end left out (the end caps); None when fewer than 5 remain."""
    a = seen_angles(fit, pose, lens.K)  # (the candidate's image cost sorted them: remembered)
    angles = unwrapped_from(a, largest_gap(a))[drop:len(a) - drop]  # the arc starts after its largest gap
    return angles if len(angles) >= 5 else None


class WireWidth:
    """The wire's effective tube radius (m) as the edges show it: the median of the last ``keep`` whole arcs'
    fitted radii (a whole arc's ellipse fixes its depth, so its edges measure the width), the nominal
    ``wire / 2`` until there is one.  A cut arc is fitted with it fixed: there the width is what fixes the
    depth, and a width bias of the edge measurement (blur, shading, a real wire's finish) would become a
    depth error (2 % of width: 1 mm at 50 mm)."""

    def __init__(self, nominal: float, keep: int = 15, bounds: tuple[float, float] = (0.7, 1.4)) -> None:
        self.nominal, self.keep, self.bounds = nominal, keep, bounds
        self._order: collections.deque[float] = collections.deque()  # the kept radii, oldest first
        self._sorted: list[float] = []  # the same, sorted: the median in O(1) however many are kept

    @property
    def value(self) -> float:
        """The median of the kept radii (as ``np.median``: the mean of the middle two for an even count)."""
        s, n = self._sorted, len(self._sorted)
        if not n:
            return self.nominal
        return s[n // 2] if n % 2 else (s[n // 2 - 1] + s[n // 2]) / 2

    def add(self, rho: float) -> None:
        """One whole arc's fitted radius (ignored outside ``bounds`` x nominal: a failed fit).  Kept sorted as it
        comes (``bisect``): with ``keep`` unbounded a long video's thousands of arcs cost no re-sort per frame."""
        if self.bounds[0] * self.nominal <= rho <= self.bounds[1] * self.nominal:
            r = float(rho)
            if len(self._order) >= self.keep:
                del self._sorted[bisect.bisect_left(self._sorted, self._order.popleft())]
            self._order.append(r)
            bisect.insort(self._sorted, r)
