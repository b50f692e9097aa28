"""Paper metrics on constructed frame records with hand-computed answers."""

import math
from dataclasses import replace

import numpy as np
import pytest

from surgapp_glenoid import metrics
from surgapp_glenoid.records import FrameRecord, to_arrays

NAN = math.nan


def rec(ds="A", conf="SIFT-EPnP", pos=(0, 0, 0), frame=0, ok=True, rot=1.0, trans=1.0, pred=1, dec=0.5,
        reachable=True, training=False, f=(100.0, 20.0, 0.5)):
    if not ok:
        return FrameRecord(ds, conf, *pos, frame, reachable, False, NAN, NAN, NAN, NAN, NAN, False, -1, NAN, training)
    acc = bool(trans < 4 and rot < 10)
    return FrameRecord(ds, conf, *pos, frame, reachable, True, *f, rot, trans, acc, pred, dec, training)


def test_table1_medians_baseline_vs_filtered():
    rows = [rec(rot=r, trans=t, pred=p, frame=i) for i, (r, t, p) in
            enumerate([(1, 1, 1), (2, 3, 1), (3, 2, 1), (10, 20, 0), (20, 30, 0)])]
    rows += [rec(ok=False, frame=9), rec(rot=99, trans=99, pred=1, training=True, frame=10)]
    rows += [rec(conf="KAZE-SQPnP", rot=4, trans=5, pred=0)]
    t1 = metrics.table1(to_arrays(rows))
    assert [(r["configuration"], r["dataset"]) for r in t1] == [("KAZE-SQPnP", "A"), ("SIFT-EPnP", "A")]
    sift = t1[1]
    assert sift["median_rot_deg_baseline"] == 3 and sift["median_rot_deg_filtered"] == 2
    assert sift["median_trans_mm_baseline"] == 3 and sift["median_trans_mm_filtered"] == 2
    assert (sift["n_baseline"], sift["n_filtered"]) == (5, 3)
    assert math.isnan(t1[0]["median_rot_deg_filtered"])       # nothing passed the filter
    with_training = metrics.table1(to_arrays(rows), exclude_training=False)[1]
    assert with_training["n_baseline"] == 6


def test_table2_precision_and_matched_wrg():
    rng = np.random.default_rng(11)
    n = 4000
    accurate = rng.random(n) < 0.7
    # our predictor: catches 90% of accurate poses, wrongly accepts 20% of inaccurate ones
    predicted = np.where(accurate, rng.random(n) < 0.9, rng.random(n) < 0.2)
    rows = [rec(frame=i, rot=1.0 if a else 30.0, pred=int(p)) for i, (a, p) in enumerate(zip(accurate, predicted))]
    row, = metrics.table2(to_arrays(rows), seed=3)
    tp = np.sum(accurate & predicted)
    assert row["precision_ours"] == pytest.approx(tp / predicted.sum())
    assert row["matched_recall"] == pytest.approx(tp / accurate.sum())
    assert abs(row["recall_wrg"] - row["matched_recall"]) < 0.01
    assert row["p_wrg"] == pytest.approx(row["matched_recall"], abs=0.02)   # recall of a coin of bias p is p
    assert row["precision_wrg"] == pytest.approx(accurate.mean(), abs=0.02)  # ... and its precision the prevalence
    assert row["precision_ours"] > row["precision_wrg"]
    assert row["positive_rate_ours"] == pytest.approx(predicted.mean()) and row["undefined"] == ""
    assert row["gain_ceiling"] == pytest.approx(1 / accurate.mean() - 1)
    again, = metrics.table2(to_arrays(rows), seed=3)
    assert again == row


def test_table2_counts_held_out_poses_only_and_says_when_a_cell_is_undefined():
    accurate = np.r_[np.ones(60, bool), np.zeros(40, bool)]
    rows = [rec(frame=i, rot=1.0 if a else 30.0, pred=int(a)) for i, a in enumerate(accurate)]
    # the training split (here: every inaccurate pose and 10 accurate ones) and pose-less frames are not counted
    rows = [replace(r, in_training=(i >= 60 or i < 10)) for i, r in enumerate(rows)] + [rec(frame=200, ok=False)]
    row, = metrics.table2(to_arrays(rows))
    assert row["n"] == 50 and row["prevalence"] == 1.0 and row["precision_ours"] == 1.0
    # a cell where the SVM accepts nothing: both precisions undefined, and the summary lists it
    rows = [rec(frame=i, rot=1.0 if a else 30.0, pred=0) for i, a in enumerate(accurate)]
    row, = metrics.table2(to_arrays(rows))
    assert math.isnan(row["precision_ours"]) and math.isnan(row["precision_wrg"]) and "accepts no pose" in row["undefined"]
    s = metrics.summary([], [row])
    assert s["table2_cells_counted"] == 0 and "accepts no pose" in s["table2_cells_undefined"][0]
    # one accurate pose among many, the SVM accepting inaccurate ones only (a target with too few features)
    rows = [rec(frame=i, rot=1.0 if i == 0 else 30.0, pred=int(i % 10 == 5)) for i in range(100)]
    row, = metrics.table2(to_arrays(rows))
    assert row["matched_recall"] == 0.0 and math.isnan(row["precision_wrg"])
    assert "none of the 1 accurate" in row["undefined"]


