"""An edge-on band whose plane keeps a few degrees of tilt from the band plane (plugins/surgapp_needle_ar/band_pose.py,
the full search's ``TILTS`` starts) against an independent ground truth: the ray-cast tube of
tests/needle_ar/test_edge_on.py, its plane 83-84 degrees from facing the camera and its arc turned 120 / 240 degrees
about its normal, so that the arc's two legs lie apart in the image (its ellipse's axis ratio 0.10-0.12).  Fitted to
the band's profile alone the starts' tilts stay near the band plane (the profile's targets between the legs), and the
search ended 3-5.5 mm / 2-16 deg off on a circle explaining the mask worse than the truth; started also at the tilts an
edge-on needle may keep, it must find the circle within 1 mm / 1 deg, its truth within the stated 3 sigma."""

from __future__ import annotations

import numpy as np
import pytest

from surgapp.vision.circle_pose import normal_angle
from surgapp_needle_ar.band_pose import band_pose
from surgapp_needle_ar.segmentation import Thresholds, segment
from tests.needle_ar.test_band_fragment import CHI2_5_3SIGMA, _d2
from tests.needle_ar.test_edge_on import LENS, NEEDLE, RHO, _image, _truth

CENTER = (0.002, 0.001, 0.045)
CASES = [(83.0, 120.0, 7), (83.0, 240.0, 7), (84.0, 120.0, 7), (84.0, 240.0, 7)]  # tilt deg, spin deg, noise seed


@pytest.mark.parametrize("case", CASES)
def test_a_band_with_its_legs_apart_is_posed_at_its_tilt(case):
    """The band pose lies within 1 mm and 1 deg of the truth (measured 0.13-0.34 mm / 0.1-0.6 deg; before the
    tilted starts 3.1-5.5 mm / 1.7-16 deg), its truth within the stated 3 sigma."""
    tilt, spin, noise = case
    T = _truth(tilt, spin, CENTER)
    seg = segment(np.ascontiguousarray(_image(tilt, 3, spin, CENTER, noise)), Thresholds())
    bp = band_pose(seg.pixels, seg.box, LENS, NEEDLE, RHO)
    assert bp is not None
    assert np.linalg.norm(bp.pose.center - T[:3, 3]) < 1e-3
    assert np.degrees(normal_angle(bp.pose.normal, T[:3, 2])) < 1.0
    assert _d2(bp.pose, bp.covariance, T) < CHI2_5_3SIGMA
