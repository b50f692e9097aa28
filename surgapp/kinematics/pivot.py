"""Pivot calibration: the tip of a tracked tool from poses taken while it turns about its tip.

Every pose ``T_ref_tool`` maps the unknown tip ``p`` (tool frame) onto the unknown fixed pivot ``q``
(reference frame): ``R_i p + t_i = q``.  Stacked, ``[R_i  -I] [p; q] = -t_i`` is one linear least-squares
problem (the algebraic one-step method, as scikit-surgerycalibration's ``pivot_calibration``); written with
``numpy.linalg.lstsq`` because it is four lines and gives the RMS residual in the same units directly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surgapp.errors import ConfigError


@dataclass(frozen=True)
class PivotResult:
    """``tip`` in the tool frame and ``pivot`` in the reference frame (m); residual RMS (m) of |R p + t - q|;
    ``tip_covariance`` (3x3, m^2, tool frame) the least-squares ``s^2 (A^T A)^-1`` block of the tip, s^2 the
    residuals' variance (3N - 6 degrees of freedom)."""

    tip: np.ndarray
    pivot: np.ndarray
    rms_m: float
    poses: int
    rotation_spread_deg: float  # largest angle between any pose's rotation and the mean: small = ill-posed
    tip_covariance: np.ndarray

    @property
    def rms_mm(self) -> float:
        return 1000.0 * self.rms_m


#: below this spread of orientations the tip is not determined (the poses barely turn about it)
MIN_SPREAD_DEG = 10.0


def pivot_calibration(T_ref_tool: np.ndarray) -> PivotResult:
    """Least-squares tip and pivot from (N, 4, 4) poses; ConfigError when they do not turn enough to fix it."""
    T = np.asarray(T_ref_tool, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) < 3:
        raise ConfigError(f"pivot calibration needs at least 3 poses (N, 4, 4), got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ConfigError("pivot calibration: the poses contain NaN or infinite values (drop the lost frames)")
    R, t = T[:, :3, :3], T[:, :3, 3]
    spread = _spread_deg(R)
    if spread < MIN_SPREAD_DEG:
        raise ConfigError(f"pivot calibration: the tool turned only {spread:.1f} deg about its tip (need "
                          f">= {MIN_SPREAD_DEG:g}); tilt it further in every direction while keeping the tip still")
    A = np.concatenate([R, -np.broadcast_to(np.eye(3), R.shape)], axis=2).reshape(-1, 6)
    x, *_ = np.linalg.lstsq(A, -t.reshape(-1), rcond=None)
    tip, pivot = x[:3], x[3:]
    residual = R @ tip + t - pivot
    rms = float(np.sqrt(np.mean(np.sum(residual ** 2, axis=1))))
    s2 = float(np.sum(residual ** 2)) / max(3 * len(T) - 6, 1)
    return PivotResult(tip, pivot, rms, len(T), spread, s2 * np.linalg.inv(A.T @ A)[:3, :3])


def _spread_deg(R: np.ndarray) -> float:
    from scipy.spatial.transform import Rotation
    rot = Rotation.from_matrix(R)
    mean = rot.mean()
    return float(np.degrees((mean.inv() * rot).magnitude().max()))
