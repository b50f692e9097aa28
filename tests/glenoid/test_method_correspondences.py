"""The simulator's verdict on a pose's correspondences: true matches and inliers counted against a closed-form
projection, the oracle refit on the true matches, and the Table III diagnosis over selected/rejected rows."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from surgapp_glenoid.accuracy import pose_errors
from surgapp_glenoid.correspondences import TRUE_MATCH_PX, correspondence_truth, diagnose
from surgapp_glenoid.experiment import FrameDetail
from surgapp_glenoid.pipeline import PoseEstimate
from surgapp_glenoid.protocol import table3_poses
from surgapp_glenoid.records import FrameRecord

K = np.array([[615.0, 0, 322.5], [0, 613.0, 236.8], [0, 0, 1]])
DIST = np.array([-0.12, 0.08, 0.0005, -0.0003, 0.0])


def _pose(rx_deg: float, z_m: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([math.radians(rx_deg), 0.2, 0.1]))[0]
    T[:3, 3] = [-0.05, -0.04, z_m]
    return T


def _estimate(model_pts, image_pts, inliers, ok=True) -> PoseEstimate:
    n = len(image_pts)
    return PoseEstimate(ok=ok, reason="" if ok else "no pose", T_cam_target=np.eye(4), n_keypoints=n, n_matches=n,
                        inliers=np.asarray(inliers, int), image_pts=image_pts, model_pts=model_pts,
                        reproj_errors_px=np.zeros(len(inliers)), keypoints_px=image_pts, factors=np.zeros(3))


@pytest.fixture
def scene():
    rng = np.random.default_rng(5)
    model = np.column_stack([rng.uniform(0, 0.12, 40), rng.uniform(0, 0.09, 40), np.zeros(40)])
    T = _pose(160.0, 0.45)
    proj = cv2.projectPoints(model, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, DIST)[0].reshape(-1, 2)
    image = proj + rng.normal(0, 0.3, proj.shape)
    wrong = np.arange(30, 40)  # ten matches moved well beyond the true-match radius
    image[wrong] += rng.choice([-1, 1], (10, 2)) * rng.uniform(3 * TRUE_MATCH_PX, 40, (10, 2))
    return model, image, T


def test_true_matches_and_inliers_are_counted_against_the_true_projection(scene):
    model, image, T = scene
    inliers = list(range(0, 20)) + [30, 31, 32]  # 20 true + 3 wrong
    ct = correspondence_truth(_estimate(model, image, inliers), T, K, DIST, K, DIST)
    assert (ct.n_matches, ct.n_true_matches, ct.n_inliers, ct.n_true_inliers) == (40, 30, 23, 20)
    # the oracle refits on the 30 true matches only (0.3 px noise): close to the truth; with the three wrong
    # matches in, the same refit is off by far more
    assert ct.oracle_rot_deg < 0.5 and ct.oracle_trans_mm < 1.0
    ok, r, t = cv2.solvePnP(model[:33], image[:33], K, DIST, flags=cv2.SOLVEPNP_SQPNP)
    T_bad = np.eye(4)
    T_bad[:3, :3], T_bad[:3, 3] = cv2.Rodrigues(r)[0], t.ravel()
    assert pose_errors(T_bad, T)[1] > 2 * ct.oracle_trans_mm


def test_oracle_keeps_the_pipelines_calibration_error(scene):
    model, image, T = scene
    K_bad = K.copy()
    K_bad[0, 2] += 15.0  # principal point 15 px off
    exact = correspondence_truth(_estimate(model, image, []), T, K, DIST, K, DIST)
    biased = correspondence_truth(_estimate(model, image, []), T, K, DIST, K_bad, DIST)
    assert biased.n_true_matches == exact.n_true_matches == 30
    assert biased.oracle_trans_mm > 5 * exact.oracle_trans_mm + 1.0


def test_without_a_pose_or_enough_true_matches(scene):
    model, image, T = scene
    failed = correspondence_truth(_estimate(model, image, [1, 2, 3], ok=False), T, K, DIST, K, DIST)
    assert failed.n_inliers == failed.n_true_inliers == 0 and failed.n_true_matches == 30
    few = correspondence_truth(_estimate(model[25:], image[25:], []), T, K, DIST, K, DIST)  # 5 true, 10 wrong
    assert few.n_true_matches == 5 and math.isnan(few.oracle_rot_deg) and math.isnan(few.oracle_trans_mm)


def _row(role, inl, true_inl, rot, trans, ok=True):
    return {"table3": role, "ok": ok, "n_inliers": inl, "n_true_inliers": true_inl, "err_rot_deg": rot,
            "err_trans_mm": trans, "oracle_rot_deg": rot / 2, "oracle_trans_mm": trans / 2}


def test_diagnosis_separates_false_consensus_from_poorly_constrained_true_inliers():
    rows = [_row("selected", 80, 80, 0.3, 1.0), _row("selected", 60, 58, 0.5, 1.5),
            _row("rejected", 8, 8, 15.0, 30.0),     # gross on true inliers: poorly constrained
            _row("rejected", 9, 2, 40.0, 90.0),     # gross on a false consensus
            _row("rejected", 30, 30, 2.0, 5.0), _row("rejected", 60, 60, 1.0, 2.0),
            _row("rejected", 0, 0, math.nan, math.nan, ok=False)]
    dg = diagnose(rows)
    sel, rej = dg["selected"], dg["rejected"]
    assert sel["poses"] == 2 and sel["all_inliers_true_pct"] == pytest.approx(50.0) and sel["gross_pct"] == 0.0
    assert rej["poses"] == 4
    assert rej["all_inliers_true_pct"] == pytest.approx(75.0)
    assert rej["majority_wrong_inliers_pct"] == pytest.approx(25.0)
    assert rej["gross_pct"] == pytest.approx(50.0) and rej["gross_all_inliers_true_pct"] == pytest.approx(50.0)
    assert rej["gross_median_inliers"] == pytest.approx(8.5)
    assert rej["median_rot_deg"] == pytest.approx(8.5) and rej["oracle_median_rot_deg"] == pytest.approx(4.25)
    bins = {b["inliers"]: b["poses"] for b in rej["by_inliers"]}
    assert bins == {"0-9": 2, "20-49": 1, ">=50": 1}


def test_table3_poses_carry_each_frames_correspondence_truth(scene):
    model, image, T = scene
    trial = {"outcome": "reached", "dataset": "A", "rejected_directions": [0], "rejected_at_start": [0],
             "path": [{"direction": 1}]}
    recs = [FrameRecord("A", "SIFT-EPnP", 200, d, 0, 0, True, True, 20.0, 5.0, 1.0, 1.0 + d, 2.0, True)
            for d in (0, 1)]
    truths = [correspondence_truth(_estimate(model, image, inl), T, K, DIST, K, DIST)
              for inl in (list(range(12)), [30, 31, 32, 33, 0, 1])]
    details = [FrameDetail(200, d, 0, 0, "SIFT-EPnP", 0.0, 0.0, 40, 40, "", None, 0.0, truths[d]) for d in (0, 1)]
    rows = table3_poses([trial], {0: recs}, (0.6,), {0: details})
    by_dir = {r["direction"]: r for r in rows}
    assert (by_dir[0]["table3"], by_dir[0]["n_inliers"], by_dir[0]["n_true_inliers"]) == ("rejected", 12, 12)
    assert (by_dir[1]["table3"], by_dir[1]["n_inliers"], by_dir[1]["n_true_inliers"]) == ("selected", 6, 2)
    dg = diagnose(rows)
    assert dg["rejected"]["all_inliers_true_pct"] == 100.0 and dg["selected"]["majority_wrong_inliers_pct"] == 100.0
    # without details the rows stay as before (no truth columns)
    assert "n_inliers" not in table3_poses([trial], {0: recs}, (0.6,))[0]
