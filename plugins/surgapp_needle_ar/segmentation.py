"""Colour segmentation of the green needle (paper 003, "Needle tracking"): textbook HSI thresholds, then
connected components with the small ones dropped in the same pass.

HSI (Gonzalez & Woods): I = (R+G+B)/3, S = 1 - min(R,G,B)/I, H = arccos(((R-G)+(R-B)) / (2 sqrt((R-G)^2 +
(R-B)(G-B)))), H = 360 - H when B > G.  A hue in [65, 160] deg needs G > R and G >= B (H = 60 at R = G > B,
and B > G gives H >= 180), so the arccos is evaluated only on those pixels: the exact model at a fraction
of the cost.  OpenCV has HSV/HLS but not this HSI, hence the few lines here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from surgapp.errors import ConfigError


@dataclass(frozen=True)
class Thresholds:
    """The paper's constants: hue range (deg), minimum saturation and intensity (0..1), minimum component area."""

    h_min: float = 65.0
    h_max: float = 160.0
    s_min: float = 0.15
    i_min: float = 0.06
    min_area_px: int = 100

    def check(self, where: str = "params") -> "Thresholds":
        """ConfigError naming the key when a value is outside its range."""
        for key, lo, hi in (("h_min", 0, 360), ("h_max", 0, 360), ("s_min", 0, 1), ("i_min", 0, 1)):
            v = getattr(self, key)
            if not lo <= v <= hi:
                raise ConfigError(f"{where}.{key}: {v!r} is outside [{lo}, {hi}] (hue in degrees 0-360; "
                                  f"saturation and intensity 0-1)")
        if self.h_min >= self.h_max:
            raise ConfigError(f"{where}.h_min: the hue range [{self.h_min}, {self.h_max}] is empty; "
                              f"give h_min < h_max")
        if self.min_area_px < 1:
            raise ConfigError(f"{where}.min_area_px: expected a positive area, got {self.min_area_px}")
        return self


@dataclass(frozen=True)
class Segmentation:
    """The kept components inside ``window`` = (x0, y0, x1, y1): their pixels (N, 2) as (x, y) in full-image
    coordinates, the number of components kept and dropped, and the mask of the window."""

    window: tuple[int, int, int, int]
    pixels: np.ndarray
    kept: int
    dropped: int
    mask: np.ndarray
    bounds: tuple[float, float, float, float] | None = None  # ``box`` when ``segment`` knows it already

    @property
    def found(self) -> bool:
        return self.kept > 0

    @cached_property
    def box(self) -> tuple[float, float, float, float]:
        """The kept pixels' bounding box (x0, y0, x1, y1), both ends included (computed once: the tracker asks
        for it three times a frame)."""
        if self.bounds is not None:
            return self.bounds
        (x0, y0), (x1, y1) = self.pixels.min(axis=0), self.pixels.max(axis=0)
        return float(x0), float(y0), float(x1), float(y1)


