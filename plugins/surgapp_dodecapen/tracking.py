"""Pen tracking (paper 002, III-C): markers -> correspondences on the model -> one pose with its uncertainty.

Per frame: ArUco detection in a region of interest around the previous projection of the model (full-frame
fallback when the pen is not found there), each marker's corners re-fitted on its edges (the core's
``refine_corners_on_edges``: OpenCV's SUBPIX corners are biased ~0.2 px on rendered markers), every corner
matched to the model, ``solve_pnp`` (SQPnP start, LM refinement) with markers seen nearly edge-on dropped,
and with a single marker both IPPE solutions checked against the previous pose (a flip is rejected).

Beyond the paper, each pose carries its covariance from the refinement's Jacobian (``pose_covariance``),
propagated to the tip: the pen says when it is not to be trusted.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from surgapp.geometry import invert
from surgapp.vision.detection import make_detector, refine_corners_on_edges
from surgapp.vision.pnp import PnPError, PnPResult, pose_covariance, reprojection_errors, solve_pnp, solve_pnp_both

from surgapp_dodecapen.pen_model import PenModel
from surgapp.vision.so3 import right_jacobian, skew


@dataclass(frozen=True)
class TrackerSettings:
    roi: bool = True
    roi_margin: float = 0.35  # of the projected model's size, on each side
    refine: str = "edges"  # edges | subpix | contour | none
    max_oblique_deg: float = 70.0  # markers seen more edge-on than this are dropped when others remain
    ambiguity_ratio: float = 0.6  # single marker: IPPE solutions closer than this ratio of errors are ambiguous
    max_flip_deg: float = 30.0  # single marker: a pose this far from the previous one is a flip
    sigma_px: float | None = None  # corner noise for the covariance (None: from the residuals)
    min_sigma_px: float = 0.05  # floor of the residual-based sigma (few points underestimate it)
    # a search region larger than this is halved for detection (edges still fit at full size); measured on
    # rendered frames at 0.15 m halving cost 0.03 mm / 0.05 deg, so only very close pens are halved
    detect_max_px: int = 720
    # adaptive-threshold windows (px) of the detector: OpenCV's default 3..23 in steps of 10 thresholds the
    # image three times; two windows find the pen's markers at 0.15-0.5 m as well
    threshold_windows: tuple[int, int] = (5, 15)


@dataclass(frozen=True)
class Track:
    """One frame's tracking result.  ``T`` is T_camera_pen (None when not found; ``reason`` says why)."""

    T: np.ndarray | None
    covariance: np.ndarray | None  # 6x6, rvec (rad) then tvec (m)
    tip: np.ndarray | None  # tip in the camera frame (m)
    tip_covariance: np.ndarray | None  # 3x3 (m^2)
    ids: tuple[int, ...]  # markers used in the pose
    detected: tuple[int, ...]  # model markers detected
    corners: np.ndarray  # (N, 4, 2) detected model-marker corners (px)
    rms_px: float
    ms: float
    roi: tuple[int, int, int, int] | None  # x0, y0, x1, y1 of the search region (None: full frame)
    fallback: bool  # the region missed the pen and the full frame was searched
    reason: str = ""

    @property
    def found(self) -> bool:
        return self.T is not None

    @property
    def tip_sigma_m(self) -> float:
        """RMS 1-sigma of the tip position (sqrt(trace / 3)), m; inf when unknown."""
        return float(np.sqrt(np.trace(self.tip_covariance) / 3)) if self.tip_covariance is not None else np.inf


