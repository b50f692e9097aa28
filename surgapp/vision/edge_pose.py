"""A rigid object's pose fitted straight on its square markers' edges, from a pose known to a pixel or so.

A tracker following an object of square markers (a pen, a tool, a board) knows where each marker's four
outer edges must be: stations along every edge between the corners projected at the predicted pose are
sampled across it in one image sampling (``surgapp.vision.detection.edge_offsets``), and the pose is fitted
by Gauss-Newton to every edge point's distance from the line through its edge's projected corners: one 6-dof
least squares over all visible markers' edge points (each point's Jacobian row its edge normal on its two
corners' cv2.projectPoints Jacobians), instead of fitting lines, intersecting them into corners and solving
PnP on the corners: the same information (a line fit's two parameters are what its points give a pose) in
fewer array operations, which is what a followed frame's time goes to.  Written by hand because no library
fits a pose to edge points.

Its covariance comes from the same Jacobian and an error model of the edge offsets, three independent kinds:
each point's own noise (the scatter of its edge's points about their own best line, per edge), an error
shared by all points of one edge (tau^2: edges that are not straight steps, a model's own error; estimated
from how far the edges' mean residuals exceed what the noise explains, by their moment, on this frame and
on the earlier ones a caller pools), and the error of each marker's edge-shift correction (``shift_var``,
measured with the shift: all four edges of a marker move out together).  Nothing is scaled to fit true
errors.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from surgapp.vision.detection import edge_offsets
from surgapp.vision.pnp import PnPError

_NEXT = np.array([1, 2, 3, 0])


@functools.lru_cache(maxsize=16)
def _fractions(samples: int) -> np.ndarray:
    """Stations over 12-88 % of an edge (clear of the corners, as the corner fits sample)."""
    return np.linspace(0.12, 0.88, samples)


@functools.lru_cache(maxsize=16)
def _weights(samples: int) -> np.ndarray:
    """(T, 2): how a point at each station moves with its edge's start and end corner (1 - s, s)."""
    s = _fractions(samples)
    return np.column_stack([1 - s, s])


@dataclass(frozen=True)
class EdgeSamples:
    """Where the markers' edges were found around a start pose (``sample_edges``): the start (``x0`` (6,): rvec,
    tvec), the edge points (``points`` (S, T, 2) px, S = 4 M edges, edge k of a marker from its corner k to
    k + 1; in undistorted pixels when there is a lens), which were found (``ok`` (S, T)), which markers had all
    four edges (``used`` (M,)), the model's corners (``obj`` (4 M, 3)), K, and the corners projected at the start
    (``start`` (4 M, 2), image pixels)."""

    x0: np.ndarray
    points: np.ndarray
    ok: np.ndarray
    used: np.ndarray
    obj: np.ndarray
    K: np.ndarray
    start: np.ndarray
    first: tuple | None = None  # without a lens: the fit's first (distances, rows, corners) at the start


