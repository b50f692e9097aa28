"""Image-space camera effects on rendered frames, all with OpenCV (vectorised, ~ms per frame).

Why image space: pybullet's EGL renderer ignores light colour and coefficients, and a plane under a
directional light is lit uniformly in both of pybullet's renderers (EGL and TinyRenderer), so
exposure, vignetting, blur, noise and lens distortion are applied to the rendered pixels here.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


# ---------------------------------------------------------------------------------------------- lens distortion

@dataclass(frozen=True)
class DistortionRemap:
    """Render an ideal pinhole image with ``K_render`` at ``render_size`` (a margin around the
    output), then ``apply`` remaps it to the distorted image of ``K``, ``dist`` at ``size``.

    For each output (distorted) pixel the map holds where its ray lands in the ideal render,
    found with ``cv2.undistortPoints`` (iterated to 1e-12) (the exact inverse of ``cv2.projectPoints``' model).
    """

    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int]
    K_render: np.ndarray
    render_size: tuple[int, int]
    map1: np.ndarray
    map2: np.ndarray

    @classmethod
    def build(cls, K: np.ndarray, dist: np.ndarray, size: tuple[int, int], margin_px: int = 2,
              fit: tuple[int, int] | None = None) -> "DistortionRemap":
        """``fit``: a render up to 10 % larger than this (w, h) is drawn scaled down to fit it (one pass of a
        renderer whose window is that size instead of four tiles; the ideal image is then up to 10 % coarser
        before the remap)."""
        K = np.asarray(K, dtype=np.float64)
        dist = np.asarray(dist, dtype=np.float64).ravel()
        w, h = size
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        norm = cv2.undistortPoints(pts, K, dist, criteria=crit).reshape(-1, 2)
        if not np.all(np.isfinite(norm)):
            raise ValueError("lens distortion model is not invertible over the image; check dist")
        x = K[0, 0] * norm[:, 0] + K[0, 1] * norm[:, 1]
        y = K[1, 1] * norm[:, 1]
        lo = np.floor(np.array([x.min(), y.min()])) - margin_px
        hi = np.ceil(np.array([x.max(), y.max()])) + margin_px
        rw, rh = int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1
        if rw > 4 * w or rh > 4 * h:
            raise ValueError(f"lens distortion {dist.tolist()} needs a {rw}x{rh} render for a {w}x{h} image; "
                             "the distortion is too strong (or wrong sign) for this model")
        scale = 1.0
        if fit is not None and (rw > fit[0] or rh > fit[1]) and min(fit[0] / rw, fit[1] / rh) >= 0.9:
            scale = min((fit[0] - 1) / (rw - 1), (fit[1] - 1) / (rh - 1))
            rw, rh = min(int(np.ceil((rw - 1) * scale)) + 1, fit[0]), min(int(np.ceil((rh - 1) * scale)) + 1, fit[1])
        K_render = K.copy()
        K_render[:2] *= scale
        K_render[0, 2], K_render[1, 2] = -lo[0] * scale, -lo[1] * scale
        mx = ((x - lo[0]) * scale).reshape(h, w).astype(np.float32)
        my = ((y - lo[1]) * scale).reshape(h, w).astype(np.float32)
        map1, map2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
        return cls(K, dist, (w, h), K_render, (rw, rh), map1, map2)

    def apply(self, rendered: np.ndarray) -> np.ndarray:
        return cv2.remap(rendered, self.map1, self.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


# ---------------------------------------------------------------------------------------------- blur

def motion_blur(img: np.ndarray, length_px: float, angle_deg: float = 0.0) -> np.ndarray:
    """Linear motion blur of ``length_px`` along ``angle_deg`` (0 = image x axis)."""
    if length_px <= 1.0:
        return img
    n = int(np.ceil(length_px)) | 1
    k = np.zeros((n, n), np.float32)
    c = n // 2
    a = np.radians(angle_deg)
    d = np.array([np.cos(a), np.sin(a)]) * (length_px - 1) / 2
    p0 = (int(round((c - d[0]) * 16)), int(round((c - d[1]) * 16)))
    p1 = (int(round((c + d[0]) * 16)), int(round((c + d[1]) * 16)))
    cv2.line(k, p0, p1, 1.0, 1, cv2.LINE_AA, shift=4)
    return cv2.filter2D(img, -1, k / k.sum(), borderType=cv2.BORDER_REPLICATE)


def defocus(img: np.ndarray, depth: np.ndarray, focus_m: float, dof_m: float, max_sigma_px: float,
            levels: int = 5) -> np.ndarray:
    """Depth-of-field blur: sharp within ``focus_m +/- dof_m / 2``, Gaussian sigma growing with the
    distance outside it (reaching ``max_sigma_px`` one more depth of field away), in ``levels`` steps."""
    if max_sigma_px <= 0:
        return img
    d = np.where(np.isfinite(depth), depth, focus_m + 10 * dof_m).astype(np.float32)
    excess = np.maximum(np.abs(d - focus_m) - dof_m / 2, 0) / max(dof_m, 1e-6)
    sigma = np.minimum(excess, 1.0) * max_sigma_px
    step = max_sigma_px / (levels - 1)
    level = np.rint(sigma / step).astype(np.int32)
    out = img.copy()
    for i in range(1, levels):
        mask = level == i
        if mask.any():
            out[mask] = cv2.GaussianBlur(img, (0, 0), i * step)[mask]
    return out


# ---------------------------------------------------------------------------------------------- photometric

def vignetting_map(size: tuple[int, int], K: np.ndarray, strength: float) -> np.ndarray:
    """A (H, W, 1) float32 gain ``1 - strength * r^2 / r_corner^2`` about the principal point."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float32) - K[0, 2], np.arange(h, dtype=np.float32) - K[1, 2])
    r2 = u * u + v * v
    return (1.0 - strength * r2 / r2.max())[:, :, None].astype(np.float32)


def photometric(img: np.ndarray, gain: float, noise_sigma: float, rng: np.random.Generator,
                vignette: np.ndarray | None = None) -> np.ndarray:
    """Exposure gain, vignetting and additive Gaussian sensor noise (sigma in grey levels), clipped to uint8.

    The noise comes from OpenCV's (thread-local) RNG seeded from ``rng`` each frame: deterministic per
    seed and ~5x faster than numpy's normal generator at 1280x720.
    """
    if gain == 1.0 and noise_sigma <= 0 and vignette is None:
        return img
    f = img.astype(np.float32)
    if vignette is not None:
        f = cv2.multiply(f, np.broadcast_to(vignette, f.shape).astype(np.float32) * np.float32(gain))
    elif gain != 1.0:
        f *= np.float32(gain)
    if noise_sigma > 0:
        noise = np.empty((f.shape[0], f.size // f.shape[0]), np.float32)  # one channel: randn's scalars apply
        cv2.setRNGSeed(int(rng.integers(2**31 - 1)))
        cv2.randn(noise, 0.0, float(noise_sigma))
        f += noise.reshape(f.shape)
    return cv2.convertScaleAbs(cv2.max(f, 0.0))  # rounds and saturates to [0, 255]