class PenTracker:
    """Tracks one pen model in a stream of images from one calibrated camera."""

    def __init__(self, model: PenModel, K: np.ndarray, dist: np.ndarray, settings: TrackerSettings = TrackerSettings()):
        self.model, self.settings = model, settings
        self.K, self.dist = np.asarray(K, dtype=float), np.asarray(dist, dtype=float).ravel()
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, model.dictionary))
        # With edge refinement OpenCV's own corner refinement is wasted work: the edges start from the contour.
        self.detector = make_detector(d, "none" if settings.refine == "edges" else settings.refine)
        params = self.detector.getDetectorParameters()
        lo, hi = settings.threshold_windows
        params.adaptiveThreshWinSizeMin, params.adaptiveThreshWinSizeMax = lo, hi
        params.adaptiveThreshWinSizeStep = max(hi - lo, 1)
        self.detector.setDetectorParameters(params)
        self.index = model.index()
        self.normals = model.normals()
        self.centres = model.corners.mean(axis=1)
        self.square = _square(model.marker_size)
        # each marker's pose in the pen frame (for single-marker poses)
        self.T_pen_marker = {m: _marker_frame(c, model.marker_size) for m, c in zip(model.ids, model.corners)}
        self.previous: np.ndarray | None = None

    def reset(self) -> None:
        self.previous = None

    def __call__(self, image: np.ndarray, prior: np.ndarray | None = None) -> Track:
        """Track in one image (BGR or gray).  ``prior`` (T_camera_pen, e.g. a filter's prediction) centres the
        search region; the previous pose is used when None."""
        t0 = time.perf_counter()
        prior = self.previous if prior is None else prior
        roi = self._roi(prior, image.shape[1], image.shape[0]) if self.settings.roi and prior is not None else None
        ids, corners = self._detect(image, roi)
        fallback = False
        if roi is not None and not ids:
            ids, corners = self._detect(image, None)
            fallback = True
        track = self._pose(ids, corners, prior, roi, fallback)
        self.previous = track.T if track.found else None
        return _with_ms(track, 1000 * (time.perf_counter() - t0))

    # ------------------------------------------------------------------ steps

    def _roi(self, T: np.ndarray, w: int, h: int) -> tuple[int, int, int, int] | None:
        pts = self.model.corners.reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
        if np.any(pts[:, 2] <= 0):
            return None
        px = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.dist)[0].reshape(-1, 2)
        lo, hi = px.min(axis=0), px.max(axis=0)
        m = self.settings.roi_margin * (hi - lo).max() + 16
        x0, y0 = np.floor(lo - m).astype(int)
        x1, y1 = np.ceil(hi + m).astype(int)
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x1 - x0 < 32 or y1 - y0 < 32:
            return None
        return int(x0), int(y0), int(x1), int(y1)

    def _detect(self, image: np.ndarray, roi: tuple[int, int, int, int] | None) -> tuple[list[int], list[np.ndarray]]:
        x0, y0, x1, y1 = roi if roi is not None else (0, 0, image.shape[1], image.shape[0])
        crop = image[y0:y1, x0:x1]
        gray = cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY) if crop.ndim == 3 else crop
        scale = 2 if roi is not None and max(gray.shape) > self.settings.detect_max_px else 1
        small = cv2.resize(gray, None, fx=1 / scale, fy=1 / scale, interpolation=cv2.INTER_AREA) if scale > 1 else gray
        found, found_ids, _ = self.detector.detectMarkers(small)
        if found_ids is None:
            return [], []
        if scale > 1:  # back to full-size pixel coordinates (pixel centres: x_full = 2 x_half + 0.5)
            found = [c * scale + (scale - 1) / 2 for c in found]
        K = self.K.copy()
        K[0, 2] -= x0
        K[1, 2] -= y0
        ids, corners = [], []
        for c, m in zip(found, found_ids.reshape(-1)):
            if int(m) not in self.index:
                continue
            c = c.reshape(4, 2).astype(np.float64)
            if self.settings.refine == "edges":
                c = refine_corners_on_edges(gray, c, K, self.dist)
            ids.append(int(m))
            corners.append(c + [x0, y0])
        return ids, corners

    def _pose(self, ids: list[int], corners: list[np.ndarray], prior: np.ndarray | None,
              roi: tuple | None, fallback: bool) -> Track:
        c = np.array(corners).reshape(-1, 4, 2)

        def lost(reason: str) -> Track:
            return Track(None, None, None, None, (), tuple(ids), c, float("nan"), 0.0, roi, fallback, reason)

        if not ids:
            return lost("no marker of the pen detected")
        use = list(range(len(ids)))
        if len(ids) == 1:
            T, reason = self._single(ids[0], c[0], prior)
            if T is None:
                return lost(reason)
            obj, img = self.model.corners[self.index[ids[0]]], c[0]
            return self._finish(T, [ids[0]], obj, img, c, ids, roi, fallback)
        obj = self.model.corners[[self.index[m] for m in ids]].reshape(-1, 3)
        try:
            T = solve_pnp(obj, c.reshape(-1, 2), self.K, self.dist, method="sqpnp").T
        except PnPError as e:
            return lost(str(e))
        oblique = np.array([self._oblique_deg(T, m) for m in ids])
        keep = [k for k in use if oblique[k] <= self.settings.max_oblique_deg]
        if 2 <= len(keep) < len(ids):
            use = keep
            obj = self.model.corners[[self.index[ids[k]] for k in use]].reshape(-1, 3)
            try:
                T = solve_pnp(obj, c[use].reshape(-1, 2), self.K, self.dist, method="sqpnp").T
            except PnPError as e:
                return lost(str(e))
        return self._finish(T, [ids[k] for k in use], obj, c[use].reshape(-1, 2), c, ids, roi, fallback)

    def _single(self, m: int, corners: np.ndarray, prior: np.ndarray | None) -> tuple[np.ndarray | None, str]:
        """T_camera_pen from one marker: both IPPE solutions; the ambiguous one decided by the previous pose."""
        try:
            sols = solve_pnp_both(self.square, corners, self.K, self.dist, method="ippe_square", refine=True)
        except PnPError as e:
            return None, str(e)
        Ts = [s.T @ invert(self.T_pen_marker[m]) for s in sols]
        ambiguous = len(sols) > 1 and sols[0].rms_px > self.settings.ambiguity_ratio * sols[1].rms_px
        if prior is None:
            if ambiguous:
                return None, f"one marker ({m}) seen, its two poses explain the image equally well; no previous pose"
            return Ts[0], ""
        angles = [_angle_deg(T, prior) for T in Ts]
        k = int(np.argmin(angles)) if ambiguous else 0
        if angles[k] > self.settings.max_flip_deg:
            return None, f"one marker ({m}) seen, its pose flips {angles[k]:.0f} deg from the previous one: rejected"
        return Ts[k], ""

    def _finish(self, T: np.ndarray, used: list[int], obj: np.ndarray, img: np.ndarray, c: np.ndarray,
                ids: list[int], roi: tuple | None, fallback: bool) -> Track:
        obj, img = np.asarray(obj).reshape(-1, 3), np.asarray(img).reshape(-1, 2)
        errors = reprojection_errors(obj, img, T, self.K, self.dist)
        rms = float(np.sqrt(np.mean(errors ** 2)))
        result = PnPResult(T, np.arange(len(obj)), errors, rms)
        cov = tip = tip_cov = None
        try:
            sigma = self.settings.sigma_px
            if sigma is None:
                dof = max(2 * len(obj) - 6, 1)
                sigma = max(float(np.sqrt(np.sum(errors ** 2) / dof)), self.settings.min_sigma_px)
            cov = pose_covariance(result, obj, img, self.K, self.dist, sigma_px=sigma)
        except PnPError:
            cov = None
        if self.model.tip is not None:
            tip = T[:3, :3] @ self.model.tip + T[:3, 3]
            if cov is not None:
                tip_cov = tip_covariance(T, self.model.tip, cov)
        return Track(T, cov, tip, tip_cov, tuple(used), tuple(ids), c, rms, 0.0, roi, fallback)

    def _oblique_deg(self, T: np.ndarray, m: int) -> float:
        k = self.index[m]
        n = T[:3, :3] @ self.normals[k]
        p = T[:3, :3] @ self.centres[k] + T[:3, 3]
        return float(np.degrees(np.arccos(np.clip(-n @ p / np.linalg.norm(p), -1, 1))))


def tip_covariance(T: np.ndarray, tip: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Covariance (3x3) of ``R tip + t`` from the pose covariance (rvec, tvec), first order.

    d(R(r) p)/dr = -R [p]x Jr(r), with Jr SO(3)'s right Jacobian of the rotation vector r."""
    rvec = cv2.Rodrigues(T[:3, :3])[0].ravel()
    J = np.hstack([-T[:3, :3] @ skew(tip) @ right_jacobian(rvec), np.eye(3)])
    return J @ cov @ J.T


def _angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    c = (np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


def _square(size: float) -> np.ndarray:
    h = size / 2
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def _marker_frame(corners: np.ndarray, size: float) -> np.ndarray:
    """T_pen_marker: the rigid fit of the marker's own square (centred, TL TR BR BL) to its model corners."""
    from surgapp.geometry import umeyama
    return umeyama(_square(size), corners)


def _with_ms(track: Track, ms: float) -> Track:
    from dataclasses import replace
    return replace(track, ms=ms)
