"""Consensus R and position ranking."""

import math

import numpy as np

from surgapp_glenoid.consensus import consensus_ratio


def test_ratio_counts_every_attempted_frame():
    # 20 frames: 12 predicted accurate, 3 inaccurate, 5 without a pose
    labels = [1] * 12 + [0] * 3 + [-1] * 5
    res = consensus_ratio(labels)
    assert (res.n_a, res.n_f, res.n_poses) == (12, 20, 15)
    assert res.R == 12 / 20 and res.defined
    assert res.passes(0.6) and not res.passes(0.61)


def test_frames_not_attempted_do_not_count():
    res = consensus_ratio([1, 1, 0, 1], attempted=[True, True, True, False])
    assert (res.n_a, res.n_f, res.R) == (2, 3, 2 / 3)


def test_no_pose_at_all_is_undefined_and_fails():
    res = consensus_ratio([-1] * 20, decision=[np.nan] * 20)
    assert not res.defined and math.isnan(res.R) and math.isnan(res.mean_decision)
    assert not res.passes(0.0)
    unreachable = consensus_ratio([-1] * 20, attempted=[False] * 20)
    assert unreachable.n_f == 0 and not unreachable.defined


def test_mean_decision_only_over_returned_poses():
    res = consensus_ratio([1, 0, -1], decision=[2.0, -1.0, 99.0])
    assert res.mean_decision == 0.5

