"""A cut arc leaning on the track is fitted on the wire's edges with the wire's width fixed, and with it fixed the width
sets the arc's depth (1 % of width: 0.58 mm at 58 mm), so that width is learned from the whole arcs seen over the
needle's arc less ``EDGE_SHORT`` only, all of them since the sequence began (``tracking._cut_width``).  A shorter whole
arc (the needle entering the tissue) fits its width and depth together, traded: in needle-sim's suturing such arcs'
widths were 1-3 % low, and the cut arcs after them, fitted with the median of the last 15 whole arcs, 0.7-1.5 mm too
near.  Truth: the synthetic needle (OpenCV-drawn, ``tests.needle_ar.synthetic``) 58 mm away, 12 deg from face-on and
turning 0.2 deg a frame: whole arcs, then 158-deg arcs drawn with a 0.95 mm wire (standing for the shortened arcs'
low widths), then 100-deg pieces of the 1 mm wire."""

import math

import numpy as np

from surgapp.vision.calibration import CameraCalibration
from surgapp.vision.circle_pose import normal_angle
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar.ellipse import Lens
from surgapp_needle_ar.segmentation import Thresholds
from surgapp_needle_ar.tracking import EDGE_SHORT, SHORT_ARC, NeedleTracker
from tests.needle_ar.synthetic import DIST, K, SIZE, draw, needle_pose

LENS = Lens(CameraCalibration(K=K, dist=DIST, size=SIZE))
NEEDLE = dis.NeedleGeometry(0.0085, 0.001, math.pi)
WHOLE, SHORT, CUT = 8, 16, 5  # frames of whole arcs, of shortened whole arcs (a narrower wire), of cut arcs


def _truth(k: int) -> np.ndarray:
    """The needle's pose at frame ``k``: 12 deg from face-on, turning 0.2 deg a frame."""
    return needle_pose([0.004, -0.006, 0.058], 12.0 + 0.2 * k, 120.0)


def _image(k: int) -> np.ndarray:
    """Frame ``k``: the whole arc, then the shortened one with the narrower wire, then the cut arc."""
    if k < WHOLE:
        return draw(_truth(k), arc_deg=180.0, seed=k)
    if k < WHOLE + SHORT:
        return draw(_truth(k), arc_deg=158.0, wire=0.00095, seed=k)
    return draw(_truth(k), arc_deg=100.0, seed=k)


def test_cut_arcs_are_fitted_with_the_long_whole_arcs_width():
    """The shortened arcs are whole arcs (seen over at least the needle's arc - ``SHORT_ARC``) shorter than the
    needle's arc - ``EDGE_SHORT``, so they teach the tracker's width but not the cut arcs'; every cut frame is posed
    within 0.6 mm / 2 deg of the truth (0.08-0.42 mm, 0.1-1.3 deg).  Before, the cut arcs were fitted with the
    shortened arcs' width (the median of the last 15 whole arcs, 4 % low): 1.0-2.5 mm too near."""
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    out = [tracker.process(_image(k), stamp=k / 30) for k in range(WHOLE + SHORT + CUT)]
    for k in range(WHOLE, WHOLE + SHORT):
        r = out[k]
        assert r.pose is not None and r.note == "", (k, r.note)
        assert NEEDLE.arc - SHORT_ARC <= r.fit.span_rad < NEEDLE.arc - EDGE_SHORT, (k, math.degrees(r.fit.span_rad))
    assert tracker.wire_width.value < 0.98 * tracker.cut_width.value  # the shortened arcs' width is the tracker's
    for k in range(WHOLE + SHORT, WHOLE + SHORT + CUT):
        r, T = out[k], _truth(k)
        assert r.pose is not None and r.note == "cut arc", (k, r.note)
        assert np.linalg.norm(r.pose.center - T[:3, 3]) < 0.0006, (k, r.pose.center - T[:3, 3])
        assert math.degrees(normal_angle(r.pose.normal, T[:3, 2])) < 2.0, k