def test_wrg_edge_cases():
    assert math.isnan(metrics.wrg_matched(np.zeros(10, bool), 0.5)["precision_wrg"])
    full = metrics.wrg_matched(np.r_[np.ones(50, bool), np.zeros(50, bool)], 1.0)
    assert full["recall_wrg"] == 1.0 and full["precision_wrg"] == pytest.approx(0.5)


def test_positions_R_and_R_gt():
    # position 1: 4 frames, 2 predicted accurate (1 truly accurate), 1 predicted inaccurate, 1 no pose
    p1 = [rec(pos=(0, 1, 1), frame=0, pred=1, dec=1.0), rec(pos=(0, 1, 1), frame=1, pred=1, rot=30, dec=0.2),
          rec(pos=(0, 1, 1), frame=2, pred=0, rot=30, dec=-0.6), rec(pos=(0, 1, 1), frame=3, ok=False)]
    p2 = [rec(pos=(0, 1, 2), frame=i, ok=False) for i in range(3)]                 # no pose at all
    p3 = [rec(pos=(1, 0, 0), frame=i, ok=False, reachable=False) for i in range(3)]  # unreachable
    pos = {(p["layer"], p["row"], p["col"]): p for p in metrics.positions(to_arrays(p1 + p2 + p3))}
    a = pos[(0, 1, 1)]
    assert (a["n_f"], a["n_poses"], a["n_a"]) == (4, 3, 2)
    assert a["R"] == 0.5 and a["R_gt"] == 0.25 and a["mean_decision"] == pytest.approx(0.2)
    b = pos[(0, 1, 2)]
    assert not b["defined"] and math.isnan(b["R"]) and math.isnan(b["R_gt"]) and b["reachable"]
    c = pos[(1, 0, 0)]
    assert not c["reachable"] and c["n_f"] == 0 and not c["defined"]


def test_table3_and_summary():
    sel = [rec(frame=i, rot=r, trans=t) for i, (r, t) in enumerate([(0.5, 1), (1, 2), (0.6, 1.2), (30, 50)])]
    rej = [rec(frame=10 + i, rot=r, trans=t) for i, (r, t) in enumerate([(10, 40), (20, 41), (1, 2), (16, 40)])]
    rej += [rec(frame=20, ok=False)]
    arr = to_arrays(sel + rej)
    selected = np.r_[np.ones(4, bool), np.zeros(5, bool)]
    t3 = metrics.table3(arr, selected, ~selected)
    assert t3["selected"]["median_rot_deg"] == pytest.approx(0.8) and t3["selected"]["within_tolerance_pct"] == 75
    assert t3["rejected"]["median_trans_mm"] == pytest.approx(40.0) and t3["rejected"]["within_tolerance_pct"] == 25
    assert t3["rejected"]["n_frames"] == 5 and t3["rejected"]["n_poses"] == 4
    assert t3["relative_difference"]["rot"] == pytest.approx((13.0 - 0.8) / 13.0)
    assert t3["relative_difference"]["within_tolerance"] == pytest.approx(2.0)

    t1 = [{"median_rot_deg_baseline": 2.0, "median_rot_deg_filtered": 1.5, "median_trans_mm_baseline": 4.0,
           "median_trans_mm_filtered": 2.0},
          {"median_rot_deg_baseline": 1.0, "median_rot_deg_filtered": 0.5, "median_trans_mm_baseline": 1.0,
           "median_trans_mm_filtered": NAN}]
    t2 = [{"precision_ours": 0.9, "precision_wrg": 0.6}, {"precision_ours": 0.5, "precision_wrg": 0.5}]
    s = metrics.summary(t1, t2, t3)
    assert s["table1_mean_rot_reduction"] == pytest.approx((0.25 + 0.5) / 2)
    assert s["table1_mean_trans_reduction"] == pytest.approx(0.5)    # the undefined row is left out
    assert s["table2_mean_precision_gain"] == pytest.approx(0.25)
    assert s["table2_cells_ours_better"] == 0.5
    assert s["table1_cells_counted"] == 2 and s["table2_cells_counted"] == 2 and s["table2_cells_undefined"] == []
    assert s["table3_rot_reduction"] == t3["relative_difference"]["rot"]


def test_factor_auc():
    rng = np.random.default_rng(2)
    rows = []
    for i in range(200):
        acc = i % 3 != 0
        rows.append(rec(frame=i, rot=1.0 if acc else 40.0, dec=float(acc) - 0.5,
                        f=(200.0 + i if acc else 10.0 + i / 100, rng.random(), 0.1 if acc else 3.0)))
    auc = metrics.factor_auc(to_arrays(rows))
    assert auc["f1_inliers"] == 1.0 and auc["f3_reproj_px"] == 0.0 and auc["svm_decision"] == 1.0
    assert abs(auc["f2_spread_mm"] - 0.5) < 0.15
    q = metrics.error_quantiles(to_arrays(rows))
    assert q["err_rot_deg_baseline"][2] == 1.0 and len(q["err_trans_mm_filtered"]) == 5


def test_report_names_the_fields_a_session_changed_in_a_dataset():
    from surgapp_glenoid.datasets import DATASETS
    from surgapp_glenoid.report import _changed
    shipped = DATASETS["B"].to_json()
    assert _changed(shipped) == ""
    changed = DATASETS["B"].with_changes({"target": "skimage:coffee", "gain": [0.9, 1.1]}).to_json()
    text = _changed(changed)
    assert "target='skimage:coffee'" in text and "gain=" in text and "haze" not in text
    assert _changed({**shipped, "name": "U"}) == ""  # a dataset the plugin does not ship: nothing to compare