@dataclass(frozen=True)
class EdgePoseFit:
    """``fit_pose_on_edges``' result: the pose (rvec, tvec (3, 1), the object's frame into the camera's), the
    markers fitted (``used`` (M,)), the residual RMS of the points used (``rms_px``: their distances to the
    projected edges, px), their own noise (``noise_px``: the scatter of each edge's points about their own
    line, RMS), the largest move of a corner from where the start pose put it (``moved_px``), the points used,
    the projected corners (``corners``, undistorted pixels), and what the covariance needs."""

    rvec: np.ndarray
    tvec: np.ndarray
    used: np.ndarray
    rms_px: float
    noise_px: float
    moved_px: float
    points: int
    corners: np.ndarray  # (M, 4, 2) px: the corners projected at the pose (to within its last, smallest step)
    _W: np.ndarray  # (S, T, 6) each point's Jacobian row at the pose
    _w: np.ndarray  # (S, T) 1 for points used
    _r_sum: np.ndarray  # (S,) each edge's sum of residuals at the pose (points' distances to their edges), px
    _A: np.ndarray  # (W^T W)^-1
    _sigma2: np.ndarray  # (S,) each edge's point noise, px^2
    _n: np.ndarray  # (S,) points used per edge
    _Ww: np.ndarray  # (S T, 6) the rows of the points used (others 0)
    _Jn: tuple  # the last evaluation's corner Jacobian (cv2.projectPoints) and edge normals
    #: False when the second linearisation's step still moved a point more than ``max_step_px``: the pose is
    #: then not at the minimum, and rms_px / corners are a linear model's (sample again around it, or detect)
    settled: bool = True

    def covariance(self, shift_var: np.ndarray | None = None,
                   line_prior: tuple[float, float] | None = None) -> EdgeCovariance:
        """The pose's 6x6 covariance (rvec then tvec) from the error model (module docstring); ``shift_var`` (M,)
        px^2 the variance of each marker's edge-shift correction (None: no shift error).  The per-edge error
        tau^2 is estimated from this frame's residuals, and with ``line_prior`` (sums of earlier frames'
        ``excess`` and ``coefficient``, e.g. decayed by a tracker: tau^2 is the imaging's and the model's, not the
        pose's) from theirs too: one frame's few edges leave a handful of degrees of freedom for it."""
        return _covariance(self._W, self._Ww, self._w, self._r_sum, self._A, self._sigma2, self._n, self.used,
                           shift_var, line_prior)


    def intrinsics_covariance(self, variance: np.ndarray) -> np.ndarray:
        """The pose's 6x6 covariance from errors of the intrinsics fx, fy, cx, cy (``variance`` (4,) px^2, e.g. a
        calibration's std_intrinsics squared; independent): the fit's sensitivity -A W^T W_k to them (W_k the
        points' rows on cv2.projectPoints' intrinsics columns).  An error shared by every frame of a camera,
        kept apart from ``covariance`` (a filter must not average it away)."""
        J, n = self._Jn
        S, T = self._w.shape
        B = self._A @ (self._Ww.T @ _rows(J, n, _ends(S // 4), T, slice(6, 10)).reshape(-1, 4))
        return (B * np.asarray(variance, dtype=np.float64)) @ B.T


@dataclass(frozen=True)
class EdgeCovariance:
    """``EdgePoseFit.covariance``: the pose covariance (None when the points do not constrain all six
    parameters), the per-edge error variance used (``line_var`` px^2), and this frame's moment for it: the
    edges' mean residuals' sum of squares beyond what the other errors explain (``excess``) and what one px^2
    of per-edge error adds to it (``coefficient``)."""

    covariance: np.ndarray | None
    line_var: float
    excess: float
    coefficient: float


def sample_edges(image: np.ndarray, corners: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, K: np.ndarray,
                 dist: np.ndarray | None, *, samples: int = 16, min_points: int = 4) -> EdgeSamples:
    """The model's marker corners (M, 4, 3) (object frame, each marker's own order TL TR BR BL seen from the
    front) projected at a start pose (rvec, tvec: the object's frame into the camera's) that puts them within a
    pixel or two of where they are, and each marker edge sampled across at ``samples`` stations over 12-88 % of
    it (dark marker inside, bright outside) in one image sampling (``edge_offsets``; ``image`` grey or BGR): the
    edge points found, undistorted through K, dist when there is a lens (so that projected edges are straight
    lines).  A marker with an edge of fewer than ``min_points`` points found, or shorter than 8 px, is not
    ``used``."""
    obj = np.asarray(corners, dtype=np.float64).reshape(-1, 3)
    M = len(obj) // 4
    K = np.asarray(K, dtype=np.float64)
    lens = dist is not None and np.any(np.asarray(dist) != 0)
    x0 = np.concatenate([np.asarray(rvec, np.float64).ravel(), np.asarray(tvec, np.float64).ravel()])
    p, J = cv2.projectPoints(obj, x0[:3], x0[3:], K, dist if lens else None)
    P = p.reshape(-1, 2)
    z = P.view(np.complex128).ravel()
    ends = _ends(M)
    d = z[ends[:, 1]] - z
    length = np.abs(d)
    normal = (-1j * d / np.maximum(length, 1e-9))[:, None]  # outward: the marker is dark right of corner k -> k + 1
    base = z[:, None] + _fractions(samples) * d[:, None]
    v, ok = edge_offsets(image, base, normal, np.minimum(np.maximum(0.08 * length, 2.0), 5.0))
    points = (base + v * normal).view(np.float64).reshape(4 * M, samples, 2)
    first = None
    if lens:
        points = cv2.undistortPoints(points.reshape(-1, 1, 2), K, dist, P=K).reshape(4 * M, samples, 2)
    else:  # the fit's first linearisation is this projection's: the points' distances are the offsets
        n = normal.view(np.float64)
        first = (v, _rows(J, n, ends, samples), P, J, n)
    used = ((ok @ _ones(samples) >= min_points) & (length >= 8)).reshape(M, 4).all(axis=1)
    return EdgeSamples(x0, points, ok, used, obj, K, P, first)


def fit_pose_on_edges(samples: EdgeSamples, *, shift: np.ndarray | None = None,
                      keep: np.ndarray | None = None, max_step_px: float = 0.25) -> EdgePoseFit:
    """The pose fitted to the edge points ``samples`` found (``sample_edges``): Gauss-Newton from the samples'
    start pose (within a pixel or two) on every point's distance to its projected edge (the line through the
    projections of its two corners), each point moved out by its marker's ``shift`` (M,) px (the imaging's
    edge shift, ``measure_marker_borders``); markers ``used`` (and in ``keep`` (M,) when given) only.  A
    point's Jacobian row is its edge's outward normal on its two corners' projection Jacobians weighed by where
    it sits along the edge (the point-to-line distance's, to first order).  The model is evaluated again after
    the first step when that step moved a point more than ``max_step_px`` (what the linearisation then misses
    is of the step's second order); the residuals returned are the last evaluation's moved by the last step to
    first order (``settled`` False when that last step still moved a point more than ``max_step_px``: the
    residuals are then no measure of the pose).  When a point is more than 0.5 px off, points further than max(0.5 px, 4 RMS) from their edge
    (a speck, a highlight) are dropped and the step taken again.  Cheap to call again on the same samples with
    another shift or subset (no image access).  Raises PnPError when the edges do not constrain all six
    parameters or the fit diverges."""
    sm = samples
    S, T, _ = sm.points.shape
    used = sm.used if keep is None else sm.used & np.asarray(keep, dtype=bool)
    w = sm.ok * np.repeat(used, 4)[:, None]
    shift_e = None if shift is None else np.repeat(np.asarray(shift, dtype=np.float64), 4)[:, None]
    x = sm.x0.copy()
    P0 = None
    for k in range(2):
        r0, W, P, J, n = sm.first if k == 0 and sm.first is not None else _linearised(sm.points, sm.obj, x, sm.K, T)
        if shift_e is not None:
            r0 = r0 + shift_e
        P0 = P if P0 is None else P0
        Wf = W.reshape(-1, 6)
        for pass_ in range(2):
            Wwf = (W * w[:, :, None]).reshape(-1, 6)
            ok, A = cv2.invert(Wwf.T @ Wf, flags=cv2.DECOMP_CHOLESKY)
            if not ok:
                raise PnPError("edge pose fit: the edges do not constrain all six pose parameters")
            dx = A @ (Wwf.T @ r0.ravel())
            step = (Wf @ dx).reshape(S, T)
            r = r0 - step  # at x - dx, to first order
            if pass_ or (np.abs(r) * w).max() <= 0.5:
                break
            # a point more than 0.5 px off: points further than max(0.5 px, 4 RMS) from their edge dropped
            e_rms = np.sqrt((w * r * r) @ _ones(T) / np.maximum(w @ _ones(T), 1.0))
            w = w * (np.abs(r) <= np.maximum(0.5, 4 * e_rms)[:, None])
        x -= dx
        last_step = float(np.abs(step).max())
        if last_step <= max_step_px:
            break
    if not (x[5] > 0 and math.isfinite(x @ x)):
        raise PnPError("edge pose fit diverged")
    n_e = w @ _ones(T)
    n_pts = max(float(n_e.sum()), 1.0)
    wr = w * r
    sigma2, r_sum, r2 = _edge_noise(wr, r, w, n_e, T)
    moved = last_step if P is P0 else float(np.abs(P - P0).max()) + last_step
    return EdgePoseFit(x[:3].reshape(3, 1), x[3:].reshape(3, 1), used, float(np.sqrt(r2.sum() / n_pts)),
                       float(np.sqrt(sigma2 @ n_e / n_pts)), moved, int(n_pts), P.reshape(-1, 4, 2), W, w, r_sum, A,
                       sigma2, n_e, Wwf, (J, n), last_step <= max_step_px)


def _linearised(q: np.ndarray, obj: np.ndarray, x: np.ndarray, K: np.ndarray, T: int) -> tuple:
    """Each point's signed distance (S, T) px to the line through its edge's projected corners at pose x
    (positive: outside the marker), its Jacobian row (S, T, 6) (the distance's derivative: minus the edge's
    outward normal on (1 - s) dP_start/dx + s dP_end/dx, s where the point sits along the edge), the
    projected corners (4 M, 2), their cv2.projectPoints Jacobian and the edges' normals (S, 2)."""
    p, J = cv2.projectPoints(obj, x[:3], x[3:], K, None)
    P = p.reshape(-1, 2)
    ends = _ends(len(P) // 4)
    d = P[ends[:, 1]] - P
    n = d[:, ::-1] * _FLIP / np.sqrt((d * d) @ _ONES2)[:, None]  # outward: d turned -90 deg (y down)
    r = ((q - P[:, None, :]) * n[:, None, :]) @ _ONES2
    return r, _rows(J, n, ends, T), P, J, n


def _rows(J: np.ndarray, n: np.ndarray, ends: np.ndarray, T: int, cols: slice = slice(0, 6)) -> np.ndarray:
    """The points' Jacobian rows (S, T, k) from cv2.projectPoints' Jacobian J (2 x 4 M, >= 6) of the corners and
    the edges' outward unit normals n (S, 2): minus n^T ((1 - s) dP_start/dx + s dP_end/dx), x J's columns
    ``cols`` (the pose's; 6:10 the intrinsics fx, fy, cx, cy)."""
    k = cols.stop - cols.start
    AB = n[:, None, None, :] @ J[:, cols].reshape(-1, 2, k)[ends]  # (S, 2, 1, k): n^T dP/dx at both ends
    return _minus_weights(T) @ AB.reshape(-1, 2, k)


@functools.lru_cache(maxsize=16)
def _ones(n: int) -> np.ndarray:
    return np.ones(n)


_ONES2 = np.ones(2)
_FLIP = np.array([1.0, -1.0])


@functools.lru_cache(maxsize=64)
def _ends(M: int) -> np.ndarray:
    """(4 M, 2): each edge's start and end corner among 4 M corners (edge e from corner e to its marker's next)."""
    e = np.arange(4 * M)
    return np.column_stack([e, e.reshape(M, 4)[:, _NEXT].ravel()])


@functools.lru_cache(maxsize=16)
def _minus_weights(T: int) -> np.ndarray:
    return -_weights(T)


@functools.lru_cache(maxsize=16)
def _moments(T: int) -> np.ndarray:
    """(T, 3): (1 - s)^2, (1 - s) s, s^2 per station."""
    B = _weights(T)
    return np.column_stack([B[:, 0] ** 2, B[:, 0] * B[:, 1], B[:, 1] ** 2])


def _edge_noise(wr: np.ndarray, r: np.ndarray, w: np.ndarray, n_e: np.ndarray,
                T: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each edge's point noise (S,) px^2: the residuals' (S, T) scatter about their own best line along the edge
    (2 dof taken), points weighted 0/1 by ``w`` (``wr`` = w r, ``n_e`` their count per edge); also each edge's
    residual sum and sum of squares."""
    M00, M01, M11 = (w @ _moments(T)).T
    m0, m1 = (wr @ _weights(T)).T
    fitted = (M11 * m0 * m0 - 2 * M01 * m0 * m1 + M00 * m1 * m1) / np.maximum(M00 * M11 - M01 * M01, 1e-12)
    r2 = (wr * r) @ _ones(T)
    return np.maximum(r2 - fitted, 0.0) / np.maximum(n_e - 2, 1.0), m0 + m1, r2


def _covariance(W: np.ndarray, Ww: np.ndarray, w: np.ndarray, r_sum: np.ndarray, A: np.ndarray,
                sigma2: np.ndarray, n_e: np.ndarray, used: np.ndarray, shift_var: np.ndarray | None,
                line_prior: tuple[float, float] | None) -> EdgeCovariance:
    """A (W^T C W) A for the three error kinds' C (A = (W^T W)^-1); tau^2 from E[sum_e (sum_i r_i)^2 / n_e] =
    tr(E P C P) (E: each edge's mean projector, P = I - W A W^T) with the other two kinds known, pooled with
    ``line_prior``; ``r_sum`` (S,) each edge's residual sum.  Traces of products of symmetric 6 x 6 matrices
    as sums of their elementwise products."""
    S, T, _ = W.shape
    inv_n = 1 / np.maximum(n_e, 1.0)
    q = (w[:, None, :] @ W).reshape(S, 6)  # each edge's sum of rows
    Hn = (Ww * np.repeat(sigma2, T)[:, None]).T @ W.reshape(-1, 6)
    qn = q * inv_n[:, None]
    Qq, Qqn = q.T @ q, qn.T @ q
    AQqnA = A @ Qqn @ A
    observed = float((r_sum * r_sum) @ inv_n)
    noise = float(sigma2 @ (n_e > 0) - 2 * (((q @ A) * qn) @ _ONES6) @ sigma2 + np.vdot(Hn, AQqnA))
    coef = float(n_e.sum() - 2 * np.vdot(A, Qq) + np.vdot(Qq, AQqnA))
    C = Hn
    shift_part = 0.0
    if shift_var is not None:
        var = np.asarray(shift_var, dtype=np.float64) * used
        Qm = q.reshape(-1, 4, 6).sum(axis=1)  # each marker's (M, 6): its four edges move out together
        Qmv = Qm * var[:, None]
        Qd = Qmv.T @ Qm
        # tr(E P C_d P) = sum_m var_m n_m - 2 sum_m var_m Q_m^T A Q_m + tr(A Q_d A Q_qn)
        shift_part = float(var @ n_e.reshape(-1, 4).sum(axis=1) - 2 * np.vdot(Qmv @ A, Qm) + np.vdot(Qd, AQqnA))
        C = C + Qd
    excess = observed - noise - shift_part
    e_sum, c_sum = (excess, coef) if line_prior is None else (excess + line_prior[0], coef + line_prior[1])
    tau2 = max(e_sum / c_sum, 0.0) if c_sum > 0 else 0.0
    cov = A @ (C + tau2 * Qq) @ A
    return EdgeCovariance(cov if cov.diagonal().min() > 0 else None, tau2, excess, coef)  # NaN fails too


_ONES6 = np.ones(6)
