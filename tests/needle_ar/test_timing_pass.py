"""The run times a full-frame search every few frames on the primary tracker with ``update=False``; that pass must
leave the tracker's state as it was: the frames after it are tracked as without it (it had overwritten the last
border arc's readings, the next frame's starts: needle-sim seed 3's free motion 92.0 -> 88.6 % tracked among
visible with a pass every 10th frame)."""

import math

import numpy as np

from surgapp.vision.calibration import CameraCalibration
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar.ellipse import Lens
from surgapp_needle_ar.segmentation import Thresholds
from surgapp_needle_ar.tracking import NeedleTracker
from tests.needle_ar.synthetic import DIST, K, SIZE, draw, needle_pose

NEEDLE = dis.NeedleGeometry(0.0085, 0.001, math.pi)
LENS = Lens(CameraCalibration(K=K, dist=DIST, size=SIZE))


def _track(images, timing_pass: bool, fps: float) -> list:
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds(), fps=fps)
    out = []
    for k, image in enumerate(images):
        r = tracker.process(image, stamp=k / fps)
        if timing_pass:
            tracker.process(image, window=(0, 0, *SIZE), update=False, stamp=k / fps)
        out.append((r.state, r.note, None if r.pose is None else r.pose.center.tobytes()))
    return out


def test_a_full_frame_timing_pass_changes_no_result():
    """A needle cut by the image border drifting along it (the arcs read from the image alone, each frame's readings
    the next one's starts), tracked with and without a timing pass after every frame: the same states, notes and
    poses to the bit."""
    fps = 30.0
    images = [draw(needle_pose(np.array([0.0058 - 0.0002 * k, 0.0240, 0.0389]), 28.7, 124.6, 228.7 + 2 * k), seed=k)
              for k in range(8)]
    plain = _track(images, False, fps)
    assert sum(p is not None for _, _, p in plain) >= 3  # the border arcs are posed (after their confirmation)
    assert _track(images, True, fps) == plain
