"""A prediction's stated covariance is the track's at the time it was made: stepping the track afterwards (a pose
accepted, the filter predicting and correcting in place) does not change it.  Oracle: the same prediction from an
identical track that is never stepped."""

import math

import numpy as np

from surgapp.vision.circle_pose import CirclePose
from surgapp_needle_ar.continuity import PoseTrack

FPS = 30.0


def _pose(k: int) -> CirclePose:
    """A needle 45 mm away, drifting 1 mm and turning 2 deg a frame."""
    a = math.radians(2.0 * k)
    return CirclePose(np.array([1e-3 * k, 0.0, 0.045]), np.array([math.sin(a), 0.0, -math.cos(a)]), 0.0085)


def _fed(frames: int) -> PoseTrack:
    track = PoseTrack()
    for k in range(frames):
        track.accept(_pose(k), k / FPS)
    return track


def test_a_predictions_covariance_does_not_follow_the_track_on():
    stepped, kept = _fed(5), _fed(5)
    stamp = 6 / FPS
    pred, oracle = stepped.predict(stamp), kept.predict(stamp)
    stepped.accept(_pose(6), stamp)  # the frame's pose fed before the prediction's covariance is asked
    stepped.accept(_pose(7), 7 / FPS)
    assert np.array_equal(oracle.covariance, pred.covariance)
    assert pred.mahalanobis(_pose(6)) == oracle.mahalanobis(_pose(6))
