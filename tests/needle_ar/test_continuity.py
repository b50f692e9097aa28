"""Ours' temporal continuity: the pose track (the core's Kalman filter) predicts a moving needle, and a
candidate far from the prediction costs more than the one near it."""

import math

import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.vision.circle_pose import CirclePose, normal_angle
from surgapp_needle_ar.continuity import PoseTrack, TwoHypotheses


def _pose(t: float) -> CirclePose:
    """A needle moving at 20 mm/s sideways and turning its normal at 60 deg/s (true, closed form)."""
    n = Rotation.from_rotvec([math.radians(60.0) * t, 0.0, 0.0]).apply([0.0, 0.3, -1.0])
    n /= np.linalg.norm(n)
    return CirclePose(np.array([0.02 * t, 0.0, 0.045]), n, 0.0085)


def _track(frames: int, **kw) -> PoseTrack:
    """A track fed the true poses of the first ``frames`` frames at 30 fps."""
    track = PoseTrack(**kw)
    for k in range(frames):
        track.accept(_pose(k / 30), k / 30)
    return track


def _mirrored(p: CirclePose) -> CirclePose:
    """The other circle of the same image, near enough: the normal reflected about the line of sight."""
    los = p.center / np.linalg.norm(p.center)
    return CirclePose(p.center, 2 * (p.normal @ los) * los - p.normal, p.radius)


def test_prediction_follows_constant_motion():
    track = _track(10)
    pred = track.predict(10 / 30)
    truth = _pose(10 / 30)
    assert np.linalg.norm(pred.pose.center - truth.center) < 3e-4
    assert math.degrees(normal_angle(pred.pose.normal, truth.normal)) < 1.0
    # a standing-still guess (the last pose) is farther off than the prediction
    last = _pose(9 / 30)
    assert pred.cost(truth) < pred.cost(last)


def test_prediction_grows_uncertain_and_expires():
    track = _track(5, max_age_s=0.3)
    near, far = track.predict(5 / 30), track.predict(12 / 30)
    assert far.sigma_m > near.sigma_m and far.sigma_rad > near.sigma_rad
    assert track.predict(1.0) is None
    track.expire(1.0)
    assert not track.active


def test_the_other_circle_costs_more():
    """The mirrored candidate (normal reflected about the line of sight) is far outside the prediction's gate."""
    pred = _track(6).predict(6 / 30)
    truth = _pose(6 / 30)
    mirrored = _mirrored(truth)
    assert math.degrees(normal_angle(mirrored.normal, truth.normal)) > 20
    assert pred.cost(truth) < 2.0 < 25.0 < pred.cost(mirrored)


def test_two_hypotheses_overturn_a_wrong_first_reading():
    """The image favours the wrong circle in the first 3 frames, then the right one: the accumulated evidence
    hands the answer to the true track, which kept following the truth (candidates come in either order)."""
    hyp = TwoHypotheses()
    picks = []
    for k in range(20):
        t = k / 30
        true, other = _pose(t), _mirrored(_pose(t))
        poses = (true, other) if k % 2 else (other, true)
        right = 0 if k % 2 else 1
        image = np.zeros(2)
        image[right if k < 3 else 1 - right] = 4.0
        assignment = hyp.assign(poses, t)
        hyp.update(poses, image, t, assignment)
        best = hyp.best
        picks.append(poses[(assignment or (0, 1))[best]] is true)
    assert not picks[0] and all(picks[-10:])
