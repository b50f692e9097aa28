"""The paper's evaluation (IV-A/B): trials at fixed distances, captures aligned with Umeyama, errors (9)-(10).

Truth is the simulator's: the pen body's pose ``T_world_<pen>`` from the registry and its as-built marker
corners.  The model's frame (the nominal design's centre, or the calibrated reference marker) is put on the
body by the best rigid fit of the model's corners onto the true ones (``truth_offset``), so a model's error
in shape shows as pose error rather than being hidden.

Each capture is also aligned as in the paper: Umeyama (rigid) on the trajectories of the pen frame's origin
and of three points 50 mm along its axes (positions alone leave the alignment's rotation undetermined when
the pen mostly turns in place), then errors of the aligned poses.  Both readings are reported.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2

from surgapp.geometry import umeyama, umeyama_fit
from surgapp.vision.errors import pose_error

from surgapp_dodecapen.pen_model import PenModel

AXIS_POINTS_M = 0.05
#: chi-square quantiles of 3 degrees of freedom at 68.27 / 95.45 / 99.73 % (1, 2, 3 sigma): a 3D error inside the
#: k-sigma ellipsoid has a squared Mahalanobis distance below CHI2_3[k]
CHI2_3 = {k: float(chi2.ppf(chi2.cdf(k * k, 1), 3)) for k in (1, 2, 3)}
CHI2_3_1SIGMA = CHI2_3[1]


def truth_offset(model: PenModel, true_corners: dict[int, np.ndarray]) -> tuple[np.ndarray, float]:
    """``T_body_model`` (the model frame on the true body) and the fit's RMS (m)."""
    ids = [m for m in model.ids if m in true_corners]
    fit = umeyama_fit(np.concatenate([model.marker_corners(m) for m in ids]),
                      np.concatenate([true_corners[m] for m in ids]))
    return fit.T, fit.rms


@dataclass
class Capture:
    """One capture: per frame the estimate (None when lost), the truth, tip estimate and covariance."""

    distance_m: float
    index: int
    estimates: list = field(default_factory=list)  # T_camera_pen or None
    truths: list = field(default_factory=list)  # T_camera_pen (true)
    tips: list = field(default_factory=list)  # (tip estimate, tip covariance, true tip) or None
    ms: list = field(default_factory=list)

    def add(self, T_est: np.ndarray | None, T_true: np.ndarray, ms: float, tip: tuple | None = None) -> None:
        self.estimates.append(T_est)
        self.truths.append(T_true)
        self.ms.append(ms)
        self.tips.append(tip)

    def errors(self, aligned: bool) -> np.ndarray:
        """(n, 2) translation (m) and rotation (rad) errors of the tracked frames."""
        pairs = [(e, t) for e, t in zip(self.estimates, self.truths) if e is not None]
        if not pairs:
            return np.zeros((0, 2))
        A = align(pairs) if aligned and len(pairs) >= 2 else np.eye(4)
        out = [pose_error(A @ e, t) for e, t in pairs]
        return np.array([[p.translation_m, p.rotation_rad] for p in out])

    @property
    def tracked(self) -> int:
        return sum(e is not None for e in self.estimates)


