"""Table III from navigation trials: selected = positions traversed, rejected = the paths passed over at the
start (R below the threshold, the paper's reading) at the same distances, or at every distance for a trial
flagged at the start; trials with no rejected path or no poses on it are excluded (as in the paper), and the
paired-trials variant also excludes trials with no selected path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from surgapp.errors import ConfigError
from surgapp_glenoid.protocol import table3_for_rule, table3_from_trials, table3_poses
from surgapp_glenoid.records import FrameRecord


def _rec(d: int, s: int, rot: float, trans: float, ok: bool = True) -> FrameRecord:
    acc = ok and rot < 10 and trans < 4
    return FrameRecord("A", "SIFT-EPnP", 200 + s, d, 0, 0, True, ok, 50.0, 10.0, 1.0,
                       rot if ok else math.nan, trans if ok else math.nan, acc)


def test_selected_and_rejected_paths_closed_form():
    # trial 0: started on 1 (R 1.0); 2 passed too (R 0.95, not rejected); 0 was rejected (R 0.2).
    # It switched to 2 at stop 2.  Rejected = direction 0 at the stops the selected path covers.
    trial0 = {"outcome": "reached", "rejected_directions": [2, 0], "rejected_at_start": [0],
              "path": [{"direction": 1}, {"direction": 1}, {"direction": 2}]}
    recs0 = ([_rec(1, s, 1.0 + s, 1.0 + s) for s in range(3)] + [_rec(2, s, 2.0, 2.0) for s in range(3)]
             + [_rec(0, s, 20.0 + s, 40.0) for s in range(3)])
    flagged_at_start = {"outcome": "failure_flagged", "rejected_directions": [0], "rejected_at_start": [0],
                        "path": []}
    recs1 = [_rec(0, s, 40.0 + s, 50.0) for s in range(3)] + [_rec(1, 0, 1.0, 1.0)]
    no_poses = {"outcome": "reached", "rejected_directions": [0], "rejected_at_start": [0],
                "path": [{"direction": 1}]}
    recs2 = [_rec(1, 0, 1.0, 1.0), _rec(0, 0, 0, 0, ok=False)]
    none_rejected = {"outcome": "reached", "rejected_directions": [0], "rejected_at_start": [],
                     "path": [{"direction": 1}]}
    # flagged at stop 2: the traversed part (stops 0, 1) against the rejected direction at those stops only
    flagged_midway = {"outcome": "failure_flagged", "rejected_directions": [0], "rejected_at_start": [0],
                      "path": [{"direction": 1}, {"direction": 1}]}
    recs4 = [_rec(1, s, 3.0, 3.0) for s in range(3)] + [_rec(0, s, 30.0 * (s + 1), 50.0) for s in range(3)]
    t3 = table3_from_trials([trial0, flagged_at_start, no_poses, none_rejected, flagged_midway],
                            {0: recs0, 1: recs1, 2: recs2, 3: [_rec(1, 0, 1, 1), _rec(0, 0, 1, 1)], 4: recs4})
    assert t3["rule"] == "rejected_at_start" and t3["with_flagged"]
    assert t3["trials"] == [0, 1, 4]
    assert t3["selected"]["trials"] == [0, 4] and t3["rejected"]["trials"] == [0, 1, 4]
    why = {e["trial"]: e["why"] for e in t3["excluded"]}
    assert sorted(why) == [2, 3]
    assert "Trial 2" in why[2] and "Trial 3" in why[3]
    # selected: trial 0 (1,0) (1,1) (2,2) -> rot 1, 2, 2; trial 4 (1,0) (1,1) -> 3, 3
    assert t3["selected"]["median_rot_deg"] == pytest.approx(2.0)
    assert t3["selected"]["n_frames"] == 5
    assert t3["selected"]["within_tolerance_pct"] == pytest.approx(100.0)
    # rejected: trial 0 direction 0 at stops 0-2 (20, 21, 22); trial 1 direction 0 at every stop (40, 41, 42,
    # direction 1 was not rejected); trial 4 direction 0 at stops 0-1 (30, 60)
    assert t3["rejected"]["n_frames"] == 8
    assert t3["rejected"]["median_rot_deg"] == pytest.approx(np.median([20, 21, 22, 40, 41, 42, 30, 60]))
    assert t3["rejected"]["within_tolerance_pct"] == pytest.approx(0.0)
    assert t3["relative_difference"]["rot"] == pytest.approx(1 - 2.0 / np.median([20, 21, 22, 40, 41, 42, 30, 60]))
    assert [p["trial"] for p in t3["per_trial"]] == [0, 1, 4]
    # paired trials only: the trial flagged at the start is excluded, saying why
    paired = t3["variant_paired_trials"]
    assert paired["trials"] == [0, 4] and not paired["with_flagged"]
    assert "starting distance" in {e["trial"]: e["why"] for e in paired["excluded"]}[1]
    # rejected: trial 0 direction 0 at stops 0-2 (20, 21, 22); trial 4 direction 0 at stops 0-1 (30, 60)
    assert paired["rejected"]["n_frames"] == 5
    assert paired["rejected"]["median_rot_deg"] == pytest.approx(22.0)
    assert paired["relative_difference"]["rot"] == pytest.approx((22.0 - 2.0) / 22.0)
    # the variant counts every lower-ranked start; a position on the selected path is never 'rejected'
    var = t3["variant_lower_ranked"]
    assert var["rule"] == "lower_ranked" and var["trials"] == [0, 3, 4]
    # trial 0: direction 2 at stops 0, 1 (stop 2 is on the selected path) + direction 0 at 0-2; trial 3: (0, 0)
    assert var["rejected"]["n_frames"] == 2 + 3 + 1 + 2
    assert var["rejected"]["within_tolerance_pct"] == pytest.approx(100.0 * 3 / 8)


def test_only_flagged_trials_give_no_table():
    # rejected paths but no trial with a selected path: nothing to compare them with
    flagged = {"outcome": "failure_flagged", "rejected_directions": [0], "rejected_at_start": [0], "path": []}
    t3 = table3_from_trials([flagged], {0: [_rec(0, 0, 30.0, 60.0)]})
    assert t3["selected"] is None and "no trial" in t3["note"]


def test_no_qualifying_trial_is_said_so():
    t3 = table3_from_trials([{"outcome": "failure_flagged", "rejected_directions": [], "rejected_at_start": [],
                              "path": []}], {0: []})
    assert t3["selected"] is None and "no trial" in t3["note"]
    with pytest.raises(ConfigError, match="rule"):
        table3_for_rule([], {}, "best")


def test_directions_by_trial_summarises_every_resampled_path():
    trial = {"outcome": "reached", "dataset": "A", "selected_direction": 1, "rejected_directions": [0],
             "rejected_at_start": [0], "path": [{"direction": 1}, {"direction": 1}],
             "start_ranking": [{"direction": 1, "R": 1.0}, {"direction": 0, "R": 0.25}]}
    recs = [_rec(1, s, 1.0, 1.0) for s in range(2)] + [_rec(0, 0, 20.0, 40.0), _rec(0, 1, 0, 0, ok=False)]
    rows = table3_from_trials([trial], {0: recs})["directions"][0]["paths"]
    assert [r["direction"] for r in rows] == [0, 1]
    assert rows[0]["R_start"] == 0.25 and rows[0]["pose_rate"] == 0.5 and rows[0]["median_rot_deg"] == 20.0
    assert rows[1]["selected"] and rows[1]["within_tolerance_pct"] == 100.0


def test_paths_report_ground_truth_and_predicted_R_at_the_start():
    from dataclasses import replace
    trial = {"outcome": "failure_flagged", "dataset": "A", "selected_direction": None, "rejected_directions": [],
             "rejected_at_start": [0], "path": [], "start_ranking": [{"direction": 0, "R": 0.0}]}
    # direction 0 at the start: 4 frames, 3 accurate poses of which the predictor accepted 1, and a frame
    # without a pose: R_gt = 3/4, predicted R = 1/4 -- the rejection came from the predictor
    start = [replace(_rec(0, 0, 1.0, 1.0), predicted=p) for p in (1, 0, 0)] + [_rec(0, 0, 0, 0, ok=False)]
    later = [replace(_rec(0, 1, 30.0, 50.0), predicted=1)]
    row = table3_from_trials([trial], {0: start + later})["directions"][0]["paths"][0]
    assert row["R_gt_start"] == pytest.approx(0.75) and row["R_pred_start_resampled"] == pytest.approx(0.25)


def test_table3_poses_label_every_resampled_frame_with_its_population():
    # started on 1, switched to 2 at stop 1; 0 rejected at the start; 2 passed at the start (not rejected)
    trial = {"outcome": "reached", "dataset": "B", "rejected_directions": [2, 0], "rejected_at_start": [0],
             "path": [{"direction": 1}, {"direction": 2}]}
    flagged = {"outcome": "failure_flagged", "dataset": "E", "rejected_directions": [0], "rejected_at_start": [0],
               "path": []}
    no_pose = {"outcome": "failure_flagged", "dataset": "D", "rejected_directions": [0], "rejected_at_start": [0],
               "path": []}
    recs = [_rec(d, s, 1.0 + d, 2.0 + s) for d in range(3) for s in range(2)]
    resampled = {0: recs, 1: [_rec(0, 0, 30.0, 60.0)], 2: [_rec(0, 0, 0, 0, ok=False)]}
    rows = table3_poses([trial, flagged, no_pose], resampled, (0.6, 0.55))
    roles = {(r["trial"], r["direction"], r["stop"]): r["table3"] for r in rows}
    assert roles == {(0, 0, 0): "rejected", (0, 0, 1): "rejected", (0, 1, 0): "selected", (0, 1, 1): "none",
                     (0, 2, 0): "none", (0, 2, 1): "selected", (1, 0, 0): "rejected", (2, 0, 0): "none"}
    assert [r["distance_m"] for r in rows if r["trial"] == 0 and r["direction"] == 0] == [0.6, 0.55]
    t3 = table3_from_trials([trial, flagged, no_pose], resampled)
    picked = [r for r in rows if r["table3"] == "rejected"]
    assert t3["rejected"]["n_frames"] == len(picked) == 3
    assert t3["rejected"]["median_trans_mm"] == pytest.approx(float(np.median([r["err_trans_mm"] for r in picked])))


def test_path_summaries_give_the_error_spread_beside_the_median():
    recs = [_rec(0, 0, float(r), float(r) / 2) for r in range(1, 11)]  # rot 1..10, trans 0.5..5
    trial = {"outcome": "reached", "dataset": "A", "selected_direction": 0, "rejected_directions": [],
             "rejected_at_start": [], "path": [{"direction": 0}], "start_ranking": [{"direction": 0, "R": 1.0}]}
    row = table3_from_trials([trial], {0: recs})["directions"][0]["paths"][0]
    assert row["p25_rot_deg"] == pytest.approx(np.percentile(np.arange(1, 11), 25))
    assert row["p90_trans_mm"] == pytest.approx(np.percentile(np.arange(1, 11) / 2, 90))
    assert row["p75_rot_deg"] > row["median_rot_deg"] > row["p25_rot_deg"]


def test_table3_error_plot_writes_a_png(tmp_path):
    from surgapp_glenoid.report import table3_error_plot
    rng = np.random.default_rng(0)
    sel = {"rot": rng.gamma(2, 0.2, 50), "trans": rng.gamma(2, 0.3, 50)}
    rej = {"rot": rng.gamma(2, 2.0, 80), "trans": np.append(rng.gamma(2, 3.0, 79), np.nan)}
    path = table3_error_plot(tmp_path / "t3.png", sel, rej, (10.0, 4.0))
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
