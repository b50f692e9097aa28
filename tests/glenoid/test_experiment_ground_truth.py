"""The run's ground-truth summary: per dataset, against the limits a ground truth must meet, with a warning at the
top of the report (and on the console) for a dataset whose reference is worse than them."""

from __future__ import annotations

import math
from types import SimpleNamespace

from surgapp_glenoid.plugin import GT_LIMITS, _gt_summary
from surgapp_glenoid.report import markdown_report


def _view(rot, trans, source="grid", single=(math.nan, math.nan)):
    return SimpleNamespace(reachable=True, gt_source=source, gt_err_rot_deg=rot, gt_err_trans_mm=trans,
                           view_grid_err_rot_deg=single[0], view_grid_err_trans_mm=single[1])


def _detail(rot, trans):
    return SimpleNamespace(err_rot_deg_truth=rot, err_trans_mm_truth=trans)


def test_a_dataset_whose_ground_truth_misses_the_limits_is_named_in_a_warning():
    good = [_view(0.1, 0.3 + 0.01 * i, single=(2.0, 9.0)) for i in range(10)]
    bad = [_view(2.6, 11.5) for _ in range(6)] + [_view(0.2, 0.5) for _ in range(4)]  # the quick scene before
    gt = _gt_summary({"A": good, "B": bad}, {"A": [_detail(1.0, 2.0)], "B": [_detail(2.0, 4.0)]})
    assert gt["limits"] == GT_LIMITS
    a, b = gt["per_dataset"]["A"], gt["per_dataset"]["B"]
    assert a["positions"] == 10 and a["median_trans_mm"] < 1.0 and a["single_view_grid"]["median_trans_mm"] == 9.0
    assert b["median_rot_deg"] == 2.6 and b["median_trans_mm"] == 11.5
    assert len(gt["warnings"]) == 1 and "dataset B" in gt["warnings"][0]
    assert "median_trans_mm 11.5 > 1.0" in gt["warnings"][0] and "p90_trans_mm" in gt["warnings"][0]
    # the whole run's figures pool both datasets
    assert gt["positions"] == 20


def test_a_p90_over_the_limit_alone_warns_and_simulator_truth_never_does():
    tail = [_view(0.1, 0.5) for _ in range(8)] + [_view(0.1, 3.0) for _ in range(2)]
    assert "p90_trans_mm" in _gt_summary({"C": tail}, {"C": []})["warnings"][0]
    truth = [_view(math.nan, math.nan, source="truth") for _ in range(5)]
    assert _gt_summary({"D": truth}, {"D": []})["warnings"] == []


def test_the_warning_heads_the_report():
    gt = _gt_summary({"B": [_view(2.6, 11.5)]}, {"B": []})
    results = {"ground_truth": gt, "conditions": {"error_sources": {}, "datasets": [],
                                                  "camera": {"size": [640, 480], "calibration_rms_px": 0.3,
                                                             "focal_error_pct": 0.1, "principal_point_error_px": 1.0}},
               "table1": [], "table2": [], "table3": {}, "navigation": [], "summary": {}, "training": {}}
    text = markdown_report(results)
    head = text.split("## Conditions")[0]
    assert "**Warning:** ground truth of dataset B" in head
