"""Pen tracking (paper 002, III-C): markers -> correspondences on the model -> one pose with its uncertainty.

While the pen is followed (from the third frame of a track): no detection.  The pose one frame on is predicted
from the last two (constant velocity), and fitted straight on the edges of the model's markers facing the
camera where that pose projects them (the core's ``surgapp.vision.edge_pose``: each edge sampled across at 16
stations in one image sampling, every point moved out by its marker's edge shift, one 6-dof Gauss-Newton over
all the points' distances to their projected edges); the markers' bits and edge shifts are read again every
``remeasure_every`` frames and for a marker coming into view.  When that fails (too few markers, residuals
beyond the points' own noise, a marker's bits wrong, the pen near the image's border), and on a track's first
two frames: ArUco detection in a region of interest around the previous projection of the model, shrunk while
its markers stay >= 30 px wide (full-frame fallback when the pen is not found there); markers seen nearly
edge-on dropped (judged from the previous pose); the kept markers' corners re-fitted on their edges in one pass
(``fit_markers``: OpenCV's corners are biased ~0.2 px on rendered markers) and corrected for the edge shift
measured on their own black borders (a non-linear intensity response shrinks every black square by ~0.1 px,
0.8 mm of depth at 0.5 m); every corner matched to the model; SQPnP start and Levenberg-Marquardt
refinement; with a single marker both IPPE solutions checked against the previous pose (a flip is rejected).

Beyond the paper, each pose carries its covariance (followed frames: the edge fit's error model, its
per-edge error pooled over the frames; detected frames: the refined corners' covariance through the
reprojection Jacobian, ``modelled_pose_covariance``), propagated to the tip: the pen says when it is not to
be trusted.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from surgapp.errors import ConfigError
from surgapp.geometry import invert
from surgapp.vision.detection import (MarkerFit, corner_line_jacobian, fit_markers, make_detector, marker_bits,
                                     measure_marker_borders)
from surgapp.vision.edge_pose import fit_pose_on_edges, sample_edges
from surgapp.vision.pnp import PnPError, modelled_pose_covariance, point_covariance, solve_pnp_both

from surgapp_dodecapen.pen_model import PenModel


@dataclass(frozen=True)
class TrackerSettings:
    roi: bool = True
    roi_margin: float = 0.35  # of the projected model's size, on each side
    refine: str = "edges"  # edges | subpix | contour | none
    # markers seen more edge-on than this are dropped when others remain: their corners are the noisiest
    # (65 against 70 deg: 0.152 / 0.171 against 0.152 / 0.201 mm / deg on bench seed 0, 0.159 / 0.165 against
    # 0.190 / 0.201 on seed 1)
    max_oblique_deg: float = 65.0
    ambiguity_ratio: float = 0.6  # single marker: IPPE solutions closer than this ratio of errors are ambiguous
    max_flip_deg: float = 30.0  # single marker: a pose this far from the previous one is a flip
    sigma_px: float | None = None  # corner noise for the covariance (None: from the residuals)
    min_sigma_px: float = 0.05  # floor of the residual-based sigma (few points underestimate it)
    # detection on a shrunk search region (the edges are fitted at full size)
    detect_marker_px: int = 30  # the search region is shrunk for detection while markers stay this wide
    edge_samples: int = 16  # points fitted on each marker edge (at most; one every 2 px)
    # adaptive-threshold windows (px) of the full-frame detector: OpenCV's default 3..23 in steps of 10
    # thresholds the image three times; two windows find the pen's markers at 0.15-0.5 m as well
    threshold_windows: tuple[int, int] = (5, 15)
    # the search region's one window: markers there are 30-60 px wide (shrunk when larger), cells 5-10 px
    roi_threshold_window: int = 7
    # the search region's smallest marker outline, of its longer side: the region is ~4.5 marker widths (the pen
    # and its margins), so a marker seen 70 deg oblique has ~0.6; smaller outlines are speckle, not markers
    roi_min_perimeter_rate: float = 0.15
    debias: bool = True  # correct the edge shift measured on each marker's border (``debias_marker_corners``)
    # while tracking: no ArUco detection; the pose predicted from the last two (constant velocity) is fitted straight
    # on the edges of the model's markers facing the camera (``surgapp.vision.edge_pose``), their bits checked now
    # and then; detection (region, then full frame) when fewer than ``predict_min_markers`` pass or the edge
    # points' residual RMS exceeds max(predict_max_rms_px, predict_noise_ratio x their own noise): a wrong fit
    # leaves the points far from the projected edges while each edge's points still lie on their own line, and
    # the gate follows the imaging's noise (a real camera's edges are noisier than a simulator's)
    predict: bool = True
    predict_min_markers: int = 2
    predict_max_rms_px: float = 0.3
    predict_noise_ratio: float = 3.0
    predict_max_bit_errors: int = 1  # of a marker's (n + 2)^2 cells (border and bits) read on the wrong side
    # while tracking, each marker's edge shift (a property of the imaging, not of the pose) and its bits are
    # measured when it comes into view and then every ``remeasure_every`` frames; between, its last shift is used
    remeasure_every: int = 4
    # the per-edge error of the edge fit's covariance (an error shared by an edge's points: the imaging's and the
    # model's, not the pose's) is pooled over the followed frames, each frame's weight decaying by this factor
    line_error_decay: float = 0.9
    refit_move_px: float = 0.75  # a prediction the edge fit moved further (px, at a station) is sampled again there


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
    predicted: bool = False  # no detection: the pose was fitted on the edges where the predicted pose puts them
    # the tip's covariance from the pose alone (``tip_covariance`` adds the tip calibration's own when the model
    # carries it; equal otherwise)
    tip_covariance_pose: np.ndarray | None = None

    @property
    def found(self) -> bool:
        return self.T is not None

    @property
    def tip_sigma_m(self) -> float:
        """RMS 1-sigma of the tip position (sqrt(trace / 3)), m; inf when unknown."""
        return float(np.sqrt(np.trace(self.tip_covariance) / 3)) if self.tip_covariance is not None else np.inf


class PenTracker:
    """Tracks one pen model in a stream of images from one calibrated camera."""

    def __init__(self, model: PenModel, K: np.ndarray, dist: np.ndarray, settings: TrackerSettings = TrackerSettings(),
                 intrinsics_std: np.ndarray | None = None):
        """``intrinsics_std``: the calibration's standard deviations of fx, fy, cx, cy (px), carried into each
        pose's tip covariance (``Track.tip_covariance``; ``Track.covariance`` and ``tip_covariance_pose`` are the
        pose's alone: an error every frame of the camera shares)."""
        self.model, self.settings = model, settings
        self._k_var = None if intrinsics_std is None else np.asarray(intrinsics_std, dtype=np.float64).ravel() ** 2
        self.K, self.dist = np.asarray(K, dtype=float), np.asarray(dist, dtype=float).ravel()
        self._dist_or_none = self.dist if np.any(self.dist != 0) else None  # the edge fit skips undistortion
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, model.dictionary))
        # With edge refinement OpenCV's own corner refinement is wasted work: the edges start from the contour.
        refine = "none" if settings.refine == "edges" else settings.refine
        self.full_detector = _detector(d, refine, *settings.threshold_windows)
        self.roi_detector = _detector(d, refine, settings.roi_threshold_window, settings.roi_threshold_window,
                                      settings.roi_min_perimeter_rate)
        self._bits = np.array([marker_bits(d, m) for m in model.ids])  # by model row
        self._ids = np.array(model.ids, dtype=int)
        self._cos_oblique = float(np.cos(np.radians(settings.max_oblique_deg)))
        self._radius = float(np.linalg.norm(model.corners.reshape(-1, 3), axis=1).max())  # of the markers, pen frame
        self.index = model.index()
        self.normals = model.normals()
        self.centres = model.corners.mean(axis=1)
        self.square = _square(model.marker_size)
        # each marker's pose in the pen frame (for single-marker poses)
        self.T_pen_marker = {m: _marker_frame(c, model.marker_size) for m, c in zip(model.ids, model.corners)}
        self.previous: np.ndarray | None = None
        self.before: np.ndarray | None = None  # the pose one frame before ``previous`` (for the prediction)
        # per model row: the last measured edge shift (px), its variance, and the frames since (None: unmeasured)
        self._shift = np.zeros(len(model.ids))
        self._shift_var = np.zeros(len(model.ids))
        self._shift_age = np.full(len(model.ids), 1 << 30)
        # the per-edge error's moment sums over the followed frames (decayed by ``line_error_decay`` a frame)
        self._line = (0.0, 0.0)
        # the tip's own uncertainty in the pen frame (pivot calibration's least squares), when the model has it
        self.tip_cov_pen = _tip_covariance_of(model)

    def reset(self) -> None:
        self.previous = self.before = None
        self._shift_age[:] = 1 << 30

    def __call__(self, image: np.ndarray, prior: np.ndarray | None = None) -> Track:
        """Track in one image (BGR or gray).  ``prior`` (T_camera_pen, e.g. a filter's prediction) centres the
        search region; the previous pose is used when None."""
        t0 = time.perf_counter()
        if self.settings.predict and (prior is not None or self.before is not None):
            track = self._predicted(image, self._prediction() if prior is None else prior, prior is not None)
            if track is not None:
                self.before, self.previous = self.previous, track.T
                return _with_ms(track, 1000 * (time.perf_counter() - t0))
        prior = self.previous if prior is None else prior
        roi = self._roi(prior, image.shape[1], image.shape[0]) if self.settings.roi and prior is not None else None
        scale = self._decimation(prior) if roi is not None else 1
        ids, corners, gray, origin = self._detect(image, roi, scale)
        fallback = False
        if roi is not None and not ids:
            ids, corners, gray, origin = self._detect(image, None, 1)
            fallback = True
        refine = self._edge_refiner(gray, origin, 3.0 * scale) if self.settings.refine == "edges" and ids else None
        track = self._pose(ids, corners, prior, roi, fallback, refine)
        self.before, self.previous = (self.previous, track.T) if track.found else (None, None)
        return _with_ms(track, 1000 * (time.perf_counter() - t0))

    # ------------------------------------------------------------------ steps

    def _prediction(self) -> np.ndarray:
        """T_camera_pen one frame on at the last two poses' velocity (the previous pose when there is one)."""
        if self.before is None:
            return self.previous
        T = np.empty((4, 4))
        T[3] = _LAST_ROW
        R1 = self.previous[:3, :3]
        T[:3, :3] = R1 @ self.before[:3, :3].T @ R1
        T[:3, 3] = 2 * self.previous[:3, 3] - self.before[:3, 3]
        return T

    def _predicted(self, image: np.ndarray, T: np.ndarray, given: bool = False) -> Track | None:
        """The pose without detection: the markers facing the camera at pose ``T`` (within ``max_oblique_deg``),
        their edges sampled where ``T`` projects them and the pose fitted straight on the edge points from ``T``
        (``surgapp.vision.edge_pose``: one 6-dof Gauss-Newton over all their edges' points, each moved out by its
        marker's edge shift), sampled again around the fit when the prediction was off by more than
        ``refit_move_px``.  Markers' bits and edge shifts are read when due (``remeasure_every``, a marker coming
        into view) and always for a ``given`` pose (the caller's: it may be anywhere), at the fitted corners; a
        marker whose bits read wrong is left out and the pose fitted again on the same samples.  None (detect
        instead) when fewer than ``predict_min_markers`` remain or the points' residual RMS exceeds
        max(``predict_max_rms_px``, ``predict_noise_ratio`` x their own noise)."""
        s = self.settings
        R, t = T[:3, :3], T[:3, 3]
        if t[2] <= self._radius:
            return None  # the pen at the camera: markers may be behind it
        v = -(t @ R) - self.centres  # from each marker's centre to the camera, in the pen frame
        rows = np.flatnonzero(np.einsum("ij,ij->i", self.normals, v)
                              >= self._cos_oblique * np.sqrt(np.einsum("ij,ij->i", v, v)))
        if len(rows) < s.predict_min_markers:
            return None
        rvec = cv2.Rodrigues(R)[0]
        tvec = t.reshape(3, 1).copy()
        h, w = image.shape[:2]
        remeasure = given or not s.debias or bool((self._shift_age[rows] >= s.remeasure_every).any())
        shift = self._shift[rows] if s.debias else None
        try:
            samples = sample_edges(image, self.model.corners[rows], rvec, tvec, self.K, self._dist_or_none,
                                   samples=s.edge_samples)
            (lx, ly), (hx, hy) = samples.start.min(axis=0).tolist(), samples.start.max(axis=0).tolist()
            if lx < 8 or ly < 8 or hx > w - 9 or hy > h - 9:
                return None  # near the image's border: detection copes with markers cut off
            fit = fit_pose_on_edges(samples, shift=shift)
            if fit.moved_px > s.refit_move_px:
                # the prediction was off (a hand's tremor, a dropped frame): the edges sat off the middle of their
                # sampling windows, whose ends then misread the grey levels; sampled again around the fit
                samples = sample_edges(image, self.model.corners[rows], fit.rvec, fit.tvec, self.K,
                                       self._dist_or_none, samples=s.edge_samples)
                fit = fit_pose_on_edges(samples, shift=shift)
            if remeasure:
                corners = fit.corners if self._dist_or_none is None else self._project(rows, fit)
                bit_errors, delta, measured, var = measure_marker_borders(image, corners, self._bits[rows])
                good = fit.used & (bit_errors <= s.predict_max_bit_errors)
                self._keep_measured(rows, delta, measured, var, good)
                if s.debias or not good.all():
                    fit = fit_pose_on_edges(samples, shift=self._shift[rows] if s.debias else None, keep=good)
        except PnPError:
            return None
        self._shift_age += 1  # every marker: one back in view after remeasure_every frames is read again
        if int(fit.used.sum()) < s.predict_min_markers or not fit.settled:
            return None
        if fit.rms_px > max(s.predict_max_rms_px, s.predict_noise_ratio * fit.noise_px):
            return None
        used = rows[fit.used]
        T = np.empty((4, 4))
        T[3] = _LAST_ROW
        R, dR = cv2.Rodrigues(fit.rvec)
        T[:3, :3], T[:3, 3] = R, fit.tvec.ravel()
        model_error = fit.covariance(self._shift_var[rows] if s.debias else None, self._line)
        d = s.line_error_decay
        self._line = (d * self._line[0] + model_error.excess, d * self._line[1] + model_error.coefficient)
        cov = model_error.covariance
        corners = self._project(rows[fit.used], fit)  # at the returned pose (fit.corners: before its last step)
        ids = tuple(self._ids[used].tolist())
        cov_k = None if self._k_var is None or cov is None else fit.intrinsics_covariance(self._k_var)
        tip, tip_cov, tip_cov_pose = self._tip(T, fit.rvec, cov, dR, cov_k)
        return Track(T, cov, tip, tip_cov, ids, ids, corners, fit.rms_px, 0.0, None, False, "", True, tip_cov_pose)

    def _tip(self, T: np.ndarray, rvec: np.ndarray, cov: np.ndarray | None, dR: np.ndarray | None,
             cov_k: np.ndarray | None = None) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        """The tip in the camera frame, its covariance (the pose's, plus the intrinsics' ``cov_k`` and the tip
        calibration's when known) and the pose's share."""
        if self.model.tip is None:
            return None, None, None
        tip = T[:3, :3] @ self.model.tip + T[:3, 3]
        if cov is None:
            return tip, None, None
        pose = point_covariance(rvec, self.model.tip, cov, dR)
        full = pose if cov_k is None else pose + point_covariance(rvec, self.model.tip, cov_k, dR)
        if self.tip_cov_pen is not None:
            full = full + T[:3, :3] @ self.tip_cov_pen @ T[:3, :3].T
        return tip, full, pose

    def _project(self, rows: np.ndarray, fit) -> np.ndarray:
        """The corners (M, 4, 2) of model rows ``rows`` in the image (through the lens) at the fit's pose."""
        return cv2.projectPoints(self.model.corners[rows].reshape(-1, 3), fit.rvec, fit.tvec, self.K,
                                 self.dist)[0].reshape(-1, 4, 2)

    def _keep_measured(self, rows: np.ndarray, delta: np.ndarray, measured: np.ndarray, var: np.ndarray,
                       trusted: np.ndarray) -> None:
        """Remember the edge shifts of the ``trusted`` markers of model rows ``rows``: each one's own where it was
        ``measured`` (NaN: too few border sites), else the others' mean ``delta`` with its variance widened by
        the spread of the measured shifts between markers (when two or more were measured; with none measured
        the shifts stay as they were).  Every trusted marker is aged anew, so one that cannot be measured is
        not read again every frame."""
        own = trusted & np.isfinite(measured)
        self._shift[rows[own]], self._shift_var[rows[own]] = measured[own], var[own]
        other = trusted & ~own
        if own.any() and other.any():
            between = float(np.var(measured[own], ddof=1)) if own.sum() >= 2 else 0.0
            self._shift[rows[other]], self._shift_var[rows[other]] = delta[other], var[other] + between
        self._shift_age[rows[trusted]] = 0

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

    def _decimation(self, T: np.ndarray) -> int:
        """The integer factor the search region is shrunk by for detection: markers stay at least
        ``detect_marker_px`` wide (the corners are then fitted on the edges at full size)."""
        side_px = self.K[0, 0] * self.model.marker_size / max(float(T[2, 3]), 1e-3)
        return int(np.clip(side_px // self.settings.detect_marker_px, 1, 2))

    def _detect(self, image: np.ndarray, roi: tuple[int, int, int, int] | None,
                scale: int) -> tuple[list[int], np.ndarray, np.ndarray, np.ndarray]:
        """The model's markers found in the region (full frame when None) on its grey image shrunk ``scale``
        times: ids, their OpenCV corners in full-size pixels (not yet refined), the full-size grey region
        and its origin (x0, y0) in the image."""
        x0, y0, x1, y1 = roi if roi is not None else (0, 0, image.shape[1], image.shape[0])
        if scale > 1:  # a whole number of blocks: the shrunk pixels are exact block means
            x1, y1 = x0 + (x1 - x0) // scale * scale, y0 + (y1 - y0) // scale * scale
        gray = image[y0:y1, x0:x1]  # grey or BGR: the fit converts only its samples
        # exactly 2x: bilinear samples at the 2x2 blocks' centres are their means, at a tenth of INTER_AREA's cost
        small = gray if scale == 1 else cv2.resize(gray, (gray.shape[1] // scale, gray.shape[0] // scale),
                                                   interpolation=cv2.INTER_LINEAR if scale == 2 else cv2.INTER_AREA)
        found, found_ids, _ = (self.full_detector if roi is None else self.roi_detector).detectMarkers(small)
        origin = np.array([x0, y0], dtype=np.float64)
        if found_ids is None:
            return [], np.zeros((0, 4, 2)), gray, origin
        keep = [k for k, m in enumerate(found_ids.ravel().tolist()) if m in self.index]
        ids = [int(found_ids.flat[k]) for k in keep]
        # pixel centres: x_full = scale x_small + (scale - 1) / 2
        corners = np.array([found[k] for k in keep], dtype=np.float64).reshape(-1, 4, 2) * scale \
            + (origin + (scale - 1) / 2)
        return ids, corners, gray, origin

    def _edge_refiner(self, gray: np.ndarray, origin: np.ndarray, max_move_px: float):
        """A function refining (M, 4, 2) image corners of markers ``ids`` on their edges in the grey region at
        ``origin`` (a fit moving a corner more than ``max_move_px`` is refused: OpenCV's corners are kept) and
        correcting the edge shift measured on their borders, in one pass (``fit_markers``; the shifts are kept
        for the frames that follow)."""
        K = self.K.copy()
        K[:2, 2] -= origin

        def refine(corners: np.ndarray, ids: list[int]) -> tuple[np.ndarray, np.ndarray]:
            rows = np.array([self.index[m] for m in ids])
            fit = fit_markers(gray, corners - origin, self._bits[rows], K, self._dist_or_none,
                              max_samples=self.settings.edge_samples, max_move_px=max_move_px,
                              debias=self.settings.debias)
            self._keep_shifts(rows, fit, fit.fitted)
            return fit.corners + origin, fit.covariance
        return refine

    def _keep_shifts(self, rows: np.ndarray, fit: MarkerFit, trusted: np.ndarray) -> None:
        """Remember the edge shifts ``fit`` measured on the ``trusted`` markers of model rows ``rows`` (those it
        could not measure took the others' mean, as ``fit_markers`` applied it)."""
        own = np.isfinite(fit.delta)
        applied = np.where(own, fit.delta, float(fit.delta[own].mean()) if own.any() else 0.0)
        self._keep_measured(rows, applied, fit.delta, fit.delta_var, trusted)

    def _pose(self, ids: list[int], corners: list[np.ndarray], prior: np.ndarray | None,
              roi: tuple | None, fallback: bool, refine=None) -> Track:
        """The pose from detected markers: the previous pose (or a first SQPnP on OpenCV's corners) decides
        which markers to keep (not too oblique), only those are refined (``refine(corners (M, 4, 2), ids)``;
        None: as given), then SQPnP and Levenberg-Marquardt on the refined corners."""
        c = np.array(corners, dtype=np.float64).reshape(-1, 4, 2)

        def lost(reason: str) -> Track:
            return Track(None, None, None, None, (), tuple(ids), c, float("nan"), 0.0, roi, fallback, reason)

        if not ids:
            return lost("no marker of the pen detected")
        if len(ids) == 1:
            corner_cov = None
            if refine is not None:
                c, corner_cov = refine(c, ids)
            T, reason = self._single(ids[0], c[0], prior)
            if T is None:
                return lost(reason)
            return self._finish(T, cv2.Rodrigues(T[:3, :3])[0], [ids[0]], self.model.corners[self.index[ids[0]]],
                                c[0], c, ids, roi, fallback, corner_cov)
        rows = [self.index[m] for m in ids]
        use = list(range(len(ids)))
        if prior is not None:  # which markers are too oblique: from the previous pose, else from OpenCV's corners
            R, t = prior[:3, :3], prior[:3, 3]
        else:
            try:
                rvec, tvec = _sqpnp(self.model.corners[rows].reshape(-1, 3), c.reshape(-1, 2), self.K, self.dist)
            except PnPError as e:
                return lost(str(e))
            R, t = cv2.Rodrigues(rvec)[0], tvec.ravel()
        n = self.normals[rows] @ R.T
        p = self.centres[rows] @ R.T + t
        oblique = np.degrees(np.arccos(np.clip(-np.sum(n * p, axis=1) / np.linalg.norm(p, axis=1), -1, 1)))
        keep = [k for k in use if oblique[k] <= self.settings.max_oblique_deg]
        if 2 <= len(keep) < len(ids):
            use = keep
        corner_cov = None
        if refine is not None:
            c[use], corner_cov = refine(c[use], [ids[k] for k in use])
        obj = self.model.corners[[rows[k] for k in use]].reshape(-1, 3)
        img = c[use].reshape(-1, 2)
        try:
            rvec, tvec = _sqpnp(obj, img, self.K, self.dist)
            rvec, tvec = cv2.solvePnPRefineLM(obj, img, self.K, self.dist, rvec, tvec, _LM_STOP)
        except (PnPError, cv2.error) as e:
            return lost(f"PnP failed: {e}")
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
        if np.any(obj @ T[2, :3] + T[2, 3] <= 0):
            return lost("PnP: the solution puts the pen behind the camera")
        return self._finish(T, rvec, [ids[k] for k in use], obj, img, c, ids, roi, fallback, corner_cov)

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

    def _finish(self, T: np.ndarray, rvec: np.ndarray, used: list[int], obj: np.ndarray, img: np.ndarray,
                c: np.ndarray, ids: list[int], roi: tuple | None, fallback: bool,
                corner_cov: np.ndarray | None = None) -> Track:
        """The detected markers' track with its covariance from cv2.projectPoints' Jacobian J at the pose
        (A = (J^T J)^-1): with the refined corners' covariance ``corner_cov`` (per marker 8 x 8)
        ``modelled_pose_covariance``; otherwise ``sigma^2 A`` with ``sigma_px`` or sigma from the residuals
        (``pose_covariance``'s model: independent corners)."""
        obj, img = np.asarray(obj, dtype=np.float64).reshape(-1, 3), np.asarray(img, dtype=np.float64).reshape(-1, 2)
        proj, J_all = cv2.projectPoints(obj, rvec, T[:3, 3].copy(), self.K, self.dist)
        r, J = proj.reshape(-1) - img.reshape(-1), J_all[:, :6]
        r2 = float(r @ r)
        rms = float(np.sqrt(r2 / len(obj)))
        cov = cov_k = None
        if len(obj) >= 4:
            ok, A = cv2.invert(J.T @ J, flags=cv2.DECOMP_CHOLESKY)
            if not ok:
                cov = None
            elif self.settings.sigma_px is None and corner_cov is not None:
                cov = modelled_pose_covariance(J, r, corner_cov, corner_line_jacobian(img.reshape(-1, 4, 2)), A)
            else:
                sigma = self.settings.sigma_px
                if sigma is None:
                    sigma = max(float(np.sqrt(r2 / max(2 * len(obj) - 6, 1))), self.settings.min_sigma_px)
                cov = sigma ** 2 * A
            if cov is not None and not (np.isfinite(cov.sum()) and cov.diagonal().min() > 0):
                cov = None  # the points do not constrain all six parameters
            if cov is not None and self._k_var is not None:  # the pose's sensitivity to the intrinsics
                B = A @ (J.T @ J_all[:, 6:10])
                cov_k = (B * self._k_var) @ B.T
        tip, tip_cov, tip_cov_pose = self._tip(T, rvec, cov, None, cov_k)
        return Track(T, cov, tip, tip_cov, tuple(used), tuple(ids), c, rms, 0.0, roi, fallback, "", False,
                     tip_cov_pose)


def _tip_covariance_of(model: PenModel) -> np.ndarray | None:
    """The model's ``meta.tip_covariance_m2`` (3x3, pen frame; None when absent); ConfigError when malformed."""
    value = model.meta.get("tip_covariance_m2")
    if value is None:
        return None
    try:
        C = np.asarray(value, dtype=np.float64).reshape(3, 3)
    except (TypeError, ValueError):
        C = None
    if C is None or not np.all(np.isfinite(C)) or np.any(np.diag(C) < 0):
        raise ConfigError(f"pen model ({model.source or 'file'}): meta.tip_covariance_m2 must be a 3x3 covariance "
                          "in m^2 (pivot calibration writes it); remove the key to track without it")
    return C


_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])

#: Levenberg-Marquardt stops when a step changes the pose by less than 1e-6 (rad, m): OpenCV's default
#: (FLT_EPSILON) runs all 20 iterations, 8x the time, for the same pose to 1e-8.
_LM_STOP = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 10, 1e-6)


