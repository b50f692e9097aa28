"""A band that may be only a piece of the needle (plugins/surgapp_needle_ar/band_pose.py ``covered_end`` /
``widened``, tracking's band poses) against an independent ground truth: the ray-cast tube of
tests/needle_ar/test_edge_on.py, its plane 75 degrees from facing the camera (an ellipse, not a band), two thirds of
the arc hidden by a grey jaw drawn over it with OpenCV (colourless: neither tissue nor wire).  What is left is a
short thin piece, which the band search poses as a whole needle seen edge-on: ~25 mm / 15 deg off, beyond its own
stated 3 sigma.  The tracker must state such a band pose's covariance so that its truth lies within 3 sigma; a
whole edge-on band, its ends on tissue, keeps the band's own covariance."""

from __future__ import annotations

import math

import cv2
import numpy as np

from surgapp_needle_ar.band_pose import COVERED_SHARE, band_pose, covered_end
from surgapp_needle_ar.circle_params import CHI2_5_3SIGMA
from surgapp_needle_ar.segmentation import Thresholds, segment
from surgapp_needle_ar.tracking import NeedleTracker
from tests.needle_ar.test_band_pose import CASES, _errors
from tests.needle_ar.test_edge_on import K, LENS, NEEDLE, RADIUS, RHO, SIZE, _image, _truth

TILT, SPIN, CENTER, HIDDEN_DEG = 75.0, 90.0, (0.002, 0.001, 0.045), (70.0, 180.0)


def _jawed() -> tuple[np.ndarray, np.ndarray]:
    """The ray-cast image with the arc between ``HIDDEN_DEG`` painted over by a grey jaw (a 24 px stroke along
    it and the box round it, 6 px wider), and the needle's true pose."""
    T = _truth(TILT, SPIN, CENTER)
    image = _image(TILT, 3, SPIN, CENTER, 21).copy()
    phi = np.radians(np.linspace(*HIDDEN_DEG, 60))
    arc = np.column_stack([RADIUS * np.cos(phi), RADIUS * np.sin(phi), 0 * phi]) @ T[:3, :3].T + T[:3, 3]
    px = arc @ K.T
    q = np.round(px[:, :2] / px[:, 2:]).astype(np.int32)
    cv2.polylines(image, [q], False, (110, 110, 110), 24)
    x, y, w, h = cv2.boundingRect(q)
    cv2.rectangle(image, (x - 6, y - 6), (x + w + 6, y + h + 6), (110, 110, 110), -1)
    return np.ascontiguousarray(image), T


def _d2(pose, covariance, T) -> float:
    e5 = _errors(pose, covariance, T)[1]
    return float(e5 @ np.linalg.solve(covariance, e5))


def test_a_piece_of_the_needle_at_a_jaw_is_stated_within_its_truth():
    """The band search alone poses the piece beyond its stated 3 sigma (the case); the tracker (no track) reports
    it as a band pose whose stated covariance holds the truth within 3 sigma."""
    image, T = _jawed()
    seg = segment(image, Thresholds())
    assert covered_end(image, seg.pixels, LENS, Thresholds().s_min) >= COVERED_SHARE
    bp = band_pose(seg.pixels, seg.box, LENS, NEEDLE, RHO)
    assert bp is not None and _d2(bp.pose, bp.covariance, T) > CHI2_5_3SIGMA  # the fragment: posed far off
    assert np.linalg.norm(bp.pose.center - T[:3, 3]) > 0.01
    r = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds()).process(image, stamp=0.0)
    assert r.pose is not None and r.source == "band" and not r.predicted, r.note
    assert _d2(r.pose, r.covariance, T) < CHI2_5_3SIGMA, r.note


def test_a_whole_band_keeps_its_own_covariance():
    """A whole edge-on band (its ends on tissue) is no piece: the tracker states the band search's covariance."""
    tilt, spin, center, noise = CASES[0]
    image = np.ascontiguousarray(_image(tilt, 3, spin, center, noise))
    seg = segment(image, Thresholds())
    assert covered_end(image, seg.pixels, LENS, Thresholds().s_min) < COVERED_SHARE
    bp = band_pose(seg.pixels, seg.box, LENS, NEEDLE, RHO)
    r = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds()).process(image, stamp=0.0)
    assert r.source == "band" and np.allclose(r.covariance, bp.covariance), r.note
    assert math.isfinite(_d2(r.pose, r.covariance, _truth(tilt, spin, center)))
