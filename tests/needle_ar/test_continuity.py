"""Ours' temporal continuity: the pose track (the core's Kalman filter) predicts a moving needle, and a
candidate far from the prediction costs more than the one near it."""

import math

import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.vision.circle_pose import CirclePose, normal_angle
from surgapp_needle_ar.continuity import PoseTrack


def _pose(t: float) -> CirclePose:
    """A needle moving at 20 mm/s sideways and turning its normal at 60 deg/s (true, closed form)."""
    n = Rotation.from_rotvec([math.radians(60.0) * t, 0.0, 0.0]).apply([0.0, 0.3, -1.0])
    n /= np.linalg.norm(n)
    return CirclePose(np.array([0.02 * t, 0.0, 0.045]), n, 0.0085)


def test_prediction_follows_constant_motion():
    track = PoseTrack()
    for k in range(10):
        track.accept(_pose(k / 30), k / 30)
    pred = track.predict(10 / 30)
    truth = _pose(10 / 30)
    assert np.linalg.norm(pred.pose.center - truth.center) < 3e-4
    assert math.degrees(normal_angle(pred.pose.normal, truth.normal)) < 1.0
    # a standing-still guess (the last pose) is farther off than the prediction
    last = _pose(9 / 30)
    assert pred.cost(truth) < pred.cost(last)


def test_prediction_grows_uncertain_and_expires():
    track = PoseTrack(max_age_s=0.3)
    for k in range(5):
        track.accept(_pose(k / 30), k / 30)
    near, far = track.predict(5 / 30), track.predict(12 / 30)
    assert far.sigma_m > near.sigma_m and far.sigma_rad > near.sigma_rad
    assert track.predict(1.0) is None
    track.expire(1.0)
    assert not track.active


def test_the_other_circle_costs_more():
    """The mirrored candidate (normal reflected about the line of sight) is far outside the prediction's gate."""
    track = PoseTrack()
    for k in range(6):
        track.accept(_pose(k / 30), k / 30)
    pred = track.predict(6 / 30)
    truth = _pose(6 / 30)
    los = truth.center / np.linalg.norm(truth.center)
    mirrored = CirclePose(truth.center, 2 * (truth.normal @ los) * los - truth.normal, truth.radius)
    assert math.degrees(normal_angle(mirrored.normal, truth.normal)) > 20
    assert pred.cost(truth) < 2.0 < 25.0 < pred.cost(mirrored)
