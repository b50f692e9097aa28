"""An edge-on band the image border cuts (plugins/surgapp_needle_ar/band_pose.py ``band_pose(image_size=)``, tracking's
band poses) against an independent ground truth: the ray-cast tube of tests/needle_ar/test_edge_on.py, its plane 86-88
degrees from facing the camera, placed so that the image's left or right border cuts its band (a third to a half of
the arc beyond it).  What the image shows is not the whole needle's silhouette: the tracker, with no track, must still
pose it as a band pose (``source`` "band", edge-on, never measured) whose stated covariance holds the truth within
3 sigma, and the band search must not charge the tube beyond the image as unexplained."""

from __future__ import annotations

import numpy as np
import pytest

from surgapp.vision.circle_pose import normal_angle
from surgapp_needle_ar.band_pose import TILT_BOUND, band_pose
from surgapp_needle_ar.segmentation import Thresholds, segment
from surgapp_needle_ar.tracking import NeedleTracker
from tests.needle_ar.test_band_fragment import CHI2_5_3SIGMA, _d2
from tests.needle_ar.test_edge_on import LENS, NEEDLE, RHO, SIZE, _image, _truth

# (tilt deg, spin deg, centre m, noise seed): the band horizontal, its right / left part beyond the border
CASES = [(88.0, 0.0, (0.036, 0.001, 0.045), 31), (86.0, 30.0, (-0.037, -0.002, 0.047), 32)]


@pytest.mark.parametrize("case", CASES)
def test_a_band_the_border_cuts_is_posed_within_its_stated_uncertainty(case):
    """No track: a band pose, edge-on, not measured, its truth within the stated 3 sigma (squared Mahalanobis
    distance, 5 dof, below 18.2); its normal (the band plane's) within the tilt an edge-on band may keep
    (``band_pose.TILT_BOUND``, 8.6 deg; measured 3.0 / 3.8 deg, the centre 3 / 15 mm off at d2 1.0 / 4.2: the depth
    is the weak direction, stated 6-7 mm)."""
    tilt, spin, center, noise = case
    T = _truth(tilt, spin, center)
    image = np.ascontiguousarray(_image(tilt, 3, spin, center, noise))
    seg = segment(image, Thresholds())
    x0, _, x1, _ = seg.box
    assert x0 <= 1 or x1 >= SIZE[0] - 2  # the case: the border cuts the band
    r = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds()).process(image, stamp=0.0)
    assert r.pose is not None and r.source == "band" and r.edge_on and not r.predicted, r.note
    assert normal_angle(r.pose.normal, T[:3, 2]) < TILT_BOUND
    assert _d2(r.pose, r.covariance, T) < CHI2_5_3SIGMA, r.note


def test_the_tube_beyond_the_border_is_not_charged():
    """The same band scored with and without the image's size: told of the border, the search explains the mask
    better (what runs on beyond the image is unseen, not off the mask) and its pose lies nearer the truth."""
    tilt, spin, center, noise = CASES[0]
    T = _truth(tilt, spin, center)
    seg = segment(np.ascontiguousarray(_image(tilt, 3, spin, center, noise)), Thresholds())
    cut = band_pose(seg.pixels, seg.box, LENS, NEEDLE, RHO, image_size=SIZE)
    blind = band_pose(seg.pixels, seg.box, LENS, NEEDLE, RHO)
    assert cut is not None and blind is not None  # (both posed: scores 0.078 / 0.093, 3.3 / 19.3 mm off)
    assert cut.score <= blind.score
    assert np.linalg.norm(cut.pose.center - T[:3, 3]) <= np.linalg.norm(blind.pose.center - T[:3, 3])
