"""Target pose estimation pipeline (paper 001, III-B): features, ratio-test matching, PnP-RANSAC.

One frame in, one :class:`PoseEstimate` out, with everything the quality factors and the recording
need (matches, inliers, reprojection errors, keypoints) and per-stage timings.  A frame without a
usable pose gives ``ok=False`` and a reason, never an exception.

Known behaviour kept on purpose (the paper used OpenCV's EPnP): on exactly planar model points
OpenCV's EPnP refit on all RANSAC inliers returns, for roughly a quarter of clean views, a correct
rotation with a translation tens to hundreds of mm off (opencv/opencv#22351).  Such poses pass the
sanity checks but their inlier reprojection error (f3) saturates, which is what the SVM learns.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from surgapp.errors import ConfigError
from surgapp.geometry import T_from_rvec_tvec
from surgapp.vision.pnp import reprojection_errors

from .factors import factors_from_inliers
from .features import DETECTORS, canonical_detector, detect, make_detector, matcher_norm
from .target_model import TargetModel, _to_gray

__all__ = ["CONFIGURATIONS", "PNP_METHODS", "FrameMatches", "PoseConfig", "PoseEstimate", "PosePipeline", "make_detector"]

PNP_METHODS = {"EPnP": cv2.SOLVEPNP_EPNP, "SQPnP": cv2.SOLVEPNP_SQPNP}
#: The paper's four configurations (its "SQnP" is OpenCV's SQPnP).
CONFIGURATIONS: tuple[str, ...] = ("KAZE-EPnP", "KAZE-SQPnP", "SIFT-EPnP", "SIFT-SQPnP")


@dataclass(frozen=True)
class PoseConfig:
    """Pipeline settings; the paper gives only detector and PnP method, the rest are ours (see README)."""
    detector: str = "SIFT"
    pnp: str = "EPnP"
    ratio: float = 0.75               # Lowe's ratio test
    ransac_reproj_px: float = 6.0     # inlier threshold; also the f3 clipping value
    ransac_iterations: int = 1000
    confidence: float = 0.99
    max_features: int = 2000          # keypoints kept per frame
    min_separation_m: float = 0.003   # ratio test's second neighbour must lie this far from the first
    knn: int = 8                      # binary descriptors: neighbours searched for that second one
    min_matches: int = 6              # fewer: RANSAC is not attempted
    min_inliers: int = 6              # fewer: the pose is rejected as not over-determined
    min_distance_m: float = 0.05      # sanity range of the camera-target distance
    max_distance_m: float = 3.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "detector", canonical_detector(self.detector))
        pnp = {k.upper(): k for k in PNP_METHODS}.get(str(self.pnp).upper().replace("SQNP", "SQPNP"))
        if pnp is None:
            raise ConfigError(f"unknown PnP method {self.pnp!r}; choose one of {', '.join(PNP_METHODS)}")
        object.__setattr__(self, "pnp", pnp)
        if not 0 < self.ratio <= 1:
            raise ConfigError(f"ratio must be in (0, 1], got {self.ratio}")
        if not self.ransac_reproj_px > 0 or self.ransac_iterations < 1 or not 0 < self.confidence < 1:
            raise ConfigError("RANSAC needs a positive threshold, >= 1 iteration and 0 < confidence < 1")
        if self.knn < 2 or self.min_matches < 4 or self.min_inliers < 4:
            raise ConfigError("knn must be >= 2 and min_matches/min_inliers >= 4")
        if not 0 < self.min_distance_m < self.max_distance_m:
            raise ConfigError("need 0 < min_distance_m < max_distance_m")

    @property
    def name(self) -> str:
        return f"{self.detector}-{self.pnp}"

    @classmethod
    def from_name(cls, name: str, **overrides) -> "PoseConfig":
        """``"SIFT-EPnP"`` -> PoseConfig(detector="SIFT", pnp="EPnP", **overrides)."""
        detector, sep, pnp = name.partition("-")
        if not sep:
            raise ConfigError(f"configuration {name!r} should look like 'SIFT-EPnP' (detector-PnP), "
                              f"detectors {', '.join(DETECTORS)}, PnP {', '.join(PNP_METHODS)}")
        return cls(detector=detector, pnp=pnp, **overrides)


@dataclass(frozen=True, eq=False)
class FrameMatches:
    """One image's keypoints and ratio-test matches against the model (see PosePipeline.features)."""
    keypoints_px: np.ndarray         # (K, 2) every detected keypoint, px
    image_pts: np.ndarray            # (M, 2) matched keypoints, px
    model_pts: np.ndarray            # (M, 3) their p_M, metres
    timings: dict[str, float]        # seconds: detect, match


