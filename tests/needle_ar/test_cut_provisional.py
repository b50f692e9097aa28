"""A track started by a cut arc with no track (one piece, the tissue hiding the rest) is provisional: the needle's own
ends, once the tissue uncovers them as a second piece, are still asked and confirmed over frames as with no track
(``NeedleTracker._provisional``), and the window searches the whole frame so that piece is seen.  Before, such a
track leaned its cut arcs on the held pose until a whole arc fed it: the window round the first piece left the second
out ("arc too long, not posed") and the held pose drifted as the needle turned (needle-sim seed 47's suturing).
Against the simulator's truth: the sim's needle held with its middle under the sim's organ surface (as in
``test_cut_ends``), first turned 60 deg in its plane (one piece: its tip and where the tissue cuts it), then turned
back at 4 deg a frame (120 deg/s) while the camera's view turns 0.6 deg a frame (18 deg/s, within needle-sim's 21.5):
the tail's piece comes out beside the tip's."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from surgapp.vision.circle_pose import CirclePose, normal_angle
from surgapp_needle_ar.band_pose import offset
from surgapp_needle_ar.evaluation import CHI2_5_3SIGMA
from surgapp_needle_ar.segmentation import Thresholds
from surgapp_needle_ar.tracking import NeedleTracker
from tests.needle_ar.test_cut_ends import LENS, NEEDLE, SIZE, _frame, world  # noqa: F401 (the fixture)

HEIGHT, HOLD, TURN, STILL = 0.0075, 6, 15, 5  # the needle's centre height; frames held, turning back, still


def _pose(k: int) -> tuple[float, float]:
    """Frame ``k``'s turn of the needle in its plane and the camera's elevation (deg)."""
    turn = 60.0 - 4.0 * min(max(k - HOLD + 1, 0), TURN)
    return turn, 45.0 - 0.6 * max(k - HOLD + 1, 0)


def test_a_track_a_cut_arc_started_yields_to_the_needle_s_ends(world):
    """From the first pose on every frame is posed, within 1.5 mm / 8 deg of the truth (0.0-1.5 mm, 0.2-5.7 deg);
    the last five (both pieces seen) are measured from the ends with the truth within their stated 3 sigma.  Before:
    three frames "arc too long, not posed", one 2.8 mm / 13 deg off, the last ones leaning on the held pose."""
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    out = []
    for k in range(HOLD + TURN + STILL):
        img, T = _frame(world, k, HEIGHT, *_pose(k))
        out.append((tracker.process(img, stamp=k / 30), T))
    first = next(k for k, (r, _) in enumerate(out) if r.pose is not None)
    assert first < HOLD and out[first][0].note == "cut arc, on its edges", [r.note for r, _ in out]
    for k, (r, T) in enumerate(out[first:], first):
        assert r.pose is not None, (k, r.note)
        assert np.linalg.norm(r.pose.center - T[:3, 3]) < 0.0015, (k, r.pose.center - T[:3, 3])
        assert math.degrees(normal_angle(r.pose.normal, T[:3, 2])) < 8.0, k
    for k, (r, T) in enumerate(out[-STILL:], len(out) - STILL):
        assert r.note == "cut arc, from its ends" and not r.predicted and r.covariance is not None, (k, r.note)
        e = offset(SimpleNamespace(pose=r.pose), CirclePose(T[:3, 3], T[:3, 2], 0.0))
        assert float(e @ np.linalg.solve(r.covariance, e)) < CHI2_5_3SIGMA, k
