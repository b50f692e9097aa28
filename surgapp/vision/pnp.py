"""One camera pose solver for every plugin: OpenCV's PnP methods, optional RANSAC, LM refinement, errors.

``solve_pnp`` returns ``T_camera_object`` with the inliers and per-point reprojection errors;
``solve_pnp_both`` returns both solutions of a planar target's ambiguity (IPPE); ``reprojection_errors``
is the one reprojection-error function; ``pose_covariance`` the pose's 6x6 covariance from the LM
Jacobian (``cv2.projectPoints``' own).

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
