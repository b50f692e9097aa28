"""A track that has gone stale (no pose for longer than ``tracking.STALE_S``) no longer decides the circle
ambiguity by continuity: the next whole arc restarts both tracks from the image's choice (needle-sim seed 11
restarted on the wrong circle after a second without a pose).  On a ray-cast needle (tests/needle_ar/
test_edge_on.py's image), a frame 1/30 s after the last one is chosen by continuity, one after a longer gap
by the image, with the evidence reset to that frame's image costs."""

from __future__ import annotations

import numpy as np

from surgapp_needle_ar.segmentation import Thresholds
from surgapp_needle_ar.tracking import STALE_S, NeedleTracker
from tests.needle_ar.test_edge_on import LENS, NEEDLE, SIZE, _image, _truth


def test_a_stale_track_restarts_from_the_image():
    image = np.ascontiguousarray(_image(60.0))
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    reasons = [tracker.process(image, stamp=k / 30).choice.reason for k in range(4)]
    assert reasons[0] == "image" and reasons[1:] == ["continuity"] * 3
    late = 3 / 30 + STALE_S + 0.1
    r = tracker.process(image, stamp=late)
    assert r.choice.reason == "image" and r.pose is not None
    assert np.allclose(tracker.hypotheses.evidence, r.choice.costs)  # the evidence is this frame's alone
    T = _truth(60.0)
    assert np.linalg.norm(r.pose.center - T[:3, 3]) < 1e-3
    # just inside the limit, continuity still decides
    r = tracker.process(image, stamp=late + STALE_S - 0.1)
    assert r.choice.reason == "continuity"
