"""Ours' two hypotheses through a face-on pass (``TwoHypotheses.prior_evidence``): where the two circles of the closed
form meet, which track leaves on the needle's branch is nearly the pairing's coin toss, so the evidence a track
gathered before the pass must not carry it along the other branch (each track's evidence mixed with the other's by the
chance of a swapped pairing; needle-sim seeds 79 / 109 / 43 free: the leading track left on the wrong branch and
stayed 20-43 deg off for 1-13 frames until the image overturned its lead).  Ground truth: a circle
turning through face-on at a constant rate, its two candidates the closed form (``circle_poses``) of its projected
conic with the measured normal's noise; the image cost a weak cue for the true circle, as the width profile's."""

import math

import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.vision.circle_pose import CirclePose, circle_conic, circle_poses, normal_angle
from surgapp_needle_ar.continuity import TwoHypotheses

GATE = 25.0  # the tracker's gate (5 sigma, squared)
K = np.array([[900.0, 0.0, 640.0], [0.0, 900.0, 360.0], [0.0, 0.0, 1.0]])
RADIUS = 0.0085
FPS = 30.0


def _pass(seed: int) -> int:
    """Frames, after the pass, whose needle track (``best``) took the circle more than 20 deg off the truth."""
    rng = np.random.default_rng(seed)
    hyp = TwoHypotheses()
    centre = np.array([0.004, -0.003, 0.045])
    axis = rng.normal(size=3)
    axis[2] = 0.0
    axis /= np.linalg.norm(axis)
    rate = math.radians(rng.uniform(1.5, 3.0))  # per frame (free motion's turns near face-on: ~2 deg a frame)
    wrong = 0
    for k in range(-60, 30):
        tilt = rate * k  # through face-on at k = 0
        truth = Rotation.from_rotvec(axis * tilt).apply([0.0, 0.0, -1.0])
        # the measured normal: near face-on the closed form's tilt is weakly seen (the crossings' candidates 4-9 deg
        # off the truth)
        noisy = Rotation.from_rotvec(rng.normal(0.0, math.radians(3.0), 3)).apply(truth)
        poses = circle_poses(circle_conic(CirclePose(centre + rng.normal(0.0, 2e-4, 3), noisy, RADIUS), K), K, RADIUS)
        if rng.random() < 0.5:
            poses = poses[::-1]
        err = [normal_angle(p.normal, truth) for p in poses]
        image = np.array([0.0 if e == min(err) else 1.0 for e in err])  # a weak cue, right every frame
        stamp = (k + 60) / FPS
        assignment = hyp.assign(poses, stamp, cap=GATE)
        hyp.update(poses, image, stamp, assignment, cap=GATE)
        taken = poses[assignment[hyp.best]] if assignment is not None else poses[int(np.argmin(image))]
        wrong += k > 0 and math.degrees(normal_angle(taken.normal, truth)) > 20.0
    return wrong


def test_the_evidence_does_not_follow_a_track_through_a_face_on_pass():
    # (without ``prior_evidence``: 7 such frames in 5 of the 40 passes, the leading track on the other branch)
    wrong = [_pass(seed) for seed in range(40)]
    assert sum(wrong) == 0, wrong