def align(pairs: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """The rigid T that best maps the estimated trajectory onto the true one (Umeyama on origin + axis points)."""
    local = np.vstack([np.zeros(3), AXIS_POINTS_M * np.eye(3)])
    src = np.concatenate([local @ e[:3, :3].T + e[:3, 3] for e, _ in pairs])
    dst = np.concatenate([local @ t[:3, :3].T + t[:3, 3] for _, t in pairs])
    return umeyama(src, dst)


def accuracy_rows(captures: list[Capture]) -> list[dict]:
    """One row per distance: aligned errors mean +- std (mm, deg), unaligned means, frames, tracked %."""
    rows = []
    for d in sorted({c.distance_m for c in captures}):
        cs = [c for c in captures if c.distance_m == d]
        al = np.concatenate([c.errors(True) for c in cs])
        raw = np.concatenate([c.errors(False) for c in cs])
        frames = sum(len(c.estimates) for c in cs)
        tracked = sum(c.tracked for c in cs)
        rows.append({"distance_m": round(float(d), 4),
                     "mean_trans_mm": _stat(al[:, 0], np.mean, 1e3), "std_trans_mm": _stat(al[:, 0], np.std, 1e3),
                     "mean_rot_deg": _stat(al[:, 1], np.mean, 180 / np.pi),
                     "std_rot_deg": _stat(al[:, 1], np.std, 180 / np.pi),
                     "unaligned_mean_trans_mm": _stat(raw[:, 0], np.mean, 1e3),
                     "unaligned_std_trans_mm": _stat(raw[:, 0], np.std, 1e3),
                     "unaligned_mean_rot_deg": _stat(raw[:, 1], np.mean, 180 / np.pi),
                     "unaligned_std_rot_deg": _stat(raw[:, 1], np.std, 180 / np.pi),
                     "frames": frames, "tracked_pct": round(100.0 * tracked / max(frames, 1), 2),
                     "tracking_ms_median": round(float(np.median([m for c in cs for m in c.ms])), 3)})
    return rows


def summary(rows: list[dict], captures: list[Capture]) -> dict:
    """Means over all distances (the paper's headline), median tracking time, tracked share."""
    frames = sum(len(c.estimates) for c in captures)
    return {"mean_trans_mm": _mean([r["mean_trans_mm"] for r in rows]),
            "mean_rot_deg": _mean([r["mean_rot_deg"] for r in rows]),
            "unaligned_mean_trans_mm": _mean([r["unaligned_mean_trans_mm"] for r in rows]),
            "unaligned_mean_rot_deg": _mean([r["unaligned_mean_rot_deg"] for r in rows]),
            "tracking_ms_median": round(float(np.median([m for c in captures for m in c.ms])), 3) if frames else None,
            "tracked_pct": round(100.0 * sum(c.tracked for c in captures) / max(frames, 1), 2),
            "distances_m": [r["distance_m"] for r in rows]}


@dataclass(frozen=True)
class TipSample:
    """One frame's tip: the estimate and its full covariance (the pose's plus the tip calibration's), the true
    tip, the pose's share of the covariance and the model's tip at the true pose (m, m^2, camera frame)."""

    estimate: np.ndarray
    covariance: np.ndarray
    true: np.ndarray
    covariance_pose: np.ndarray | None = None
    model_tip: np.ndarray | None = None


def tip_uncertainty(captures: list[Capture]) -> dict:
    """How well each pose's tip covariance predicts its tip error: the share of per-axis errors within one,
    two and three sigma (68.3 / 95.4 / 99.7 % if the covariance is right) and of 3D errors inside the 1-, 2-
    and 3-sigma ellipsoids, graded two ways, each error against the covariance that models it:

    - ``pose_aligned_*``: the tip error the pose alone makes (the estimate against the model's tip at the true
      pose), after each capture's alignment (which removes what is constant over a capture: the camera
      calibration's error), against the pose's covariance (the edge or corner model);
    - ``full_unaligned_*``: the error against the true tip, unaligned, against the full covariance (the pose's
      plus the tip calibration's: the pivot calibration's error turns with the pen, no alignment removes it).
      What neither models (the distortion coefficients' and the object calibration's errors) shows here."""
    out: dict = {}
    for name, aligned in (("pose_aligned_", True), ("full_unaligned_", False)):
        axis, ellipsoid, errors, sigmas = [], [], [], []
        for c in captures:
            pairs = [(e, t) for e, t in zip(c.estimates, c.truths) if e is not None]
            A = align(pairs) if aligned and len(pairs) >= 2 else np.eye(4)
            for tip in c.tips:
                if tip is None or tip.covariance is None:
                    continue
                if aligned:
                    if tip.covariance_pose is None or tip.model_tip is None:
                        continue
                    e, C = A[:3, :3] @ tip.estimate + A[:3, 3] - tip.model_tip, tip.covariance_pose
                else:
                    e, C = tip.estimate - tip.true, tip.covariance
                C = A[:3, :3] @ C @ A[:3, :3].T
                axis += list(np.abs(e) / np.sqrt(np.diag(C)))
                ellipsoid.append(float(e @ np.linalg.solve(C, e)))
                errors.append(np.linalg.norm(e))
                sigmas.append(np.sqrt(np.trace(C) / 3))
        if not errors:
            continue
        axis, ellipsoid = np.array(axis), np.array(ellipsoid)
        out[f"{name}frames"] = len(errors)
        for k in (1, 2, 3):
            out[f"{name}within_{k}_sigma_pct"] = round(100 * float(np.mean(axis <= k)), 1)
            out[f"{name}within_{k}_sigma_ellipsoid_pct"] = round(100 * float(np.mean(ellipsoid <= CHI2_3[k])), 1)
        out[f"{name}mean_error_mm"] = round(1e3 * float(np.mean(errors)), 4)
        out[f"{name}mean_sigma_mm"] = round(1e3 * float(np.mean(sigmas)), 4)
    return out or {"frames": 0}


def _stat(values: np.ndarray, fn, scale: float) -> float | None:
    return round(float(fn(values)) * scale, 4) if len(values) else None


def _mean(values: list) -> float | None:
    v = [x for x in values if x is not None]
    return round(float(np.mean(v)), 4) if v else None
