"""Step 1 (paper 004 IV-B): the camera-to-marker transform g_McC from a tracked calibration board.

Each sample pairs the board pose seen by the camera (corners -> PnP -> g_CD) with the tracker's reading
of the board and camera markers (g_MdMc, eq. 1).  Eq. 4 gives one g_McC per sample; eq. 5 combines them
by minimising, over g_McC, the per-sample errors of g_x = g_McC inv(g_DC) inv(g_MdD) g_MdMc (identity
when everything agrees): translation p_x and alpha times the rotation.  SciPy's ``least_squares`` (squared
errors) stands in for the paper's fmincon on the unsquared sum: the unsquared (robust) forms were biased
on synthetic data here.  Robustness comes from the outlier test instead: samples whose eq. 5 error is far
above the rest (median + k MAD) are reported and left out of a second pass.

``collect`` gathers the samples from the devices while the board moves (a scripted motion in the
simulation, a person's hand on the real setup): every dropped sample is counted with its reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from surgapp.errors import PluginError
from surgapp.geometry import invert, mean_T

from surgapp_dvrk_calib import frames as F


@dataclass(frozen=True)
class BoardSample:
    """One synchronised observation: g_DC from the camera, g_MdMc from the tracker (at the image's stamp)."""

    T_D_C: np.ndarray
    T_Md_Mc: np.ndarray
    stamp: float
    rms_px: float
    corners: int


@dataclass(frozen=True)
class Step1Result:
    T_Mc_C: np.ndarray
    samples: int  # used in the final pass
    outliers: tuple[int, ...]  # indices into the collected samples
    translation_rms_mm: float  # per-sample |p_x| over the inliers
    rotation_rms_deg: float
    alpha_m_per_rad: float
    closed_form_T_Mc_C: np.ndarray  # the mean of the per-sample eq. 4 solutions (the start)
    dropped: dict = field(default_factory=dict)  # reason -> count, from collection

    def summary(self) -> dict:
        return {"samples": self.samples, "outliers": len(self.outliers), "outlier_indices": list(self.outliers),
                "translation_rms_mm": self.translation_rms_mm, "rotation_rms_deg": self.rotation_rms_deg,
                "alpha_m_per_rad": self.alpha_m_per_rad, "dropped": dict(self.dropped)}


def residuals(T_Mc_C: np.ndarray, samples: list[BoardSample], T_Md_D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per sample: p_x (N, 3) in m and the rotation vector of R_x (N, 3) in rad (eq. 5's g_x)."""
    T_D_Md = invert(T_Md_D)
    G = np.array([T_Mc_C @ invert(s.T_D_C) @ T_D_Md @ s.T_Md_Mc for s in samples])
    return G[:, :3, 3], Rotation.from_matrix(G[:, :3, :3]).as_rotvec()


def solve(samples: list[BoardSample], T_Md_D: np.ndarray, *, alpha: float = 0.01, outlier_factor: float = 4.0,
          min_samples: int = 10, dropped: dict | None = None) -> Step1Result:
    """Eq. 5 over the samples (alpha in m per rad: 0.01 counts 1 degree like 0.17 mm)."""
    if len(samples) < min_samples:
        raise PluginError(f"step 1: {len(samples)} usable board samples, at least {min_samples} needed; move the "
                          f"board through more positions and tilts where both the camera and the tracker see it"
                          + (f" (dropped: {_fmt(dropped)})" if dropped else ""))
    start = mean_T([F.eq4(s.T_Md_Mc, T_Md_D, s.T_D_C) for s in samples])
    keep = np.arange(len(samples))
    T = _optimise(start, samples, T_Md_D, alpha)
    p, r = residuals(T, samples, T_Md_D)
    err = np.linalg.norm(p, axis=1) + alpha * np.linalg.norm(r, axis=1)
    med = float(np.median(err))
    mad = float(np.median(np.abs(err - med))) * 1.4826
    out = np.flatnonzero(err > med + outlier_factor * max(mad, 1e-9))
    if out.size:
        keep = np.setdiff1d(keep, out)
        T = _optimise(T, [samples[i] for i in keep], T_Md_D, alpha)
        p, r = residuals(T, [samples[i] for i in keep], T_Md_D)
    return Step1Result(
        T_Mc_C=T, samples=int(keep.size), outliers=tuple(int(i) for i in out),
        translation_rms_mm=1000 * float(np.sqrt(np.mean(np.sum(p * p, axis=1)))),
        rotation_rms_deg=math.degrees(float(np.sqrt(np.mean(np.sum(r * r, axis=1))))),
        alpha_m_per_rad=alpha, closed_form_T_Mc_C=start, dropped=dict(dropped or {}))


def _optimise(start: np.ndarray, samples: list[BoardSample], T_Md_D: np.ndarray, alpha: float) -> np.ndarray:
    """Minimise the soft-L1 sum of |p_x| and alpha |rotvec(R_x)| over a 6-vector perturbation of ``start``."""
    T_D_Md = invert(T_Md_D)
    B = np.array([invert(s.T_D_C) @ T_D_Md @ s.T_Md_Mc for s in samples])  # g_x = X @ B_i

    def pose(x: np.ndarray) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix() @ start[:3, :3]
        T[:3, 3] = start[:3, 3] + x[3:]
        return T

    def fun(x: np.ndarray) -> np.ndarray:
        G = pose(x) @ B
        R = G[:, :3, :3]  # near identity: its rotation vector is the antisymmetric part
        rot = 0.5 * np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
        return np.concatenate([G[:, :3, 3], alpha * rot], axis=1).ravel()

    # Plain least squares: a robust loss (soft-L1, Huber: closer to the paper's unsquared sum) biased g_McC by
    # ~0.3 mm / 0.06 deg on synthetic data here, against 0.05 mm / 0.01 deg; outliers go by the MAD test instead.
    res = least_squares(fun, np.zeros(6), method="lm", x_scale=np.array([1e-2] * 3 + [1e-3] * 3))
    return pose(res.x)


def _fmt(counts: dict | None) -> str:
    return ", ".join(f"{k}: {v}" for k, v in sorted((counts or {}).items())) or "none"


def collect(ctx: Any, detect: Callable[[Any], tuple[np.ndarray, float, int] | str], n: int, *,
            tracker_role: str = "tracker", max_attempts: int | None = None) -> tuple[list[BoardSample], dict]:
    """Grab frames until ``n`` usable samples: ``detect(frame)`` returns (T_C_D, rms_px, corners) or a reason
    string; the tracker is read up to the image's stamp and g_MdMc interpolated at it (eq. 1 in the registry).

    Returns the samples and the dropped counts by reason ("board not found", "ambiguous pose", "Md not
    visible", ...).  Stops with a PluginError after ``max_attempts`` frames (default 4 n) naming what dropped.
    """
    tracker = ctx.device(tracker_role)
    camera_role = "camera"
    out: list[BoardSample] = []
    dropped: dict[str, int] = {}
    attempts = max_attempts or 4 * n
    ctx.progress.total(n)
    for k, frame in enumerate(ctx.frames_of(camera_role, attempts)):
        found = detect(frame)
        reason = found if isinstance(found, str) else None
        if reason is None:
            reason = _read_tracker_until(tracker, frame.stamp)
        T_Md_Mc = None
        if reason is None:
            try:
                T_Md_Mc = F.g(ctx.frames, F.MD, F.MC, stamp=frame.stamp)
            except Exception as err:  # a marker was missing around this stamp: no interpolation possible
                reason = f"tracker: {type(err).__name__}"
        if reason is not None:
            dropped[reason] = dropped.get(reason, 0) + 1
            continue
        T_C_D, rms_px, corners = found
        out.append(BoardSample(invert(T_C_D), T_Md_Mc, float(frame.stamp), float(rms_px), int(corners)))
        if len(out) >= n:
            break
    return out, dropped


def _read_tracker_until(tracker: Any, stamp: float) -> str | None:
    """Read the tracker until a sample at or after ``stamp`` in which both Md and Mc are visible, and the one
    before it had them too (so the registry can interpolate at ``stamp``); a reason string if not."""
    for _ in range(4):
        sample = tracker.read()
        missing = [m for m in (F.MD, F.MC) if not sample.tools.get(m) or not sample.tools[m].visible]
        if missing:
            return f"{'/'.join(missing)} not visible to the tracker"
        if sample.stamp >= stamp:
            return None
    return "tracker behind the camera"
