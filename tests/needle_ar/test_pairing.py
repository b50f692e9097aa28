"""Ours' pairing of the two candidate circles with the two tracks (``TwoHypotheses.assign``): a track that coasted far
off (every candidate beyond its gate) must not push the needle's track onto its worse candidate (needle-sim seed 31:
the second track 90 mm / 49 deg off after 1.4 s of coasting handed the needle's track the circle 18 deg off), while
tracks within reach of a candidate still pair jointly (held-out seed 61).  Given predictions, closed-form costs."""

import math

import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.vision.circle_pose import CirclePose, normal_angle
from surgapp_needle_ar.continuity import Prediction, TwoHypotheses

GATE = 25.0  # the tracker's gate (5 sigma, squared)


class _Held:
    """A track whose prediction is given (the pairing reads only ``predict``)."""

    def __init__(self, pred: Prediction) -> None:
        self.pred = pred

    def predict(self, stamp: float, *, moving: bool = True) -> Prediction:
        return self.pred


def _turned(n: np.ndarray, deg: float) -> np.ndarray:
    """``n`` turned by ``deg`` about the camera's x axis."""
    return Rotation.from_rotvec([math.radians(deg), 0.0, 0.0]).apply(n)


def _hypotheses(*preds: Prediction) -> TwoHypotheses:
    hyp = TwoHypotheses()
    hyp.tracks = tuple(_Held(p) for p in preds)
    return hyp


def _candidates() -> tuple[CirclePose, CirclePose]:
    """The needle's circle and the other circle of its image, 16 deg apart in normal (same centre)."""
    c = np.array([0.0, 0.0, 0.043])
    n = np.array([0.0, 0.0, -1.0])
    return CirclePose(c, _turned(n, 16.0), 0.0085), CirclePose(c, n, 0.0085)


def test_a_far_off_track_does_not_hand_the_needle_its_worse_circle():
    other, needle = _candidates()  # (the needle's circle second: the straight pairing is the wrong one)
    assert math.degrees(normal_angle(other.normal, needle.normal)) > 15
    near = Prediction(CirclePose(needle.center, needle.normal, 0.0), 3e-3, math.radians(6.0), 0.3)
    # coasted away: 90 mm off, its normal 40 deg from the needle's, on the side away from the other circle's (56
    # from it): of two candidates both far beyond its gate it prefers the needle's circle, by 43
    far = Prediction(CirclePose(needle.center + [0.0, 0.09, 0.0], _turned(needle.normal, -40.0), 0.0), 3e-3,
                     math.radians(6.0), 1.4)
    assert min(far.cost(other), far.cost(needle)) > 10 * GATE  # beyond the gate for both
    assert near.cost(needle) < 1.0 < near.cost(other) < GATE
    hyp = _hypotheses(near, far)
    assert hyp.assign((other, needle), 1.0) == (0, 1)  # uncapped: the far track's preference decides (the defect)
    assert hyp.assign((other, needle), 1.0, cap=GATE) == (1, 0)  # capped: the near track takes its own circle
    assert _hypotheses(far, near).assign((other, needle), 1.0, cap=GATE) == (0, 1)  # whichever track is near


def test_near_tracks_pair_as_before():
    """Both tracks within the gate (a face-on pass, where the candidates cross): the cap changes nothing."""
    other, needle = _candidates()
    rng = np.random.default_rng(5)
    for _ in range(50):
        preds = [Prediction(CirclePose(p.center + rng.normal(0, 5e-4, 3), _turned(p.normal, rng.normal(0, 4.0)), 0.0),
                            1e-3, math.radians(4.0), 0.03) for p in (needle, other)]
        if max(pr.cost(p) for pr in preds for p in (other, needle)) >= GATE:
            continue
        hyp = _hypotheses(*preds)
        assert hyp.assign((other, needle), 0.0, cap=GATE) == hyp.assign((other, needle), 0.0)


class _Costs:
    """A prediction whose cost of each candidate is given (by the candidate's identity)."""

    def __init__(self, costs: dict) -> None:
        self.costs = costs

    def cost(self, pose: CirclePose, lateral: float = 1.0) -> float:
        return self.costs[id(pose)]


def test_a_track_near_one_candidate_still_pairs_jointly():
    """Both tracks near the same candidate (needle-sim held-out seed 61, a border arc's readings): the one within its
    gate of a candidate takes part, and the pairing stays the joint one (not each track's nearest: counting each cost
    at most the gate had handed the needle's track the reading 60 off its prediction, gated out)."""
    a, b = _candidates()
    hyp = _hypotheses(_Costs({id(a): 5.0, id(b): 60.0}), _Costs({id(a): 3.0, id(b): 30.0}))
    assert hyp.assign((a, b), 0.0, cap=GATE) == hyp.assign((a, b), 0.0) == (0, 1)