def _detector(dictionary: cv2.aruco.Dictionary, refine: str, lo: int, hi: int,
              min_perimeter_rate: float | None = None) -> cv2.aruco.ArucoDetector:
    """The core's detector with adaptive-threshold windows lo..hi (px; one pass when equal) and, when given,
    the smallest marker perimeter as a share of the image's longer side."""
    detector = make_detector(dictionary, refine)
    params = detector.getDetectorParameters()
    params.adaptiveThreshWinSizeMin, params.adaptiveThreshWinSizeMax = lo, hi
    if min_perimeter_rate is not None:
        params.minMarkerPerimeterRate = min_perimeter_rate
    params.adaptiveThreshWinSizeStep = max(hi - lo, 1)
    detector.setDetectorParameters(params)
    return detector


def _sqpnp(obj: np.ndarray, img: np.ndarray, K: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's SQPnP called directly: per frame the core's general ``solve_pnp`` (checks, conversions, errors)
    costs about a millisecond, a third of the tracking budget."""
    if len(obj) < 3:
        raise PnPError(f"PnP needs at least 3 points, got {len(obj)}")
    try:
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_SQPNP)
    except cv2.error as e:
        raise PnPError(f"PnP failed: {str(e).strip().splitlines()[-1]}") from None
    if not ok or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        raise PnPError(f"PnP found no pose from {len(obj)} points")
    return rvec, tvec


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
    """The track with its time: set in place (the frozen dataclass's own idiom, ``object.__setattr__``) before
    anyone holds it; ``dataclasses.replace`` cost ~20 us a frame."""
    object.__setattr__(track, "ms", ms)
    return track
