"""Navigation logic on constructed R maps: the expected path, switching, undefined R and the failure flag."""

from __future__ import annotations

import numpy as np
import pytest

from surgapp.errors import ConfigError
from surgapp_glenoid.navigation import (FAILURE_FLAGGED, FAILURE_MESSAGE, REACHED, Evaluation, navigate, rank)

DIRS = [(0, 0), (10, 10), (10, -10), (-10, 10), (-10, -10)]
DISTS = [0.60, 0.55, 0.50, 0.45, 0.40, 0.35]


def _from_map(R_map, decision=None):
    calls = []

    def evaluate(d, s):
        calls.append((d, s))
        r = R_map[d][s]
        return Evaluation(r, (decision or {}).get(d, 0.0), 20, 0 if r is None else 20)
    return evaluate, calls


def test_straight_approach_along_the_best_start():
    R = [[0.95] * 6, [1.0] * 6, [0.5] * 6, [0.92] * 6, [0.0] * 6]
    evaluate, calls = _from_map(R)
    t = navigate(DIRS, DISTS, 0.9, evaluate)
    assert t.outcome == REACHED
    assert t.start_ranking == [1, 0, 3, 2, 4]
    assert t.path == [(1, s) for s in range(6)]
    assert calls == [(d, 0) for d in range(5)] + [(1, s) for s in range(1, 6)]
    assert t.rejected_directions == [0, 3, 2, 4]
    assert t.rejected_at_start == [2, 4]  # only the starts below R = 0.9 were rejected outright
    assert t.to_json()["rejected_at_start"] == [2, 4]


def test_ties_broken_by_mean_decision_function():
    R = [[1.0] * 6, [1.0] * 6, [0.2] * 6, [0.2] * 6, [0.2] * 6]
    evaluate, _ = _from_map(R, decision={0: 0.3, 1: 1.7})
    assert navigate(DIRS, DISTS, 0.9, evaluate).start_ranking[:2] == [1, 0]


def test_switch_to_the_next_ranked_direction_that_passes_at_the_current_distance():
    # direction 1 (best start) drops at stop 3; direction 0 (next ranked) is bad there, direction 3 passes
    R = [[0.97, 0.97, 0.97, 0.5, 0.5, 0.5],
         [1.00, 1.00, 1.00, 0.6, 0.6, 0.6],
         [0.10] * 6,
         [0.93, 0.93, 0.93, 0.95, 0.95, 0.95],
         [None] * 6]
    evaluate, calls = _from_map(R)
    t = navigate(DIRS, DISTS, 0.9, evaluate)
    assert t.outcome == REACHED
    assert t.start_ranking == [1, 0, 3, 2, 4]
    assert t.path == [(1, 0), (1, 1), (1, 2), (3, 3), (3, 4), (3, 5)]
    assert calls[5:] == [(1, 1), (1, 2), (1, 3), (0, 3), (3, 3), (3, 4), (3, 5)]
    assert [s.purpose for s in t.stops if s.stop == 3] == ["approach", "alternative", "alternative"]


def test_every_path_below_threshold_flags_failure_at_the_start():
    R = [[0.8] * 6, [0.5] * 6, [None] * 6, [0.89] * 6, [0.0] * 6]
    evaluate, calls = _from_map(R)
    t = navigate(DIRS, DISTS, 0.9, evaluate)
    assert t.outcome == FAILURE_FLAGGED
    assert t.message.startswith(FAILURE_MESSAGE)
    assert t.path == [] and calls == [(d, 0) for d in range(5)]
    assert t.start_ranking[-1] == 2  # undefined R ranks last


def test_failure_midway_when_no_alternative_passes():
    R = [[0.95, 0.95, 0.3, 0.3, 0.3, 0.3]] + [[0.5, 0.5, None, 0.8, 0.8, 0.8]] * 4
    evaluate, _ = _from_map(R)
    t = navigate(DIRS, DISTS, 0.9, evaluate)
    assert t.outcome == FAILURE_FLAGGED
    assert t.path == [(0, 0), (0, 1)]
    assert {s.direction for s in t.stops if s.stop == 2} == {0, 1, 2, 3, 4}
    assert "0.500 m" in t.message
    js = t.to_json()
    assert js["outcome"] == FAILURE_FLAGGED and len(js["R_at_stops"]) == len(t.stops)
    assert js["start_ranking"][0]["direction"] == 0


def test_undefined_R_is_failing_and_unreachable_ranks_last():
    assert not Evaluation(None).passes(0.1)
    assert not Evaluation(1.0, reachable=False).passes(0.1)
    assert rank([Evaluation(None), Evaluation(0.1), Evaluation(1.0, reachable=False), Evaluation(0.2)]) == [3, 1, 0, 2]


def test_bad_navigation_config():
    ev, _ = _from_map([[1.0]])
    with pytest.raises(ConfigError, match="decrease"):
        navigate([(0, 0)], [0.35, 0.6], 0.9, ev)
    with pytest.raises(ConfigError, match="threshold"):
        navigate([(0, 0)], [0.6], 1.5, ev)


def test_trial_dataset_moves_the_lamp_onto_the_chosen_approach():
    from surgapp_glenoid.datasets import DATASETS
    from surgapp_glenoid.effects import lamp_mirror_point
    from surgapp_glenoid.protocol import NavSpec
    from surgapp_glenoid.workspace import T_A_cam
    nav = NavSpec(("C", "E"), "SIFT-EPnP", tuple(DIRS), tuple(DISTS), 0.9, 4, 2, glare_direction=(2, -1))
    moved = nav.trial_dataset(DATASETS["C"], 0)
    cam = T_A_cam(*DIRS[2], 0.45)[:3, 3]
    assert np.linalg.norm(lamp_mirror_point(np.array(moved.lamp_position_m), cam)) < 1e-9
    assert nav.trial_dataset(DATASETS["E"], 1) == DATASETS["E"]        # -1: the dataset's own lamp
    assert NavSpec(("C",), "SIFT-EPnP", tuple(DIRS), tuple(DISTS), 0.9, 4, 2).trial_dataset(DATASETS["C"], 0) \
        == DATASETS["C"]


def test_lighting_only_trials_keep_target_and_lamp_but_drop_obscuration_and_settling_blur():
    from surgapp_glenoid.datasets import DATASETS
    from surgapp_glenoid.protocol import NavSpec
    nav = NavSpec(("D", "E"), "SIFT-SQPnP", tuple(DIRS), tuple(DISTS), 0.9, 4, 2, glare_direction=(1, -1),
                  conditions=("lighting", "dataset"))
    lit = nav.trial_dataset(DATASETS["D"], 0)
    assert (lit.haze_alpha, lit.fluid_patches, lit.occluder_probability, lit.motion_blur_px) == (0.0, 0, 0.0, (0.0, 0.0))
    assert lit.target == DATASETS["D"].target and lit.glare_strength == DATASETS["D"].glare_strength
    assert lit.lamp_position_m == DATASETS["D"].with_lamp_mirroring(*DIRS[1]).lamp_position_m
    assert lit.noise_sigma == DATASETS["D"].noise_sigma and lit.jpeg_quality == DATASETS["D"].jpeg_quality
    assert nav.trial_dataset(DATASETS["E"], 1) == DATASETS["E"]

