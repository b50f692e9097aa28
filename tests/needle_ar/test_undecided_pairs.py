"""``continuity.UndecidedPairs``: both readings of arcs no single frame decides, followed over frames until their
summed image costs do (closed-form cases: the chains' pairing, agreement, margin and gap)."""

import math

import numpy as np

from surgapp.vision.circle_pose import CirclePose
from surgapp_needle_ar.continuity import UndecidedPairs


def _pairs(**kw):
    args = dict(frames=3, agree_m=0.003, agree_rad=math.radians(10.0), gap_s=3.5 / 30, margin=3.0)
    args.update(kw)
    return UndecidedPairs(**args)


def _pose(x_mm, tilt_deg):
    t = math.radians(tilt_deg)
    return CirclePose(np.array([x_mm / 1e3, 0.0, 0.05]), np.array([math.sin(t), 0.0, -math.cos(t)]), 0.0085)


def test_the_reading_whose_costs_lead_is_decided_once_its_chain_agrees_and_the_margin_is_reached():
    """Right reading at 20 deg, wrong one at -25 deg, given in alternating order; the right one costs 1.2 less a
    frame: with decay 0.9 the lead is 1.2, 2.28, 3.25 after three frames, so the third frame decides, and it names
    the right reading's index in that frame's order."""
    p = _pairs()
    out = []
    for k in range(4):
        right, wrong = _pose(0.1 * k, 20.0 + 0.5 * k), _pose(-0.2 * k, -25.0 - k)
        poses, costs = ((right, wrong), [1.0, 2.2]) if k % 2 == 0 else ((wrong, right), [2.2, 1.0])
        j = p.add(poses, np.array(costs), k / 30)
        out.append(None if j is None else poses[j] is right)
    assert out[:2] == [None, None]
    assert out[2] is True


def test_no_decision_while_the_leading_chain_jumps_or_the_margin_is_short():
    """A leading chain whose readings jump 4 mm a frame never agrees; a lead of 0.5 a frame stays below the
    margin (its limit with decay 0.9 is 5, reached only after many frames: here 4 frames, 1.7)."""
    p = _pairs()
    for k in range(6):
        j = p.add((_pose(4.0 * (k % 2), 20.0), _pose(0.0, -25.0)), np.array([0.0, 2.0]), k / 30)
        assert j is None
    p = _pairs()
    for k in range(4):
        assert p.add((_pose(0.0, 20.0), _pose(0.0, -25.0)), np.array([1.0, 1.5]), k / 30) is None


def test_a_gap_starts_the_chains_again():
    """Two frames leading by 2 each, then a gap longer than ``gap_s``: the evidence starts again, so the next
    frame does not decide although the lead would have passed the margin."""
    p = _pairs()
    pair = (_pose(0.0, 20.0), _pose(0.0, -25.0))
    assert p.add(pair, np.array([0.0, 2.0]), 0.0) is None
    assert p.add(pair, np.array([0.0, 2.0]), 1 / 30) is None
    assert p.add(pair, np.array([0.0, 2.0]), 10 / 30) is None
    assert p.add(pair, np.array([0.0, 2.0]), 11 / 30) is None
    assert p.add(pair, np.array([0.0, 2.0]), 12 / 30) == 0
