"""One camera pose solver for every plugin: OpenCV's PnP methods, optional RANSAC, LM refinement, errors.

``solve_pnp`` returns ``T_camera_object`` with the inliers and per-point reprojection errors;
``solve_pnp_both`` returns both solutions of a planar target's ambiguity (IPPE); ``reprojection_errors``
is the one reprojection-error function; ``pose_covariance`` the pose's 6x6 covariance from the LM
Jacobian (``cv2.projectPoints``' own).  For trackers: ``refine_pose`` (Gauss-Newton from a close start,
returning the Jacobian it ends on), ``modelled_pose_covariance`` (the pose's covariance for modelled corner
errors of square markers: fitted edge lines, plus what the residuals hold beyond them) and
``point_covariance`` (a point carried by the pose, e.g. a tool tip).

Fisheye lenses (``fisheye=True``, 4 coefficients of ``cv2.fisheye``): the image points are undistorted
into the pinhole image of the same K, solved there, then refined on the raw pixels with SciPy's
least squares through ``cv2.fisheye.projectPoints`` (OpenCV has no LM refinement for the fisheye model).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from surgapp.errors import SurgappError
from surgapp.geometry import T_from_rvec_tvec, rvec_tvec_from_T

METHODS = {"sqpnp": cv2.SOLVEPNP_SQPNP, "ippe": cv2.SOLVEPNP_IPPE, "ippe_square": cv2.SOLVEPNP_IPPE_SQUARE,
           "epnp": cv2.SOLVEPNP_EPNP, "iterative": cv2.SOLVEPNP_ITERATIVE}
_MIN_POINTS = {"sqpnp": 3, "ippe": 4, "ippe_square": 4, "epnp": 4, "iterative": 4}
_MIN_POINTS_OF = {METHODS[m]: n for m, n in _MIN_POINTS.items()}


class PnPError(SurgappError):
    """No pose: too few points, a degenerate configuration, or a solution behind the camera."""


@dataclass(frozen=True)
class PnPResult:
    """``T`` = T_camera_object (4x4); ``inliers`` indices into the input points; ``errors_px`` the
    reprojection error of every input point (px); ``rms_px`` their RMS over the inliers."""

    T: np.ndarray
    inliers: np.ndarray
    errors_px: np.ndarray
    rms_px: float

    @property
    def rvec(self) -> np.ndarray:
        return rvec_tvec_from_T(self.T)[0]

    @property
    def tvec(self) -> np.ndarray:
        return rvec_tvec_from_T(self.T)[1]


def solve_pnp(object_points: np.ndarray, image_points: np.ndarray, K: np.ndarray, dist: np.ndarray | None, *,
              method: str = "sqpnp", ransac: bool = False, ransac_threshold_px: float = 4.0,
              refine: bool = True, fisheye: bool = False, ransac_iterations: int = 200,
              ransac_confidence: float = 0.99) -> PnPResult:
    """``T_camera_object`` from 3D-2D correspondences; PnPError when there is no pose.

    ``method`` picks OpenCV's solver (``sqpnp`` any configuration, ``ippe`` planar, ``ippe_square`` a
    marker's 4 corners in ``marker_object_points`` order, ``epnp``, ``iterative``); ``ransac`` runs
    ``cv2.solvePnPRansac`` with that solver on the inliers; ``refine`` polishes the pose on the inliers
    with Levenberg-Marquardt (``cv2.solvePnPRefineLM``).
    """
    obj, img = _points(object_points, image_points)
    K = np.asarray(K, dtype=np.float64)
    dist = _dist(dist, fisheye)
    if method not in METHODS:
        raise ValueError(f"unknown PnP method {method!r}; valid: {', '.join(METHODS)}")
    if len(obj) < _MIN_POINTS[method] or (method == "ippe_square" and len(obj) != 4):
        raise PnPError(f"PnP ({method}) needs {'exactly' if method == 'ippe_square' else 'at least'} "
                       f"{_MIN_POINTS[method]} points, got {len(obj)}")
    if ransac and method == "ippe_square":
        raise ValueError("RANSAC on a single marker's 4 corners makes no sense; use method='ippe_square' alone")
    # Fisheye: solve in the pinhole image of the same K, refine on the raw pixels below.
    solve_img, solve_dist = (_fisheye_to_pinhole(img, K, dist), None) if fisheye else (img, dist)
    rvec, tvec, inliers = _initial(obj, solve_img, K, solve_dist, METHODS[method], ransac, ransac_threshold_px,
                                   ransac_iterations, ransac_confidence)
    if refine and len(inliers) >= 3:
        if fisheye:
            rvec, tvec = _refine_fisheye(obj[inliers], img[inliers], K, dist, rvec, tvec)
        else:
            rvec, tvec = cv2.solvePnPRefineLM(obj[inliers], img[inliers], K, dist, rvec, tvec)
    T = T_from_rvec_tvec(rvec, tvec)
    if not np.all((obj @ T[:3, :3].T + T[:3, 3])[inliers, 2] > 0):
        raise PnPError("PnP: the solution puts points behind the camera (a mirrored or degenerate configuration)")
    errors = reprojection_errors(obj, img, T, K, dist, fisheye=fisheye)
    return PnPResult(T, inliers, errors, _rms(errors[inliers]))


def solve_pnp_both(object_points: np.ndarray, image_points: np.ndarray, K: np.ndarray, dist: np.ndarray | None, *,
                   method: str = "ippe", refine: bool = False) -> list[PnPResult]:
    """Both IPPE solutions of a planar target (``ippe``; ``ippe_square`` for a marker's 4 corners), sorted
    by RMS reprojection error: a marker seen nearly front-on at a distance has two poses that explain the
    image almost equally well.  Solutions behind the camera are dropped; PnPError when none is left."""
    obj, img = _points(object_points, image_points)
    K = np.asarray(K, dtype=np.float64)
    dist = _dist(dist, False)
    if method not in ("ippe", "ippe_square"):
        raise ValueError(f"solve_pnp_both needs method 'ippe' or 'ippe_square', got {method!r}")
    if len(obj) < 4 or (method == "ippe_square" and len(obj) != 4):
        raise PnPError(f"PnP ({method}) needs {'exactly' if method == 'ippe_square' else 'at least'} 4 points, "
                       f"got {len(obj)}")
    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, K, dist, flags=METHODS[method])
    except cv2.error as exc:
        raise PnPError(f"PnP ({method}) failed: {str(exc).strip().splitlines()[-1]}") from None
    everything = np.arange(len(obj))
    out = []
    for rvec, tvec in zip(rvecs[:n], tvecs[:n]):
        if refine:
            rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
        T = T_from_rvec_tvec(rvec, tvec)
        if np.all((obj @ T[:3, :3].T + T[:3, 3])[:, 2] > 0):
            errors = reprojection_errors(obj, img, T, K, dist)
            out.append(PnPResult(T, everything, errors, _rms(errors)))
    if not out:
        raise PnPError(f"PnP ({method}): no solution in front of the camera")
    return sorted(out, key=lambda r: r.rms_px)


def reprojection_errors(object_points: np.ndarray, image_points: np.ndarray, T: np.ndarray, K: np.ndarray,
                        dist: np.ndarray | None, *, fisheye: bool = False) -> np.ndarray:
    """Per-point distance (px) between ``image_points`` and ``object_points`` projected through ``T_camera_object``."""
    obj, img = _points(object_points, image_points)
    return np.linalg.norm(project(obj, T, K, dist, fisheye=fisheye) - img, axis=1)


def project(object_points: np.ndarray, T: np.ndarray, K: np.ndarray, dist: np.ndarray | None, *,
            fisheye: bool = False) -> np.ndarray:
    """Pixels (N, 2) of ``object_points`` (N, 3) seen through ``T_camera_object`` (cv2.projectPoints)."""
    obj = np.asarray(object_points, dtype=np.float64).reshape(-1, 1, 3)
    rvec, tvec = rvec_tvec_from_T(T)
    K = np.asarray(K, dtype=np.float64)
    if fisheye:
        return cv2.fisheye.projectPoints(obj, rvec.reshape(3, 1), tvec.reshape(3, 1), K, _dist(dist, True))[0] \
            .reshape(-1, 2)
    return cv2.projectPoints(obj, rvec, tvec, K, _dist(dist, False))[0].reshape(-1, 2)


def pose_covariance(result: PnPResult, object_points: np.ndarray, image_points: np.ndarray, K: np.ndarray,
                    dist: np.ndarray | None, sigma_px: float | None = None, *, fisheye: bool = False) -> np.ndarray:
    """Covariance (6x6, order rvec then tvec: rad and m) of ``result``'s pose from the reprojection Jacobian
    at the inliers: ``sigma^2 (J^T J)^-1``, with ``sigma`` the residuals' standard deviation
    (``sqrt(sum r^2 / (2N - 6))``) when ``sigma_px`` is None."""
    obj, img = _points(object_points, image_points)
    idx = result.inliers
    obj, img = obj[idx], img[idx]
    if len(obj) < 4:
        raise PnPError(f"pose covariance needs at least 4 inliers, got {len(obj)}")
    rvec, tvec = rvec_tvec_from_T(result.T)
    K = np.asarray(K, dtype=np.float64)
    if fisheye:
        proj, J = cv2.fisheye.projectPoints(obj.reshape(-1, 1, 3), rvec.reshape(3, 1), tvec.reshape(3, 1), K,
                                            _dist(dist, True))
        J = J[:, 8:14]  # columns: f (2), c (2), k (4), rvec (3), tvec (3), alpha
    else:
        proj, J = cv2.projectPoints(obj.reshape(-1, 1, 3), rvec, tvec, K, _dist(dist, False))
        J = J[:, :6]  # columns: rvec (3), tvec (3), f, c, distortion
    if sigma_px is None:
        r = proj.reshape(-1, 2) - img
        sigma_px = float(np.sqrt(np.sum(r ** 2) / max(2 * len(obj) - 6, 1)))
    JtJ = J.T @ J
    if np.linalg.cond(JtJ) > 1e15:
        raise PnPError("pose covariance: the points do not constrain all six pose parameters")
    return sigma_px ** 2 * np.linalg.inv(JtJ)


def refine_pose(object_points: np.ndarray, image_points: np.ndarray, K: np.ndarray, dist: np.ndarray,
                rvec: np.ndarray, tvec: np.ndarray, *, iterations: int = 6,
                tol: float = 1e-5) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Newton on the reprojection error from a pose within a pixel or so (a tracker's prediction):
    rvec (3, 1), tvec (3, 1), residuals (2N,) projected - observed (px) and the Jacobian (2N, 6) (rvec, tvec),
    both at the returned pose (to first order in the last step when it is below ``tol`` (rad, m); projected
    again there when the steps run out first).  Hand-written rather than ``cv2.solvePnPRefineLM`` because the covariance
    needs that Jacobian (LM would be followed by one more projection) and near the optimum Gauss-Newton's
    2-3 steps are LM's without its damping.  Raises PnPError when a step is singular or diverges."""
    obj = np.asarray(object_points, dtype=np.float64).reshape(-1, 3)
    img = np.asarray(image_points, dtype=np.float64).reshape(-1)
    x = np.concatenate([np.asarray(rvec, np.float64).ravel(), np.asarray(tvec, np.float64).ravel()])
    for _ in range(iterations):
        proj, J = cv2.projectPoints(obj, x[:3], x[3:], K, dist)
        r, J = proj.reshape(-1) - img, J[:, :6]
        ok, dx = cv2.solve(J.T @ J, J.T @ r[:, None], flags=cv2.DECOMP_CHOLESKY)
        if not ok:
            raise PnPError("pose refinement: the points do not constrain all six pose parameters")
        dx = dx.ravel()
        x -= dx
        if abs(dx).max() < tol:  # converged (quadratically: the next step would be ~tol^2): r, J to first order
            r = r - J @ dx
            break
    else:  # not converged in ``iterations`` steps: r and J are re-measured at the pose returned
        if np.isfinite(x).all():
            proj, J = cv2.projectPoints(obj, x[:3], x[3:], K, dist)
            r, J = proj.reshape(-1) - img, J[:, :6]
    if not np.isfinite(x).all() or x[5] <= 0:
        raise PnPError("pose refinement diverged")
    return x[:3].reshape(3, 1), x[3:].reshape(3, 1), r, J


def modelled_pose_covariance(J: np.ndarray, residuals: np.ndarray, corner_covariance: np.ndarray,
                             line_jacobian: np.ndarray, A: np.ndarray | None = None) -> np.ndarray:
    """The least-squares pose's covariance A J^T S J A (rvec, tvec; A = (J^T J)^-1, J (2N, 6) the reprojection
    Jacobian, N = 4M corners of M square markers, x0 y0 x1 y1 ... per marker) for corner errors of covariance

        S = S_fit + tau^2 L + s^2 I.

    S_fit (``corner_covariance``, (M, 8, 8)): what the corner refinement measured (each edge line's offset and
    angle from the scatter of its own points, carried to the corners it passes through; the edge-shift
    estimate's spread).  The residuals r hold more than that (edges that are not straight steps; a model's own
    error after calibration): two kinds, estimated on r each frame by their moments (E[r.r] and E[r.L r], the
    residual projector P = I - J A J^T): errors shared along each edge line (tau^2 per px of line offset;
    L = G G^T with G ``line_jacobian`` (M, 8, 4), ``surgapp.vision.detection.corner_line_jacobian``: the
    structure that correlates a marker's corners) and errors of single corners (s^2 per coordinate).  Where
    the two moments give one of them negative, all of r's excess goes to the other.  Nothing is scaled to fit
    true errors."""
    M = len(corner_covariance)
    if A is None:
        A = cv2.invert(J.T @ J, flags=cv2.DECOMP_CHOLESKY)[1]
    L = line_jacobian @ line_jacobian.transpose(0, 2, 1)  # (M, 8, 8) blocks: all products stay per marker or 6 x 6
    Jm = J.reshape(M, 8, 6)
    X = np.stack([corner_covariance, L, L @ corner_covariance, L @ L])  # S, L, LS, LL: (4, M, 8, 8)
    JS, JL, JLS, JLL = (Jm.transpose(0, 2, 1) @ X @ Jm).sum(axis=1)  # J^T X J, 6 x 6 each
    trS, trL, trLS, trLL = X.diagonal(axis1=2, axis2=3).sum(axis=(1, 2))
    AJS, AJL = A @ JS, A @ JL
    tr_PS, tr_PL = trS - AJS.trace(), trL - AJL.trace()
    # tr(L P X P) = tr(L X) - 2 tr(A J^T L X J) + tr(A J^T L J A J^T X J), X = S or L; tr(B C) = sum(B * C^T)
    tr_LPSP = trLS - 2 * (A * JLS.T).sum() + (AJL * AJS.T).sum()
    tr_LPLP = trLL - 2 * (A * JLL.T).sum() + (AJL * AJL.T).sum()
    r = np.asarray(residuals, dtype=np.float64).ravel()
    rm = r.reshape(M, 8, 1)
    e0, e1 = float(r @ r) - tr_PS, float((rm.transpose(0, 2, 1) @ L @ rm).sum()) - tr_LPSP
    a, b, c, d = tr_PL, len(r) - 6.0, tr_LPLP, tr_PL
    det = a * d - b * c  # 2 x 2 by Cramer's rule (numpy.linalg's per-call overhead is ~20 us)
    tau2, s2 = ((d * e0 - b * e1) / det, (a * e1 - c * e0) / det) if det != 0 else (-1.0, -1.0)
    if tau2 < 0 or s2 < 0:
        e = max(e0, 0.0)
        tau2, s2 = (e / a, 0.0) if tau2 >= 0 else (0.0, e / b)
    return (AJS + tau2 * AJL) @ A + s2 * A


def point_covariance(rvec: np.ndarray, point: np.ndarray, covariance: np.ndarray,
                     dR: np.ndarray | None = None) -> np.ndarray:
    """Covariance (3x3) of ``R(rvec) point + t`` from the pose covariance (rvec, tvec; 6x6), first order.

    d(R(r) p)/dr from OpenCV's Rodrigues Jacobian dR/dr (3 x 9, row k = dR/dr_k row-major; ``dR`` when the caller
    has it from its own ``cv2.Rodrigues(rvec)``), which equals -R [p]x Jr(r) with Jr SO(3)'s right Jacobian."""
    if dR is None:
        _, dR = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    J = np.empty((3, 6))
    J[:, :3] = (dR.reshape(3, 3, 3) @ np.asarray(point, dtype=np.float64)).T  # [i, k] = sum_j dR_ij/dr_k p_j
    J[:, 3:] = _EYE3
    return J @ covariance @ J.T


_EYE3 = np.eye(3)


# ------------------------------------------------------------------------------------------------ helpers

def _points(object_points: np.ndarray, image_points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    obj = np.asarray(object_points, dtype=np.float64).reshape(-1, 3)
    img = np.asarray(image_points, dtype=np.float64).reshape(-1, 2)
    if len(obj) != len(img):
        raise ValueError(f"PnP needs as many object points as image points, got {len(obj)} and {len(img)}")
    if not (np.all(np.isfinite(obj)) and np.all(np.isfinite(img))):
        raise PnPError("PnP: the points contain NaN or infinite values")
    return obj, img


def _dist(dist: np.ndarray | None, fisheye: bool) -> np.ndarray:
    if dist is None:
        return np.zeros(4 if fisheye else 5)
    d = np.asarray(dist, dtype=np.float64).reshape(-1)
    if fisheye and d.size != 4:
        raise ValueError(f"a fisheye model has 4 distortion coefficients, got {d.size}")
    return d if d.size else np.zeros(4 if fisheye else 5)


def _rms(errors: np.ndarray) -> float:
    return float(np.sqrt(np.mean(errors ** 2))) if len(errors) else float("nan")


def _initial(obj: np.ndarray, img: np.ndarray, K: np.ndarray, dist: np.ndarray | None, flag: int, ransac: bool,
             threshold_px: float, iterations: int, confidence: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    try:
        inliers = np.arange(len(obj), dtype=np.intp)
        if ransac:
            # Minimal samples by AP3P (4 points, any configuration): OpenCV's RANSAC sampling with the other
            # solvers' own minimal sets fails on planar targets (measured: 8 of 45 true inliers kept with
            # SQPnP or EPnP on a board with 25 % outliers, all 45 with AP3P).  The pose is then solved on
            # the inliers with the method asked for.
            ok, _, _, found = cv2.solvePnPRansac(obj, img, K, dist, iterationsCount=iterations,
                                                 reprojectionError=threshold_px, confidence=confidence,
                                                 flags=cv2.SOLVEPNP_AP3P)
            inliers = np.zeros(0, dtype=np.intp) if found is None else np.sort(found.reshape(-1).astype(np.intp))
            if not ok or len(inliers) < max(4, _MIN_POINTS_OF[flag]):
                raise PnPError(f"PnP RANSAC found no pose with >= 4 inliers within {threshold_px} px "
                               f"among {len(obj)} points")
        ok, rvec, tvec = cv2.solvePnP(obj[inliers], img[inliers], K, dist, flags=flag)
    except cv2.error as exc:
        raise PnPError(f"PnP failed: {str(exc).strip().splitlines()[-1]}") from None
    if not ok or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        raise PnPError(f"PnP found no pose from {len(obj)} points (degenerate configuration?)")
    return rvec, tvec, inliers


def _fisheye_to_pinhole(img: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    return cv2.fisheye.undistortPoints(img.reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)


def _refine_fisheye(obj: np.ndarray, img: np.ndarray, K: np.ndarray, dist: np.ndarray, rvec: np.ndarray,
                    tvec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from scipy.optimize import least_squares

    def residuals(x: np.ndarray) -> np.ndarray:
        proj = cv2.fisheye.projectPoints(obj.reshape(-1, 1, 3), x[:3].reshape(3, 1), x[3:].reshape(3, 1), K, dist)[0]
        return (proj.reshape(-1, 2) - img).ravel()

    x0 = np.concatenate([np.asarray(rvec, float).ravel(), np.asarray(tvec, float).ravel()])
    fit = least_squares(residuals, x0, method="lm", xtol=1e-12, ftol=1e-12)
    return fit.x[:3], fit.x[3:]
