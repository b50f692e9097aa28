"""A needle whose wire the tissue cuts to 100-120 deg of its arc, with no track yet (a suturing sequence's start):
both circles' edge fits tie frame after frame, and the arc's readings from the image alone, confirmed over frames by
the chains as a border arc's, decide (``tracking.NeedleTracker._border_poses``; until session 18 the two circles' image
costs followed over frames decided them); shorter arcs stay
unposed (synthetic images drawn by OpenCV's projection, independent of the tracker's model)."""

import math

import numpy as np

from surgapp.vision.calibration import CameraCalibration
from surgapp.vision.circle_pose import normal_angle
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar.ellipse import Lens
from surgapp_needle_ar.segmentation import Thresholds
from surgapp_needle_ar.tracking import NeedleTracker
from tests.needle_ar.synthetic import DIST, K, SIZE, draw, needle_pose


def _cut_arcs(arc_deg, tilt, spin, z, frames=8):
    """A needle whose wire shows only ``arc_deg`` of its 180 deg (the tissue hides the rest; not at the border),
    no track yet: the tracker's results and the truths (synthetic images drawn by OpenCV's projection)."""
    tracker = NeedleTracker("ours", Lens(CameraCalibration(K=K, dist=DIST, size=SIZE)), SIZE,
                            dis.NeedleGeometry(0.0085, 0.001, math.pi), Thresholds())
    out = []
    for k in range(frames):
        T = needle_pose(np.array([0.002, 0.001 + 0.0001 * k, z]), tilt, 20.0, spin + 0.5 * k)
        out.append((tracker.process(draw(T, arc_deg=arc_deg, seed=k), stamp=k / 30), T))
    return out


def test_a_cut_arc_with_no_track_whose_circles_both_fit_is_posed_once_its_costs_decide():
    """100 and 120 deg of the arc at 45 / 58 mm, whose two circles' edge fits tie frame after frame (no pose at all
    before): measured poses after a few frames, the normal within 6 deg, the centre within 1 mm across the line of
    sight and along it nearer by at most 10 % of the distance (OpenCV's antialiased wire is 3-7 % wider than the 1 mm
    the width is fixed at, so the pose comes nearer: 2.0-4.6 mm here; never farther)."""
    for arc, tilt, z in ((100.0, 40.0, 0.045), (120.0, 60.0, 0.058)):
        out = _cut_arcs(arc, tilt, 270.0, z)
        posed = [(r, T) for r, T in out if r.pose is not None]
        assert len(posed) >= 3, [r.note for r, _ in out]
        assert not posed[0][0].predicted and "on its edges" in posed[0][0].note, posed[0][0].note
        for r, T in posed:
            assert math.degrees(normal_angle(r.pose.normal, T[:3, 2])) < 6.0, r.note
            d = r.pose.center - T[:3, 3]
            ray = T[:3, 3] / np.linalg.norm(T[:3, 3])
            assert np.linalg.norm(d - (d @ ray) * ray) < 0.001, r.note
            assert -0.1 * T[2, 3] < d @ ray < 0.0, r.note


def test_a_cut_arc_shorter_than_half_the_needle_stays_unposed():
    """70 deg of the arc (both circles' edge fits went 12-60 deg off on such arcs in needle-sim): no pose."""
    for tilt, spin in ((40.0, 270.0), (60.0, 90.0)):
        assert all(r.pose is None for r, _ in _cut_arcs(70.0, tilt, spin, 0.05)), "posed"
