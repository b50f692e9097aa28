"""Camera intrinsics from board views: OpenCV's calibration, outlier views removed and the solve repeated.

``calibrate_views`` runs ``cv2.calibrateCamera`` (pinhole with 5 coefficients; the intrinsics' standard
deviations and per-view errors as ``calibrateCameraExtended`` gives them, from ``intrinsic_std_devs``),
``cv2.calibrateCameraExtended`` (the rational model with 8) or ``cv2.fisheye.calibrate`` on every view, drops the views whose RMS reprojection error is far above
the median (a blurred frame, a mis-detected corner) and solves again, until no view is an outlier.  Every
pass is kept (``CalibrationOutcome.passes``) so a report can show what rejecting changed.  It also says when
the views constrain the focal length poorly (all nearly fronto-parallel).  Inputs are plain arrays so any
board detector feeds it; lengths are metres, image points pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from surgapp.errors import ConfigError
from surgapp.geometry import Ts_from_rvecs_tvecs

MODELS = ("pinhole", "rational", "fisheye")
#: Fewest views calibrated from: with fewer, 9+ unknowns rest on too few independent board poses.
MIN_VIEWS = 6
#: Fewest points one view must have (a homography needs 4; a few more make the view worth its extrinsics).
MIN_VIEW_POINTS = 8
#: Views tilted less than this (deg) leave the focal length and the board distance confounded.
FRONTO_PARALLEL_DEG = 12.0

_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, float(np.finfo(float).eps))  # OpenCV's own


@dataclass(frozen=True)
class CalibrationPass:
    """One solve over a set of views (indices into the caller's view list)."""

    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    views: tuple[int, ...]
    per_view_rms_px: tuple[float, ...]  # in the order of ``views``
    T_camera_board: tuple[np.ndarray, ...]  # each view's board pose, same order
    std_intrinsics: dict | None  # fx, fy, cx, cy (px) and dist (list); None for fisheye (OpenCV gives none)

    @property
    def tilts_deg(self) -> np.ndarray:
        """Angle between each view's board normal and the optical axis."""
        n_z = np.array([T[2, 2] for T in self.T_camera_board], dtype=np.float64)
        return np.degrees(np.arccos(np.clip(np.abs(n_z), 0.0, 1.0)))


@dataclass(frozen=True)
class CalibrationOutcome:
    """All passes (first: every view; last: the result), the views rejected, and warnings for the user."""

    model: str
    size: tuple[int, int]
    passes: tuple[CalibrationPass, ...]
    rejected: tuple[int, ...]
    warnings: tuple[str, ...] = field(default=())

    @property
    def final(self) -> CalibrationPass:
        return self.passes[-1]


def calibrate_views(object_points: Sequence[np.ndarray], image_points: Sequence[np.ndarray], size: tuple[int, int],
                    *, model: str = "pinhole", reject_factor: float = 3.0, reject_min_px: float = 0.2,
                    min_views: int = MIN_VIEWS, max_rounds: int = 5) -> CalibrationOutcome:
    """Calibrate from per-view (N_i, 3) board points and their (N_i, 2) image points; see the module docstring.

    A view is an outlier when its RMS exceeds both ``reject_factor`` x the median view RMS and the median
    + ``reject_min_px`` (so near-perfect views are never dropped for being a little worse than perfect).
    Rejection stops before fewer than ``min_views`` remain.  ConfigError when the views cannot calibrate.
    """
    if model not in MODELS:
        raise ConfigError(f"calibration model {model!r} is not one of {', '.join(MODELS)}")
    objs = [np.asarray(o, dtype=np.float64).reshape(-1, 3) for o in object_points]
    imgs = [np.asarray(i, dtype=np.float64).reshape(-1, 2) for i in image_points]
    if len(objs) != len(imgs) or any(len(o) != len(i) for o, i in zip(objs, imgs)):
        raise ValueError("object_points and image_points must pair up view by view and point by point")
    usable = [k for k in range(len(objs)) if usable_view(objs[k])]
    if len(usable) < min_views:
        raise ConfigError(f"only {len(usable)} usable board view{'s' if len(usable) != 1 else ''} (at least "
                          f"{min_views} needed, each with {MIN_VIEW_POINTS}+ corners not on one line); show the "
                          f"board in more poses: tilted, near and far, across the whole image")
    views = list(usable)
    passes = [_solve(objs, imgs, views, size, model)]
    rejected: list[int] = []
    for _ in range(max_rounds):
        bad = outlier_views(passes[-1].per_view_rms_px, reject_factor, reject_min_px)
        if not bad or len(views) - len(bad) < min_views:
            break
        drop = {passes[-1].views[b] for b in bad}
        rejected += sorted(drop)
        views = [v for v in views if v not in drop]
        passes.append(_solve(objs, imgs, views, size, model))
    return CalibrationOutcome(model, (int(size[0]), int(size[1])), tuple(passes), tuple(rejected),
                              tuple(w for w in [focal_warning(passes[-1])] if w))


def usable_view(object_points: np.ndarray) -> bool:
    """At least MIN_VIEW_POINTS points that do not all lie on one line (a line gives no homography)."""
    pts = np.asarray(object_points, dtype=np.float64).reshape(-1, 3)
    if len(pts) < MIN_VIEW_POINTS:
        return False
    d = pts - pts.sum(axis=0) / len(pts)
    (a, b, c), (_, e, f), (_, _, i) = (d.T @ d).tolist()
    # the scatter matrix's 2x2 principal minors sum to l0 l1 + l0 l2 + l1 l2 (its eigenvalues l0 <= l1 <= l2):
    # 0 for points on one line, and between l1 l2 and 3 l1 l2, so over its trace squared about l1 / l2
    minors = a * e - b * b + a * i - c * c + e * i - f * f
    return minors > 1e-6 * (a + e + i) ** 2


def outlier_views(per_view_rms: Sequence[float], factor: float, min_excess_px: float) -> list[int]:
    """Positions of the views whose RMS is above ``factor`` x the median and the median + ``min_excess_px``."""
    rms = np.asarray(per_view_rms, dtype=np.float64)
    if rms.size == 0:
        return []
    med = float(np.median(rms))
    return np.flatnonzero((rms > factor * med) & (rms > med + min_excess_px)).tolist()


def focal_warning(p: CalibrationPass) -> str | None:
    """A warning when every view is within FRONTO_PARALLEL_DEG of fronto-parallel (focal poorly constrained)."""
    tilts = p.tilts_deg
    if tilts.size and float(tilts.max()) < FRONTO_PARALLEL_DEG:
        std = f" (std dev of fx {p.std_intrinsics['fx']:.2f} px)" if p.std_intrinsics else ""
        return (f"every view is nearly fronto-parallel (largest tilt {tilts.max():.1f} deg): the focal length is "
                f"poorly constrained{std}; add views with the board tilted 20-45 degrees")
    return None


def _solve(objs: list[np.ndarray], imgs: list[np.ndarray], views: list[int], size: tuple[int, int],
           model: str) -> CalibrationPass:
    o = [objs[k].astype(np.float32) for k in views]
    i = [imgs[k].astype(np.float32) for k in views]
    size = (int(size[0]), int(size[1]))
    try:
        if model == "fisheye":
            return _solve_fisheye(o, i, views, size)
        if model == "pinhole":
            rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(o, i, size, None, None, flags=0, criteria=_CRITERIA)
            dist = np.asarray(dist, dtype=np.float64).ravel()[:5]
            std, per_view = intrinsic_std_devs(o, i, K, dist, rvecs, tvecs)
        else:
            rms, K, dist, rvecs, tvecs, std, _, per_view = cv2.calibrateCameraExtended(
                o, i, size, None, None, flags=cv2.CALIB_RATIONAL_MODEL, criteria=_CRITERIA)
            dist = np.asarray(dist, dtype=np.float64).ravel()[:8]
    except cv2.error as exc:
        raise ConfigError(f"OpenCV could not calibrate from these {len(views)} views ({_cv_reason(exc)}); the "
                          f"views are degenerate: show the board tilted and at several distances") from None
    std = np.asarray(std, dtype=np.float64).ravel()
    std_intrinsics = {"fx": float(std[0]), "fy": float(std[1]), "cx": float(std[2]), "cy": float(std[3]),
                      "dist": std[4:4 + len(dist)].tolist()}
    return CalibrationPass(np.asarray(K, dtype=np.float64), dist, float(rms), tuple(views),
                           tuple(float(e) for e in np.asarray(per_view).ravel()), tuple(Ts_from_rvecs_tvecs(rvecs, tvecs)),
                           std_intrinsics)


def intrinsic_std_devs(objs: Sequence[np.ndarray], imgs: Sequence[np.ndarray], K: np.ndarray, dist: np.ndarray,
                       rvecs: Sequence[np.ndarray], tvecs: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The standard deviations of (fx, fy, cx, cy, dist...) at a pinhole calibration's solution, and each view's
    RMS reprojection error: what ``cv2.calibrateCameraExtended`` reports (equal to ~1e-6 relative).

    Written here because calibrateCameraExtended gets the intrinsics' block of the covariance by an SVD of the
    whole (4 + n_dist + 6 views)-square JtJ (~7 ms of 25 views, a quarter of the solve); the same block is the
    inverse of the Schur complement of the views' 6 x 6 blocks, built from ``cv2.projectPoints``' Jacobians.
    The residual variance is OpenCV's: squared errors over (2 x points - parameters).
    """
    n_in = 4 + len(dist)
    JtJ, squared, counts = [], [], []
    for o, i, r, t in zip(objs, imgs, rvecs, tvecs):
        proj, J = cv2.projectPoints(o, r, t, K, dist)
        e = (proj.reshape(-1, 2) - np.asarray(i, dtype=np.float64).reshape(-1, 2)).ravel()
        J = J[:, :6 + n_in]  # columns: rvec, tvec, fx fy, cx cy, dist
        JtJ.append(J.T @ J)
        squared.append(e @ e)
        counts.append(len(e) // 2)
    JtJ, squared, counts = np.asarray(JtJ), np.asarray(squared), np.asarray(counts)
    W = JtJ[:, :6, 6:]
    schur = JtJ[:, 6:, 6:].sum(axis=0) - np.einsum("vji,vjk->ik", W, np.linalg.solve(JtJ[:, :6, :6], W))
    sigma2 = squared.sum() / max(2 * counts.sum() - n_in - 6 * len(counts), 1)
    cov = np.linalg.pinv(schur, hermitian=True)
    return np.sqrt(np.clip(np.diag(cov), 0.0, None) * sigma2), np.sqrt(squared / counts)


def _solve_fisheye(o: list[np.ndarray], i: list[np.ndarray], views: list[int], size: tuple[int, int]) -> CalibrationPass:
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    objs = [p.reshape(-1, 1, 3).astype(np.float64) for p in o]
    imgs = [p.reshape(-1, 1, 2).astype(np.float64) for p in i]
    rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate(objs, imgs, size, None, None, flags=flags, criteria=_CRITERIA)
    per_view = []
    for obj, img, r, t in zip(objs, imgs, rvecs, tvecs):
        proj, _ = cv2.fisheye.projectPoints(obj, r, t, K, D)
        per_view.append(float(np.sqrt(np.mean(np.sum((proj - img).reshape(-1, 2) ** 2, axis=1)))))
    return CalibrationPass(np.asarray(K, dtype=np.float64), np.asarray(D, dtype=np.float64).ravel(), float(rms),
                           tuple(views), tuple(per_view), tuple(Ts_from_rvecs_tvecs(rvecs, tvecs)), None)


def _cv_reason(exc: cv2.error) -> str:
    text = str(exc).strip().splitlines()
    return (text[-1] if text else "cv2.error").strip()[:160]


def reprojections(p: CalibrationPass, model: str, object_points: np.ndarray, position: int) -> np.ndarray:
    """The (N, 2) re-projection of one used view's board points (``position`` in ``p.views``)."""
    T = p.T_camera_board[position]
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    obj = np.asarray(object_points, dtype=np.float64).reshape(-1, 1, 3)
    if model == "fisheye":
        tvec = np.ascontiguousarray(T[:3, 3].reshape(3, 1))
        return cv2.fisheye.projectPoints(obj, rvec, tvec, p.K, p.dist)[0].reshape(-1, 2)
    return cv2.projectPoints(obj, rvec, T[:3, 3], p.K, p.dist)[0].reshape(-1, 2)
