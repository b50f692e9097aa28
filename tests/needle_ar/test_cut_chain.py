"""A cut arc leaning on the held pose is fitted with a prior whose normal is the held pose's and the last cut arc's
product of Gaussians (``NeedleTracker._chained``: each as uncertain as a fed pose plus the turn the needle's motion
allows since), not the held pose's normal at the capped 6-deg sigma, which goes stale as the needle turns through the
tissue and pulled the cut arcs' normals with it.  Truth: the synthetic needle (OpenCV-drawn,
``tests.needle_ar.synthetic``) 58 mm away, 12 deg from face-on: whole arcs, then 100-deg pieces for 40 frames (1.3 s)
while the plane turns 0.3 deg a frame (9 deg/s: needle-sim's suturing wobble turns the normal up to 6 deg x 2 pi x
|(0.21, 0.17) Hz| = 10.2 deg/s), so the held pose ends 12 deg off."""

import math

import numpy as np

from surgapp.vision.calibration import CameraCalibration
from surgapp.vision.circle_pose import normal_angle
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar.ellipse import Lens
from surgapp_needle_ar.segmentation import Thresholds
from surgapp_needle_ar.tracking import NeedleTracker
from tests.needle_ar.synthetic import DIST, K, SIZE, draw, needle_pose

LENS = Lens(CameraCalibration(K=K, dist=DIST, size=SIZE))
NEEDLE = dis.NeedleGeometry(0.0085, 0.001, math.pi)
WHOLE, CUT, TURN_DEG = 8, 40, 0.3  # frames of whole arcs, of cut arcs; the plane's turn a cut frame


def _truth(k: int) -> np.ndarray:
    """The needle's pose at frame ``k``: 12 deg from face-on, turning ``TURN_DEG`` a frame once the arc is cut."""
    return needle_pose([0.004, -0.006, 0.058], 12.0 + TURN_DEG * max(0, k - WHOLE), 120.0)


def _image(k: int) -> np.ndarray:
    """Frame ``k``: the whole arc, then its middle 100 deg (the rest under the tissue)."""
    return draw(_truth(k), arc_deg=180.0 if k < WHOLE else 100.0, seed=k)


def test_cut_arcs_follow_the_turning_needle_not_the_stale_held_pose():
    """Every cut frame is posed leaning on the track within 2.5 deg / 1 mm of the truth (0.1-1.7 deg, 0.02-0.68 mm),
    the last 20 at medians within 1.5 deg / 0.4 mm (1.1 deg, 0.30 mm), though the held pose is 6-12 deg off by then.
    Before, the held pose's prior pulled them: 2.0-3.5 deg off over the last 20 (median 2.6 deg, 0.47 mm)."""
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    out = [tracker.process(_image(k), stamp=k / 30) for k in range(WHOLE + CUT)]
    assert out[WHOLE - 1].pose is not None and out[WHOLE - 1].note == ""
    centres, normals = [], []
    for k in range(WHOLE, WHOLE + CUT):
        r, T = out[k], _truth(k)
        assert r.pose is not None and r.note == "cut arc" and r.predicted, (k, r.note)
        centres.append(float(np.linalg.norm(r.pose.center - T[:3, 3])))
        normals.append(math.degrees(normal_angle(r.pose.normal, T[:3, 2])))
        assert centres[-1] < 0.001 and normals[-1] < 2.5, (k, centres[-1], normals[-1])
    assert float(np.median(normals[-20:])) < 1.5, normals[-20:]
    assert float(np.median(centres[-20:])) < 0.0004, centres[-20:]
