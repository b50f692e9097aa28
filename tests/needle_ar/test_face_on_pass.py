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


def _image_axis(rng: np.random.Generator) -> np.ndarray:
    """A random unit axis in the image plane (seeded): the plane's turn about it."""
    axis = rng.normal(size=3)
    axis[2] = 0.0
    return axis / np.linalg.norm(axis)


def _readings(rng: np.random.Generator, centre: np.ndarray, truth: np.ndarray) -> tuple[CirclePose, CirclePose]:
    """The closed form's two circles of the circle at ``centre`` with normal ``truth`` as measured (its normal 3 deg
    and its centre 0.2 mm off, seeded), in a random order."""
    noisy = Rotation.from_rotvec(rng.normal(0.0, math.radians(3.0), 3)).apply(truth)
    poses = circle_poses(circle_conic(CirclePose(centre + rng.normal(0.0, 2e-4, 3), noisy, RADIUS), K), K, RADIUS)
    return poses[::-1] if rng.random() < 0.5 else poses


def _taken_off(hyp: TwoHypotheses, poses: tuple, image: np.ndarray, stamp: float, truth: np.ndarray) -> float:
    """One frame for the two tracks (paired, fed); how far (deg) the circle the needle's track took is off the truth."""
    assignment = hyp.assign(poses, stamp, cap=GATE)
    hyp.update(poses, image, stamp, assignment, cap=GATE)
    taken = poses[assignment[hyp.best]] if assignment is not None else poses[int(np.argmin(image))]
    return math.degrees(normal_angle(taken.normal, truth))


def _pass(seed: int) -> int:
    """Frames, after the pass, whose needle track (``best``) took the circle more than 20 deg off the truth."""
    rng = np.random.default_rng(seed)
    hyp = TwoHypotheses()
    centre = np.array([0.004, -0.003, 0.045])
    axis = _image_axis(rng)
    rate = math.radians(rng.uniform(1.5, 3.0))  # per frame (free motion's turns near face-on: ~2 deg a frame)
    wrong = 0
    for k in range(-60, 30):
        tilt = rate * k  # through face-on at k = 0
        truth = Rotation.from_rotvec(axis * tilt).apply([0.0, 0.0, -1.0])
        # the measured normal: near face-on the closed form's tilt is weakly seen (the crossings' candidates 4-9 deg
        # off the truth)
        poses = _readings(rng, centre, truth)
        err = [normal_angle(p.normal, truth) for p in poses]
        image = np.array([0.0 if e == min(err) else 1.0 for e in err])  # a weak cue, right every frame
        wrong += _taken_off(hyp, poses, image, (k + 60) / FPS, truth) > 20.0 and k > 0
    return wrong


def test_the_evidence_does_not_follow_a_track_through_a_face_on_pass():
    # (without ``prior_evidence``: 7 such frames in 5 of the 40 passes, the leading track on the other branch)
    wrong = [_pass(seed) for seed in range(40)]
    assert sum(wrong) == 0, wrong