@dataclass(frozen=True, eq=False)
class PoseEstimate:
    ok: bool
    reason: str                      # why not ok ("" when ok)
    T_cam_target: np.ndarray         # 4x4, metres; all NaN when not ok
    n_keypoints: int
    n_matches: int
    inliers: np.ndarray              # indices into image_pts / model_pts
    image_pts: np.ndarray            # (M, 2) matched frame keypoints, px
    model_pts: np.ndarray            # (M, 3) their p_M, metres
    reproj_errors_px: np.ndarray     # (n_inliers,) reprojection error of each inlier
    keypoints_px: np.ndarray         # (K, 2) every detected keypoint, for drawing
    factors: np.ndarray              # [f1, f2, f3] (NaN when not ok), see factors.py
    timings: dict[str, float] = field(default_factory=dict)  # seconds: detect, match, ransac, factors

    @property
    def n_inliers(self) -> int:
        return len(self.inliers)

    @property
    def inlier_image_pts(self) -> np.ndarray:
        return self.image_pts[self.inliers]

    @property
    def inlier_model_pts(self) -> np.ndarray:
        return self.model_pts[self.inliers]


class PosePipeline:
    """Estimate T_cam_target from one image with a fixed model and configuration."""

    def __init__(self, model: TargetModel, cfg: PoseConfig) -> None:
        if model.detector != cfg.detector:
            raise ConfigError(f"the target model was built with {model.detector} but the configuration "
                              f"{cfg.name} uses {cfg.detector}; build a {cfg.detector} model")
        if model.n_features < cfg.knn:
            raise ConfigError(f"the target model has {model.n_features} features, fewer than knn={cfg.knn}")
        self.model = model
        self.cfg = cfg
        self._detector = make_detector(cfg.detector, max_features=cfg.max_features)
        self._binary = matcher_norm(cfg.detector) == cv2.NORM_HAMMING
        self._matcher = cv2.BFMatcher(matcher_norm(cfg.detector))
        self._near = _near_pairs(np.asarray(model.points_m), cfg.min_separation_m)
        if self._binary:
            self._model_desc = np.ascontiguousarray(model.descriptors)
        else:
            self._model_desc = np.ascontiguousarray(model.descriptors, dtype=np.float32)
            self._model_sq = np.einsum("ij,ij->i", self._model_desc, self._model_desc)

    @property
    def feature_key(self) -> tuple:
        """Pipelines with equal keys find the same matches on an image (they differ only after matching)."""
        cfg = self.cfg
        return (id(self.model), cfg.detector, cfg.max_features, cfg.ratio, cfg.min_separation_m, cfg.knn)

    def estimate(self, image_bgr: np.ndarray, K: np.ndarray, dist: np.ndarray | None = None) -> PoseEstimate:
        return self.estimate_from(self.features(image_bgr), K, dist)

    def features(self, image_bgr: np.ndarray) -> FrameMatches:
        """Detection, description and ratio-test matching of one image: the part configurations with
        the same detector (and ``feature_key``) share, so an experiment computes it once per image."""
        t0 = time.perf_counter()
        keypoints, descriptors = detect(self._detector, _to_gray(image_bgr), self.cfg.max_features)
        kp_px = (cv2.KeyPoint_convert(keypoints).astype(float).reshape(-1, 2) if len(keypoints)
                 else np.empty((0, 2)))
        t1 = time.perf_counter()
        query_idx, model_idx = self._match(descriptors)
        t2 = time.perf_counter()
        return FrameMatches(kp_px, kp_px[query_idx], np.asarray(self.model.points_m)[model_idx],
                            {"detect": t1 - t0, "match": t2 - t1})

    def estimate_from(self, matches: FrameMatches, K: np.ndarray, dist: np.ndarray | None = None) -> PoseEstimate:
        """PnP-RANSAC, sanity checks and factors on matches from :meth:`features` (of any pipeline
        with the same ``feature_key``)."""
        cfg = self.cfg
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
        timings = dict(matches.timings)
        image_pts, model_pts = matches.image_pts, matches.model_pts
        base = dict(n_keypoints=len(matches.keypoints_px), n_matches=len(image_pts), image_pts=image_pts,
                    model_pts=model_pts, keypoints_px=matches.keypoints_px)
        if len(image_pts) < cfg.min_matches:
            timings["ransac"] = timings["factors"] = 0.0
            return _failed(f"only {len(image_pts)} matches, need >= {cfg.min_matches}", timings, **base)
        t2 = time.perf_counter()
        T, inliers, reason = self._ransac(image_pts, model_pts, K, dist)
        t3 = time.perf_counter()
        timings["ransac"] = t3 - t2
        if reason:
            timings["factors"] = 0.0
            return _failed(reason, timings, **base)

        errors = reprojection_errors(model_pts[inliers], image_pts[inliers], T, K, dist)
        factors = factors_from_inliers(model_pts[inliers], errors, cfg.ransac_reproj_px)
        timings["factors"] = time.perf_counter() - t3
        return PoseEstimate(ok=True, reason="", T_cam_target=T, inliers=inliers, reproj_errors_px=errors,
                            factors=factors, timings=timings, **base)

    def _match(self, descriptors: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Ratio test whose second neighbour is the nearest descriptor of a *different* target point.

        A multi-scale model holds near-identical descriptors of one physical point; comparing with
        them would reject the best matches, so model descriptors closer than ``min_separation_m`` to
        the first neighbour's p_M are skipped.  Float descriptors (SIFT, KAZE): an exact search over
        the whole model, distances by one matrix product (BLAS; ~15x faster than OpenCV's BFMatcher
        here).  Binary descriptors: BFMatcher Hamming ``knn`` neighbours; when all of them are that
        close the test is run against the last one, which bounds the true second distance from below.
        """
        empty = np.empty(0, dtype=int)
        if descriptors is None or len(descriptors) == 0:
            return empty, empty
        if self._binary:
            idx, d1, d2 = self._knn_second(descriptors)
        else:
            idx, d1, d2 = self._exact_second(descriptors)
        keep = d1 < self.cfg.ratio * d2
        return np.flatnonzero(keep), idx[keep]

    def _exact_second(self, descriptors: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q = np.asarray(descriptors, dtype=np.float32)
        m = self._model_desc
        d2 = (np.einsum("ij,ij->i", q, q)[:, None] + self._model_sq[None, :]) - 2.0 * (q @ m.T)
        first = np.argmin(d2, axis=1)
        d2[self._near[first]] = np.inf
        second = np.argmin(d2, axis=1)
        lone = ~np.isfinite(d2[np.arange(len(q)), second])   # every model point lies near the first
        # exact distances of the two chosen candidates (the product form loses digits to cancellation)
        q64 = q.astype(np.float64)
        dist1 = np.linalg.norm(q64 - m[first], axis=1)
        dist2 = np.where(lone, np.inf, np.linalg.norm(q64 - m[second], axis=1))
        return first, dist1, dist2

    def _knn_second(self, descriptors: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k = self.cfg.knn
        knn = self._matcher.knnMatch(descriptors, self._model_desc, k=k)
        idx = np.zeros((len(knn), k), dtype=np.int64)
        dist = np.full((len(knn), k), np.inf)
        for i, row in enumerate(knn):
            idx[i, :len(row)] = [m.trainIdx for m in row]
            dist[i, :len(row)] = [m.distance for m in row]
        far = ~self._near[idx[:, :1], idx]
        far[:, -1] = True  # fall back to the last candidate
        second = np.argmax(far[:, 1:], axis=1) + 1
        return idx[:, 0], dist[:, 0], dist[np.arange(len(dist)), second]

    def _ransac(self, image_pts, model_pts, K, dist) -> tuple[np.ndarray, np.ndarray, str]:
        # cv2.solvePnPRansac with the paper's solver in the minimal samples and the refit, and no LM polish:
        # surgapp.vision.pnp.solve_pnp samples with AP3P and refines, a different estimator than the paper's
        cfg = self.cfg
        try:
            ok, rvec, tvec, inliers = cv2.solvePnPRansac(
                model_pts.astype(np.float64), image_pts.astype(np.float64), K, dist,
                iterationsCount=cfg.ransac_iterations, reprojectionError=cfg.ransac_reproj_px,
                confidence=cfg.confidence, flags=PNP_METHODS[cfg.pnp])
        except cv2.error as exc:
            return np.full((4, 4), np.nan), np.empty(0, int), f"PnP-RANSAC failed: {exc.err}"
        inliers = np.empty(0, int) if inliers is None else inliers.ravel().astype(int)
        if not ok:
            return np.full((4, 4), np.nan), inliers, "PnP-RANSAC found no pose"
        T = T_from_rvec_tvec(rvec, tvec)
        reason = self._sanity(T, len(inliers))
        return (np.full((4, 4), np.nan) if reason else T), inliers, reason

    def _sanity(self, T: np.ndarray, n_inliers: int) -> str:
        """'' for a plausible pose, else why not (EPnP can 'succeed' with |t| ~ 1e57 m)."""
        cfg = self.cfg
        if not np.all(np.isfinite(T)):
            return "PnP returned a non-finite pose"
        if n_inliers < cfg.min_inliers:
            return f"only {n_inliers} RANSAC inliers, need >= {cfg.min_inliers}"
        distance = float(np.linalg.norm(T[:3, 3]))
        if not cfg.min_distance_m <= distance <= cfg.max_distance_m:
            return (f"implausible target distance {distance:.3g} m (allowed {cfg.min_distance_m}-"
                    f"{cfg.max_distance_m} m)")
        corners_cam = self.model.outline_m() @ T[:3, :3].T + T[:3, 3]
        if np.any(corners_cam[:, 2] <= 0):
            return "target (partly) behind the camera"
        camera_in_target = -T[:3, :3].T @ T[:3, 3]
        if camera_in_target[2] >= 0:
            return "target seen from behind (flipped planar solution)"
        return ""


def _near_pairs(points_m: np.ndarray, radius_m: float) -> np.ndarray:
    """(N, N) bool: model points closer than ``radius_m`` to each other, each to itself included
    (the ratio test's excluded second neighbours)."""
    from scipy.spatial import cKDTree
    n = len(points_m)
    near = np.eye(n, dtype=bool)
    if radius_m > 0 and n:
        pairs = cKDTree(points_m[:, :2]).query_pairs(radius_m, output_type="ndarray")
        d = np.linalg.norm(points_m[pairs[:, 0], :2] - points_m[pairs[:, 1], :2], axis=1)
        pairs = pairs[d < radius_m]
        near[pairs[:, 0], pairs[:, 1]] = near[pairs[:, 1], pairs[:, 0]] = True
    return near


def _failed(reason: str, timings: dict[str, float], **base) -> PoseEstimate:
    return PoseEstimate(ok=False, reason=reason, T_cam_target=np.full((4, 4), np.nan),
                        inliers=np.empty(0, int), reproj_errors_px=np.empty(0),
                        factors=np.full(3, np.nan), timings=timings, **base)