def hsi(bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hue (deg), saturation and intensity (0..1) of every pixel (float32 arrays): the reference form."""
    b, g, r = (c.astype(np.float32) / 255.0 for c in cv2.split(bgr))
    i = (r + g + b) / 3.0
    mn = np.minimum(np.minimum(r, g), b)
    s = np.where(i > 0, 1.0 - mn / np.maximum(i, 1e-12), 0.0)
    return _hue(r, g, b), s.astype(np.float32), i


def _hue(r: np.ndarray, g: np.ndarray, b: np.ndarray) -> np.ndarray:
    num = 0.5 * ((r - g) + (r - b))
    den = np.sqrt((r - g) ** 2 + (r - b) * (g - b))
    theta = np.degrees(np.arccos(np.clip(num / np.maximum(den, 1e-12), -1.0, 1.0)))
    return np.where(b > g, 360.0 - theta, theta).astype(np.float32)


class Scratch:
    """Reused uint8 planes for the colour test (one per tracker).  A frame's channel planes and comparison
    masks are ~0.5 MB each at 800 x 600; allocated afresh every frame they cost more in page faults than the
    work done in them (cv2.split of a full frame: 2.8 ms allocating, 0.06 ms into these planes)."""

    def __init__(self) -> None:
        self._planes = [np.zeros(0, np.uint8) for _ in range(5)]

    def planes(self, shape: tuple[int, int]) -> list[np.ndarray]:
        """Five contiguous (h, w) uint8 views (contents undefined), grown when a larger frame comes.  Each plane
        its own flat buffer: ``cv2.split`` into views of one 2-D buffer wider than the window (the full frame's,
        once a frame was searched whole) cost ~10x the split itself (~200 against 20 us on a tracked window)."""
        h, w = shape
        if len(self._planes[0]) < h * w:
            self._planes = [np.empty(h * w, np.uint8) for _ in range(5)]
        return [p[:h * w].reshape(h, w) for p in self._planes]


def green_mask(bgr: np.ndarray, th: Thresholds, scratch: Scratch | None = None) -> np.ndarray:
    """uint8 mask (255 = needle colour) by the HSI thresholds."""
    b, g, r, c1, c2 = (scratch or Scratch()).planes(bgr.shape[:2])
    # a window cut from the frame is copied first: cv2.split of the strided view cost ~8x the split of the copy
    # (~200 against ~25 us on a tracked window, the copy included)
    bgr = np.ascontiguousarray(bgr)
    cv2.split(bgr, [b, g, r])
    mask = np.zeros(bgr.shape[:2], np.uint8)
    if th.h_max <= 180 and th.h_min >= 60:
        cv2.compare(g, r, cv2.CMP_GT, c1)
        cv2.compare(g, b, cv2.CMP_GE, c2)
        cand = cv2.findNonZero(cv2.bitwise_and(c1, c2, c1))
        if cand is None:
            return mask
        cand = cand.reshape(-1, 2)
        # the candidates by flat index (int32: frames up to 2^31 pixels), their pixels from the contiguous copy
        # (~3x faster than bgr[ys, xs] on a window view)
        idx = cand[:, 1] * bgr.shape[1] + cand[:, 0]
        keep = _green_candidates(bgr.reshape(-1, 3).take(idx, axis=0), th)
        mask.reshape(-1)[idx[keep]] = 255
        return mask
    else:
        ys, xs = np.nonzero(np.ones(bgr.shape[:2], bool))
        rr = r[ys, xs].astype(np.float32) / 255.0
        gg = g[ys, xs].astype(np.float32) / 255.0
        bb = b[ys, xs].astype(np.float32) / 255.0
        i = (rr + gg + bb) / 3.0
        s = 1.0 - np.minimum(np.minimum(rr, gg), bb) / np.maximum(i, 1e-12)
        h = _hue(rr, gg, bb)
        keep = (h >= th.h_min) & (h <= th.h_max) & (s >= th.s_min) & (i >= th.i_min)
        mask[ys[keep], xs[keep]] = 255
    return mask


def _green_candidates(px: np.ndarray, th: Thresholds) -> np.ndarray:
    """The HSI test of pixels (N, 3) BGR with G > R and G >= B (so H = theta <= 180 deg), written without the
    arccos: H in [h_min, h_max] is cos(h_max) <= num / den <= cos(h_min) (den > 0), S >= s_min is
    min <= (1 - s_min) I and I >= i_min is R + G + B >= 3 i_min (all in 8-bit units); the same pixels as the
    textbook form but for ties at a threshold (~2x faster on a needle's window)."""
    v = px.astype(np.float32)
    bb, gg, rr = v[:, 0], v[:, 1], v[:, 2]
    rg, rb = rr - gg, rr - bb
    num = 0.5 * (rg + rb)
    den = np.maximum(np.sqrt(rg * rg + rb * (gg - bb)), 1e-12 * 255.0)
    total = rr + gg + bb
    return (num >= math.cos(math.radians(th.h_max)) * den) & (num <= math.cos(math.radians(th.h_min)) * den) & \
        (np.minimum(rr, bb) <= (1.0 - th.s_min) * total / 3.0) & (total >= 3.0 * 255.0 * th.i_min)


def segment(bgr: np.ndarray, th: Thresholds, window: tuple[int, int, int, int] | None = None, *,
            touching: tuple[int, int, int, int] | None = None, scratch: Scratch | None = None) -> Segmentation:
    """Green pixels of the components of at least ``th.min_area_px`` inside ``window`` (full image if None);
    with ``touching``, only the components with a pixel in that box (the start-up area a needle passes).
    ``scratch``: planes reused from frame to frame (see ``Scratch``)."""
    h, w = bgr.shape[:2]
    window = (0, 0, w, h) if window is None else clip_window(window, (w, h))
    x0, y0, x1, y1 = window
    if x1 <= x0 or y1 <= y0:  # a window off the image (clipped to nothing): nothing in it, an empty mask
        return Segmentation(window, np.zeros((0, 2)), 0, 0, np.zeros((max(y1 - y0, 0), max(x1 - x0, 0)), np.uint8))
    full = green_mask(bgr[y0:y1, x0:x1], th, scratch)
    # the components are labelled inside the green pixels' bounding box only (a needle is a small part of a
    # frame; labelling and listing the whole window cost ~6 ms of an 800x600 frame)
    bx, by, bw, bh = cv2.boundingRect(full)
    if bw == 0 or bh == 0:
        return Segmentation(window, np.zeros((0, 2)), 0, 0, full)
    mask = full[by:by + bh, bx:bx + bw]
    x0, y0 = x0 + bx, y0 + by
    # 16-bit labels (~2.7x faster than 32-bit) whenever they cannot overflow: never more components than pixels
    ltype = cv2.CV_16U if cv2.countNonZero(mask) < 65535 else cv2.CV_32S
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=ltype)
    big = (stats[1:, cv2.CC_STAT_AREA] >= th.min_area_px).nonzero()[0] + 1  # (the array method: no wrapper)
    if touching is not None and len(big):
        tx0, ty0, tx1, ty1 = touching
        sub = labels[max(ty0 - y0, 0):max(ty1 - y0, 0), max(tx0 - x0, 0):max(tx1 - x0, 0)]
        big = np.intersect1d(big, np.unique(sub))
    if len(big) < n - 1:
        lut = np.zeros(max(n, 256), np.uint8)
        lut[big] = 255
        # the kept components' mask by a lookup table of the labels (a numpy fancy index cost ~10x as much)
        mask = cv2.LUT(labels.astype(np.uint8), lut[:256]) if n <= 256 else lut[labels]
    found = cv2.findNonZero(mask)
    if found is None:
        pixels, bounds = np.zeros((0, 2)), None
    else:
        pixels = (found.reshape(-1, 2) + np.array([x0, y0], np.int32)).astype(np.float64)  # (exact integers)
        rx, ry, rw, rh = cv2.boundingRect(found)
        bounds = (float(x0 + rx), float(y0 + ry), float(x0 + rx + rw - 1), float(y0 + ry + rh - 1))
    if len(big) < n - 1:
        full = np.zeros_like(full)
        full[by:by + bh, bx:bx + bw] = mask
    return Segmentation(window, pixels, int(len(big)), int(n - 1 - len(big)), full, bounds)


def clip_window(window: tuple[float, float, float, float], size: tuple[int, int]) -> tuple[int, int, int, int]:
    """A window (x0, y0, x1, y1) rounded outward and clipped to the image (w, h)."""
    w, h = size
    x0, y0, x1, y1 = window
    # (math's floor / ceil: the same integers as numpy's on a Python float or int, without a ufunc call each)
    x0, y0 = max(0, math.floor(x0)), max(0, math.floor(y0))
    x1, y1 = min(w, math.ceil(x1)), min(h, math.ceil(y1))
    return x0, y0, max(x0, x1), max(y0, y1)


def centre_window(size: tuple[int, int], side_px: int) -> tuple[int, int, int, int]:
    """The start-up search area: a ``side_px`` square in the image centre."""
    w, h = size
    return clip_window((w / 2 - side_px / 2, h / 2 - side_px / 2, w / 2 + side_px / 2, h / 2 + side_px / 2), size)


def hue_histogram(bgr: np.ndarray, window: tuple[int, int, int, int], bins: int = 36) -> np.ndarray:
    """Counts of the HSI hue (deg, ``bins`` bins over 0-360) of the window's pixels with S >= 0.05: what a
    user checks when no green is found (is the white balance off?)."""
    x0, y0, x1, y1 = window
    h, s, _ = hsi(bgr[y0:y1, x0:x1])
    return np.histogram(h[s >= 0.05], bins=bins, range=(0.0, 360.0))[0]


def ring_point(bgr: np.ndarray, seg: Segmentation, hue: tuple[float, float], lens, *, margin_px: int = 12,
               min_px: int = 8) -> np.ndarray | None:
    """The centroid (undistorted px) of a coloured ring on the needle: the largest component of pixels with an
    HSI hue in ``hue`` (deg), S >= 0.3 and I >= 0.06 within ``margin_px`` of the needle's pixel box; None when
    fewer than ``min_px`` such pixels are seen."""
    h, w = bgr.shape[:2]
    (x0, y0), (x1, y1) = seg.pixels.min(axis=0).astype(int), seg.pixels.max(axis=0).astype(int)
    x0, y0 = max(x0 - margin_px, 0), max(y0 - margin_px, 0)
    x1, y1 = min(x1 + margin_px + 1, w), min(y1 + margin_px + 1, h)
    hh, ss, ii = hsi(bgr[y0:y1, x0:x1])
    mask = ((hh >= hue[0]) & (hh <= hue[1]) & (ss >= 0.3) & (ii >= 0.06)).astype(np.uint8)
    n, labels, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n < 2:
        return None
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    if stats[k, cv2.CC_STAT_AREA] < min_px:
        return None
    return lens.undistort(np.array([[cents[k][0] + x0, cents[k][1] + y0]]))[0]