def test_a_lead_is_kept_when_a_track_is_beyond_reach():
    """The swap's chance is the pairing's only while both tracks are within reach (``GATE``) of a candidate: with one
    track beyond it (the needle's track near both readings of a border arc, the other branch's track lost) the
    pairing's small margin is the near track's own choice between the two candidates, not a chance that the tracks
    swapped branches, and the lead the image gave a track is kept (mixed there, a held-back needle-sim free motion
    lost it: a border arc the edges put on the other branch was then posed 67 deg off).  Two tracks on a
    35-deg-tilted circle's two readings, the image favouring one for ten frames; then two candidates near the
    favoured track (its own circle and one turned 2 deg), both beyond the other's reach."""
    hyp = TwoHypotheses()
    centre = np.array([0.004, -0.003, 0.045])
    tilted = Rotation.from_rotvec([math.radians(35.0), 0.0, 0.0]).apply([0.0, 0.0, -1.0])
    poses = circle_poses(circle_conic(CirclePose(centre, tilted, RADIUS), K), K, RADIUS)
    for k in range(10):
        stamp = k / FPS
        a = hyp.assign(poses, stamp, cap=GATE)
        image = np.array([0.0, 3.0])[list(np.argsort(a))] if a is not None else np.array([0.0, 3.0])
        hyp.update(poses, image, stamp, a, cap=GATE)
    stamp = 10 / FPS
    lead = int(np.argmin(hyp.evidence))
    own = hyp.tracks[lead].predict(stamp).pose
    turned = Rotation.from_rotvec([0.0, math.radians(2.0), 0.0]).apply(np.array(own.normal))
    near = (own, CirclePose(own.center, turned, RADIUS))
    other = hyp.tracks[1 - lead].predict(stamp)
    assert min(other.cost(p) for p in near) > GATE  # the other track beyond reach of both candidates
    sums = hyp._pairings(hyp._costs(near, stamp), GATE)
    assert abs(sums[0] - sums[1]) < 10.0  # a small margin: mixed, the swap would have had a real chance
    assert np.array_equal(hyp.prior_evidence(near, stamp, GATE), hyp.evidence)


def _away(seed: int) -> int:
    """Frames, after the first six, whose needle track took the circle more than 20 deg off the truth: a circle 35-47
    deg from face-on (its two readings apart), the image cue right but in three frames, where it favours the other."""
    rng = np.random.default_rng(seed)
    hyp = TwoHypotheses()
    centre = np.array([0.004, -0.003, 0.045])
    axis = _image_axis(rng)
    bad = set(rng.choice(np.arange(10, 40), 3, replace=False).tolist())
    wrong = 0
    for k in range(40):
        truth = Rotation.from_rotvec(axis * math.radians(35.0 + 0.3 * k)).apply([0.0, 0.0, -1.0])
        poses = _readings(rng, centre, truth)
        right = int(np.argmin([normal_angle(p.normal, truth) for p in poses]))
        image = np.ones(2)
        image[1 - right if k in bad else right] = 0.0
        wrong += _taken_off(hyp, poses, image, k / FPS, truth) > 20.0 and k > 5
    return wrong


def test_away_from_face_on_a_few_wrong_cues_do_not_switch_the_track():
    """Where the pairing is sure (the readings apart, margins in the hundreds) the mixing keeps the evidence: three
    frames of a wrong image cue among forty do not hand the needle to the other track (with the evidence forgotten
    every frame, or mixed at a constant or even chance, they did in 16-40 of the 40 runs)."""
    wrong = [_away(seed) for seed in range(40)]
    assert sum(wrong) == 0, wrong


def test_a_track_past_its_coast_counts_as_beyond_reach():
    """A track still active but with no prediction (it coasted past its limit while the other was fed alone) leaves
    the evidence as it is, as a track beyond the gate does (it raised before)."""
    hyp = TwoHypotheses()
    centre = np.array([0.004, -0.003, 0.045])
    tilted = Rotation.from_rotvec([math.radians(35.0), 0.0, 0.0]).apply([0.0, 0.0, -1.0])
    poses = circle_poses(circle_conic(CirclePose(centre, tilted, RADIUS), K), K, RADIUS)
    for k in range(10):
        hyp.update(poses, np.array([0.0, 3.0]), k / FPS, hyp.assign(poses, k / FPS, cap=GATE), cap=GATE)
    best = hyp.best
    taken = hyp.assign(poses, 10 / FPS, cap=GATE)[best]
    end = 10 + int(4 * FPS)
    for k in range(10, end):  # 4 s of poses for the needle's track alone
        hyp.tracks[best].accept(poses[taken], k / FPS)
    stamp = end / FPS
    assert all(t.active for t in hyp.tracks) and hyp.tracks[1 - best].predict(stamp) is None
    assert np.array_equal(hyp.prior_evidence(poses, stamp, GATE), hyp.evidence)
