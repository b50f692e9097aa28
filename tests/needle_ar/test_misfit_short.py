"""A short arc misfitted as a small ellipse (its span in eccentric anomaly looks whole, both closed-form circles far
beyond the working range) right after a cut arc the track posed is the same cut arc: posed from the track as its
neighbours are, not refused as "outside the working range" (needle-sim's suturing: such frames between cut arcs the
track posed).  Truth: the synthetic needle (OpenCV-drawn, ``tests.needle_ar.synthetic``) held still 58 mm away, tilted
60 deg; whole arcs, then 100-deg pieces of it, then a 60-deg piece whose centre-line ellipse is misfitted."""

import math

import numpy as np
import pytest

from surgapp.vision.calibration import CameraCalibration
from surgapp.vision.circle_pose import circle_poses, normal_angle
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar.ellipse import Lens, fit_centre_line
from surgapp_needle_ar.segmentation import Thresholds, segment
from surgapp_needle_ar.tracking import NeedleTracker
from tests.needle_ar.synthetic import DIST, K, SIZE, draw, needle_pose

LENS = Lens(CameraCalibration(K=K, dist=DIST, size=SIZE))
NEEDLE = dis.NeedleGeometry(0.0085, 0.001, math.pi)
T = needle_pose([0.0, 0.0, 0.058], 60.0, 0.0)
MISFIT = 60.0  # deg of the needle's arc seen


def _run(arcs: list[float]):
    """The tracker's results over frames showing ``arcs`` (deg of the needle, seeded noise per frame)."""
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    return tracker, [tracker.process(draw(T, arc_deg=a, seed=k), stamp=k / 30) for k, a in enumerate(arcs)]


def test_the_misfit_is_far_beyond_the_working_range():
    """The premise: the 60-deg piece's closed-form circles both lie beyond the working range (~260 mm, the truth
    58 mm) while its span looks whole (> 160 deg of eccentric anomaly)."""
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    fit = fit_centre_line(LENS, segment(draw(T, arc_deg=MISFIT, seed=10), Thresholds(), (0, 0, *SIZE)).pixels)
    depths = [p.center[2] for p in circle_poses(fit.ellipse, K, NEEDLE.radius)]
    assert min(depths) > tracker.depth_range[1], depths
    assert math.degrees(fit.span_rad) > 160.0


def test_a_misfit_after_a_held_cut_arc_is_posed_from_the_track():
    """After a 100-deg cut arc the track posed, the misfitted piece is a cut arc too: posed within 1 mm / 2 deg of the
    truth (0.52 mm / 0.6 deg); before, it was refused as outside the working range.  (The needle holds still here, so
    this is the track's held pose as much as the image's: see the moving case below.)"""
    _, out = _run([180.0] * 6 + [110.0, 100.0, MISFIT, 100.0, MISFIT])
    assert out[-2].note == "cut arc" and out[-2].pose is not None
    r = out[-1]
    assert r.note == "cut arc" and r.pose is not None, r.note
    assert np.linalg.norm(r.pose.center - T[:3, 3]) < 0.001
    assert math.degrees(normal_angle(r.pose.normal, T[:3, 2])) < 2.0


def test_not_right_after_a_whole_arc():
    """Right after whole arcs (no cut arc held) the same piece is refused as before: the rule asks for the cut arc
    the track posed the frame before."""
    _, out = _run([180.0] * 6 + [MISFIT])
    assert out[-1].pose is None and out[-1].note == "outside the working range", out[-1].note


@pytest.mark.xfail(strict=True, reason="found in session 18 (review17 L3), not fixed: the misfit's pose is gated out")
def test_a_misfit_of_a_moving_needle_is_posed_from_the_track():
    """The same frames with the needle drifting 0.2 mm a frame sideways (6 mm/s) up to frame 10's pose (the misfitted
    piece's image unchanged): the track's held pose (the last whole arc's, frame 5) lies 1.0 mm behind it; the cut arcs
    6-9 are posed (0.1-0.5 mm), the misfit at 10 is refused by the gate ("gate"), so the rule holds only while the
    needle is nearly still."""
    def truth(k: int) -> np.ndarray:
        return needle_pose([0.0002 * (k - 10), 0.0, 0.058], 60.0, 0.0)

    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    arcs = [180.0] * 6 + [110.0, 100.0, MISFIT, 100.0, MISFIT]
    out = [tracker.process(draw(truth(k), arc_deg=a, seed=k), stamp=k / 30) for k, a in enumerate(arcs)]
    assert all(r.note == "cut arc" and r.pose is not None for r in out[6:10]), [r.note for r in out[6:10]]
    r = out[-1]
    assert r.note == "cut arc" and r.pose is not None, r.note
    assert np.linalg.norm(r.pose.center - T[:3, 3]) < 0.001
