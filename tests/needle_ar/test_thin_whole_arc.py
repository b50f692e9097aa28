"""Ours, a whole arc whose ellipse is thin (b/a 0.19-0.28, the plane 79-83 deg from face-on): its centre line folds
where the two legs of the band come within a wire's width of each other (the band's turn), the ellipse through it
is biased and the closed-form circles sit 1-4 mm off in depth here (6-29 mm in needle-sim, where the gripper cuts the
band too).  Both circles refined on the wire's two edges with the learned width, the edges choosing the branch, put
it within 0.6 mm.  OpenCV-drawn images (``synthetic.draw``, the oracle) with known pose at 40 mm; the width learned
first on ordinary whole arcs at the same distance, as the tracker does (the drawn wire is 3-7 % wider than 1 mm)."""

import copy
import math

import numpy as np

from surgapp.vision.calibration import CameraCalibration
from surgapp.vision.circle_pose import normal_angle
from surgapp_needle_ar.disambiguation import NeedleGeometry
from surgapp_needle_ar.ellipse import Lens
from surgapp_needle_ar.segmentation import Thresholds
from surgapp_needle_ar.tracking import NeedleTracker
from tests.needle_ar.synthetic import DIST, K, SIZE, draw, needle_pose

NEEDLE = NeedleGeometry(0.0085, 0.001, math.pi)
LENS = Lens(CameraCalibration(K=K, dist=DIST, size=SIZE))
CENTRE = (0.003, -0.002)
# (tilt deg, spin deg): spin 90 puts the band's fold in the arc's middle, and 83 deg at spin 0 folds it over the
# needle's end: arcs too long, the band's case, not a whole arc's
CASES = [(79, 0), (79, 180), (79, 270), (81, 0), (81, 180), (81, 270), (83, 180), (83, 270)]


def _learned(z: float) -> NeedleTracker:
    """A tracker that has seen six ordinary whole arcs (35-45 deg) at depth ``z``: its wire width is learned."""
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    for k in range(6):
        tracker.process(draw(needle_pose([*CENTRE, z], 35 + 2 * k, 20), seed=k), stamp=k / 30)
    return tracker


def test_thin_whole_arcs_are_measured_on_their_edges():
    errors, z = [], 0.04
    learned = _learned(z)
    for tilt, spin in CASES:
        T = needle_pose([*CENTRE, z], tilt, 20, spin)
        tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
        tracker.wire_width = copy.deepcopy(learned.wire_width)
        r = tracker.process(draw(T, seed=9), stamp=0.0)  # no track: the image alone decides
        e = r.fit.ellipse
        assert 0.15 < e.b / e.a < 0.3
        assert r.pose is not None and not r.predicted and r.note == "", (tilt, spin, z, r.note)
        errors.append((1e3 * np.linalg.norm(r.pose.center - T[:3, 3]),
                       math.degrees(normal_angle(r.pose.normal, T[:3, 2]))))
    c, n = np.array(errors).T
    # before (the closed form, refined on its edges with the width free): median 0.92 mm, 0.31-1.29; now 0.34, 0.08-0.61
    assert np.median(c) < 0.45 and c.max() < 1.0, c
    assert n.max() < 2.5, n
