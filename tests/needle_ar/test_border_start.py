"""A needle the image border cuts, with no track yet: posed on the wire's edges (the width fixes the depth the
short arc's ellipse leaves open) once consecutive frames agree, and then counted as measured, not predicted
(synthetic images drawn by OpenCV's projection, independent of the simulator)."""

import math
from types import SimpleNamespace

import numpy as np

from surgapp.vision.calibration import CameraCalibration
from surgapp.vision.circle_pose import normal_angle
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar.ellipse import Lens
from surgapp_needle_ar.evaluation import Evaluation
from surgapp_needle_ar.segmentation import Thresholds
from surgapp_needle_ar.tracking import CONFIRM_FRAMES, NeedleTracker
from tests.needle_ar.synthetic import DIST, K, SIZE, draw, needle_pose

NEEDLE = dis.NeedleGeometry(0.0085, 0.001, math.pi)
LENS = Lens(CameraCalibration(K=K, dist=DIST, size=SIZE))


def _run(centres, tilt=35.0, axis=0.0, spin=270.0):
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    ev = Evaluation()
    out = []
    for k, c in enumerate(centres):
        T = needle_pose(np.asarray(c), tilt, axis, spin)
        r = tracker.process(draw(T, seed=k), stamp=k / 30)
        ev.add(sequence="s", frame=k, stamp=k / 30, method="ours", result=r,
               truth=SimpleNamespace(T_cam_needle=T, visible_fraction=1.0))
        out.append((r, T))
    return out, ev


def test_a_border_cut_needle_is_posed_on_its_edges_after_consecutive_frames_agree():
    """A third of the needle beyond the top border (an arc of ~125 deg seen), drifting slowly: the first frames
    wait, then measured poses within 1 mm / 10 deg of the truth whose note says how they were found; none
    leans on a prediction."""
    centres = [(0.0, -0.028 + 0.0002 * k, 0.033) for k in range(7)]
    out, ev = _run(centres)
    notes = [r.note for r, _ in out]
    assert all(r.pose is None for r, _ in out[:CONFIRM_FRAMES - 1]), notes
    posed = [(r, T) for r, T in out if r.pose is not None]
    assert len(posed) >= len(out) - CONFIRM_FRAMES + 1, notes
    for r, T in posed:
        assert not r.predicted and "border" in r.note and "edges" in r.note, r.note
        assert 1e3 * np.linalg.norm(r.pose.center - T[:3, 3]) < 1.0
        assert math.degrees(normal_angle(r.pose.normal, T[:3, 2])) < 10.0
    assert ev.tracking("ours", "s")["measured_visible_pct"] == ev.tracking("ours", "s")["tracked_visible_pct"]


def test_a_border_cut_needle_that_jumps_is_not_confirmed():
    """The same needle jumping 4 mm to and fro between frames (what wrong readings look like): no two decided
    frames in a row agree, so no track starts from them."""
    centres = [(0.004 if k % 2 else 0.0, -0.028, 0.033) for k in range(6)]
    out, _ = _run(centres)
    assert all(r.pose is None for r, _ in out), [r.note for r, _ in out]
