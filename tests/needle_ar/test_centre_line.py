"""The centre line of a wire the image border cuts (``ellipse.centre_line`` / ``fit_centre_line`` with ``clip``):
the bins whose band the border clips are left out, so every centroid kept lies on the wire's axis.

Ground truth: the band is drawn by OpenCV around a known axis ellipse (``cv2.ellipse``, 9 px thick), then cut
by the frame's right border; the kept centroids' Sampson distances to that axis ellipse are the check.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from surgapp.vision.calibration import CameraCalibration
from surgapp.vision.circle_pose import Ellipse, conic_distances
from surgapp_needle_ar.ellipse import Lens, centre_line, fit_centre_line

SIZE = (800, 600)
LENS = Lens(CameraCalibration(K=np.array([[477.0, 0, 399.5], [0, 477.0, 299.5], [0, 0, 1]]), dist=np.zeros(5),
                              size=SIZE))


def _band(cx: float, cy: float, a: float, b: float, angle: float) -> tuple[np.ndarray, Ellipse]:
    """The pixels (x, y) of a 9 px band around the whole axis ellipse (no end caps: only the border ends it),
    clipped to the frame, and that axis ellipse."""
    mask = np.zeros(SIZE[::-1], np.uint8)
    s = 16  # cv2.ellipse's sub-pixel shift
    cv2.ellipse(mask, (round(cx * s), round(cy * s)), (round(a * s), round(b * s)), angle, 0, 360, 255, 9,
                cv2.LINE_8, 4)
    ys, xs = np.nonzero(mask)
    return np.column_stack([xs, ys]).astype(float), Ellipse(cx, cy, a, b, angle % 180.0)


def test_the_border_bins_are_left_out():
    for cx, cy, angle in ((720.0, 300.0, 0.0), (730.0, 320.0, 20.0), (700.0, 280.0, -15.0)):
        px, axis = _band(cx, cy, 130.0, 90.0, angle)
        assert px[:, 0].max() == SIZE[0] - 1  # the border cuts the band
        kept, _ = centre_line(axis, px, clip=SIZE)
        every, _ = centre_line(axis, px)
        off_kept = np.abs(conic_distances(axis.conic(), kept))
        off_every = np.abs(conic_distances(axis.conic(), every))
        assert off_kept.max() < 0.6, off_kept.max()  # the staircase of an 8-connected band only
        assert off_every.max() > 1.5, off_every.max()  # the clipped bins' centroids lie off the axis
        assert len(every) - len(kept) >= 1 and len(kept) >= 8


def test_no_border_no_change_and_the_fit_keeps_its_axis():
    px, axis = _band(400.0, 300.0, 130.0, 90.0, 10.0)  # inside the frame: clip changes nothing, bit for bit
    a, wa = centre_line(axis, px, clip=SIZE)
    b, wb = centre_line(axis, px)
    assert np.array_equal(a, b) and np.array_equal(wa, wb)
    f1, f2 = fit_centre_line(LENS, px, clip=SIZE), fit_centre_line(LENS, px)
    assert f1.ellipse == f2.ellipse
    px, axis = _band(720.0, 300.0, 130.0, 90.0, 0.0)  # cut: the fit's centre line (what the edge fit's guard
    # reads) holds no clipped bin, and its ellipse stays on the axis
    with_clip, without = fit_centre_line(LENS, px, clip=SIZE), fit_centre_line(LENS, px)
    assert np.abs(conic_distances(axis.conic(), with_clip.points)).max() < 0.6
    assert np.abs(conic_distances(axis.conic(), without.points)).max() > 1.5
    e = with_clip.ellipse
    assert math.hypot(e.cx - axis.cx, e.cy - axis.cy) + abs(e.a - axis.a) + abs(e.b - axis.b) < 0.5
