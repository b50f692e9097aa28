"""``NeedleTracker.reset`` starts a new sequence: after it, a tracker that has followed another sequence makes of the
next one exactly what a fresh tracker makes of it (the window, both tracks, the chains, the learned wire widths, the
cut-arc state all forgotten).  The oracle is a fresh tracker on the same frames.  Frames: the synthetic needle
(OpenCV-drawn, ``tests.needle_ar.synthetic``); sequence A in the image's left half, whole arcs then cut arcs, so that
every piece of state is set; sequence B in the right half, whole arcs then a cut arc.  Also the state itself: every
attribute of the reset tracker equals a fresh one's but the frame's own scratch and the frame count (default stamps
run on, as the clock does), so that a field added to the tracker and forgotten in ``reset`` is named."""

import collections
import math

import cv2
import numpy as np

from surgapp.vision.calibration import CameraCalibration
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar.ellipse import Lens
from surgapp_needle_ar.segmentation import Thresholds
from surgapp_needle_ar.tracking import NeedleTracker
from tests.needle_ar.synthetic import DIST, K, SIZE, draw, needle_pose

LENS = Lens(CameraCalibration(K=K, dist=DIST, size=SIZE))
NEEDLE = dis.NeedleGeometry(0.0085, 0.001, math.pi)


def _sequence(x: float, tilt: float, whole: int, cut: int, seed: int, leave: int = 0) -> list[np.ndarray]:
    """``whole`` frames of the whole arc, ``cut`` of a 100-deg piece, then ``leave`` of the whole arc moving out
    across the image's left border 4 mm a frame; the needle at ``x`` m across, 45 mm away, turning 0.3 deg a frame."""
    frames = []
    for k in range(whole + cut + leave):
        out = max(0, k - whole - cut + 1)
        T = needle_pose([x - 0.004 * out, 0.002, 0.045], tilt + 0.3 * k, 60.0)
        frames.append(draw(T, arc_deg=100.0 if whole <= k < whole + cut else 180.0, seed=seed + k))
    return frames


def _run(tracker: NeedleTracker, frames: list[np.ndarray], start: int = 0) -> list[tuple]:
    """Per frame what the tracker reported: state, note, source, window and the pose's centre and normal (frames
    taken at 30 fps from frame ``start``)."""
    rows = []
    for k, image in enumerate(frames, start):
        r = tracker.process(image, stamp=k / 30)
        pose = (tuple(r.pose.center), tuple(r.pose.normal)) if r.pose is not None else None
        rows.append((r.state, r.note, r.source, tuple(r.window), pose))
    return rows


def test_a_reset_tracker_makes_of_a_new_sequence_what_a_fresh_one_makes():
    a = _sequence(-0.022, 20.0, whole=8, cut=4, seed=0, leave=8)
    b = _sequence(0.013, 35.0, whole=4, cut=2, seed=100)
    # B follows A at once (the clock runs on), so that A's tracks would still be fresh for B's first frames
    fresh = _run(NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds()), b, start=len(a))
    assert sum(row[4] is not None for row in fresh) >= 5  # the oracle itself tracks sequence B

    used = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    first = _run(used, a)
    assert sum(row[4] is not None for row in first) >= 10 and first[-1][3] != fresh[0][3]  # A left its own window
    used.reset()
    assert _run(used, b, start=len(a)) == fresh


PER_FRAME = {"image", "_scratch", "_edge_rms", "_frames"}  # this frame's scratch; the frame count (the clock runs on)
KALMAN = ("statePre", "statePost", "errorCovPre", "errorCovPost", "transitionMatrix", "processNoiseCov",
          "measurementMatrix", "measurementNoiseCov", "gain")


def _state(value: object) -> object:
    """``value`` as nested builtins, objects by their attributes (OpenCV's Kalman filter by its matrices), so that
    two trackers' states compare with ``==``."""
    if isinstance(value, np.ndarray):
        return value.shape, value.dtype.str, value.tobytes()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple, collections.deque)):
        return type(value).__name__, tuple(_state(v) for v in value)
    if isinstance(value, dict):
        return tuple((k, _state(v)) for k, v in value.items())
    if isinstance(value, cv2.KalmanFilter):
        return tuple(_state(getattr(value, name)) for name in KALMAN)
    return type(value).__name__, tuple((k, _state(v)) for k, v in sorted(vars(value).items()))


def test_a_reset_tracker_is_in_a_fresh_trackers_state():
    used = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    _run(used, _sequence(-0.022, 20.0, whole=8, cut=4, seed=0, leave=8))
    fresh = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    assert used._confirm or used._read is not None  # the border arcs at A's end left chain state to forget
    used.reset()
    names = (set(vars(used)) | set(vars(fresh))) - PER_FRAME
    kept = sorted(k for k in names if _state(getattr(used, k, None)) != _state(getattr(fresh, k, None)))
    assert kept == [], f"NeedleTracker.reset keeps {kept}"
