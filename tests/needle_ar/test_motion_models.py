"""The gate accepts a pose either motion model explains: the track's velocity (moving) or the needle stopped where it
was last seen (held).  A needle that moved 6 mm a frame and stops is where the held pose says, 6 mm from the moving
prediction (6 of its sigmas, beyond the gate): accepted at once, not lost for two frames until the tracks restart
(closed-form tracks and OpenCV-drawn images, independent of the simulator)."""

import math

import numpy as np

from surgapp.vision.calibration import CameraCalibration
from surgapp.vision.circle_pose import CirclePose, normal_angle
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar.continuity import TwoHypotheses
from surgapp_needle_ar.ellipse import Lens
from surgapp_needle_ar.segmentation import Thresholds
from surgapp_needle_ar.tracking import NeedleTracker
from tests.needle_ar.synthetic import DIST, K, SIZE, draw, needle_pose

NEEDLE = dis.NeedleGeometry(0.0085, 0.001, math.pi)
LENS = Lens(CameraCalibration(K=K, dist=DIST, size=SIZE))


def test_the_other_motion_model_of_a_prediction():
    """For a track moving at 0.18 m/s: the moving prediction's other model is the held pose and back."""
    hyp = TwoHypotheses()
    n = np.array([0.0, 0.3, -1.0]) / math.hypot(0.3, 1.0)
    for k in range(6):
        c = np.array([0.006 * k, 0.0, 0.045])
        hyp.update((CirclePose(c, n, 0.0085), CirclePose(c + [0, 0, 0.01], -n, 0.0085)), np.array([0.0, 5.0]), k / 30,
                   hyp.assign((CirclePose(c, n, 0.0085), CirclePose(c + [0, 0, 0.01], -n, 0.0085)), k / 30))
    moving, held = hyp.predict(8 / 30), hyp.predict(8 / 30, moving=False)
    assert not moving.held and held.held
    assert np.linalg.norm(moving.pose.center - held.pose.center) > 0.01  # three frames of 6 mm apart
    back = hyp.other_motion(moving, 8 / 30)
    assert back.held and np.array_equal(back.pose.center, held.pose.center)
    assert np.array_equal(hyp.other_motion(held, 8 / 30).pose.center, moving.pose.center)
    foreign = CirclePose(np.array([0.0, 0.02, 0.05]), n, 0.0085)
    assert hyp.other_motion(type(moving)(foreign, 1e-3, 0.05, 0.1), 8 / 30) is None


def test_the_other_motion_of_a_moved_prediction():
    """A track's prediction moved elsewhere (a prior shifted across its line of sight, its sigma widened:
    ``dataclasses.replace``) is still that track's: its other model is found by the track it came from (review 15 M1:
    found by comparing predicted centres, it was None), and a prediction of the second track maps to that one."""
    import dataclasses
    hyp = TwoHypotheses()
    n = np.array([0.0, 0.3, -1.0]) / math.hypot(0.3, 1.0)
    for k in range(6):
        c = np.array([0.006 * k, 0.0, 0.045])
        poses = (CirclePose(c, n, 0.0085), CirclePose(c + [0, 0, 0.01], -n, 0.0085))
        hyp.update(poses, np.array([0.0, 5.0]), k / 30, hyp.assign(poses, k / 30))
    for track in (0, 1):
        moving = hyp.tracks[track].predict(8 / 30)
        held = hyp.tracks[track].predict(8 / 30, moving=False)
        shifted = dataclasses.replace(moving, pose=dataclasses.replace(moving.pose, center=moving.pose.center + 1e-3),
                                      sigma_m=2 * moving.sigma_m)
        back = hyp.other_motion(shifted, 8 / 30)
        assert back is not None and back.held and np.array_equal(back.pose.center, held.pose.center)
        assert np.array_equal(hyp.other_motion(held, 8 / 30).pose.center, moving.pose.center)


def test_a_needle_that_stops_is_not_gated():
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    xs = [-0.018 + 0.006 * k for k in range(6)] + [0.012] * 4  # 6 mm a frame (180 mm/s), then still
    results = []
    for k, x in enumerate(xs):
        T = needle_pose(np.array([x, 0.002, 0.045]), 30, 40)
        r = tracker.process(draw(T, seed=k), stamp=k / 30)
        results.append((r, T))
    for r, T in results:
        assert r.pose is not None and not r.predicted, r.note
        assert np.linalg.norm(r.pose.center - T[:3, 3]) < 1e-3
        assert math.degrees(normal_angle(r.pose.normal, T[:3, 2])) < 5.0
