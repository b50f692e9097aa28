"""Pose pipeline against closed-form renders with exact ground truth."""

import numpy as np
import pytest

from surgapp.errors import ConfigError
from surgapp_glenoid.accuracy import pose_errors
from surgapp_glenoid.pipeline import CONFIGURATIONS, PoseConfig, PosePipeline
from surgapp_glenoid.target_model import build_target_model

VIEWS = [(8.0, -12.0), (-15.0, 6.0), (18.0, 14.0), (-6.0, -20.0), (12.0, 3.0)]  # (tilt, yaw) degrees


def _errors(pipe, synth, texture, views, distance=0.4):
    out = []
    for tilt, yaw in views:
        T = synth.look_at(distance, tilt, yaw, synth.centre)
        est = pipe.estimate(synth.render(texture, synth.width_m, T), synth.K, np.zeros(5))
        assert est.ok, est.reason
        out.append((*pose_errors(est.T_cam_target, T), est.factors[2]))
    return np.array(out)


@pytest.mark.parametrize("name", ["SIFT-SQPnP", "KAZE-SQPnP"])
def test_sqpnp_recovers_exact_pose(name, models, synth, ihc_bgr):
    cfg = PoseConfig.from_name(name)
    err = _errors(PosePipeline(models[cfg.detector], cfg), synth, ihc_bgr, VIEWS)
    assert np.all(err[:, 0] < 0.5), err   # degrees
    assert np.all(err[:, 1] < 1.0), err   # millimetres


@pytest.mark.parametrize("name", ["SIFT-EPnP", "KAZE-EPnP"])
def test_epnp_is_accurate_or_flagged_by_f3(name, models, synth, ihc_bgr):
    """OpenCV's EPnP on exactly planar points (its final refit on all inliers) often returns a good
    rotation with a translation tens of mm off (opencv/opencv#22351); the paper's f3 (inlier
    reprojection error) exposes exactly those, so every pose is either accurate or flagged."""
    cfg = PoseConfig.from_name(name)
    err = _errors(PosePipeline(models[cfg.detector], cfg), synth, ihc_bgr, VIEWS)
    good = (err[:, 0] < 1.0) & (err[:, 1] < 2.0)   # EPnP is less precise than SQPnP on a plane
    assert good.sum() >= 2, err
    assert np.all(err[~good, 2] > 2 * np.median(err[good, 2])), err


@pytest.mark.parametrize("detector", ["AKAZE", "ORB"])
def test_other_detectors_work(detector, models, synth, ihc_bgr):
    cfg = PoseConfig(detector, "SQPnP")
    err = _errors(PosePipeline(models[detector], cfg), synth, ihc_bgr, VIEWS[:2])
    assert np.all(err[:, 0] < 2.0) and np.all(err[:, 1] < 3.0), err


def test_estimate_contents_are_consistent(models, synth, ihc_bgr):
    import cv2
    cfg = PoseConfig("SIFT", "SQPnP")
    T = synth.look_at(0.45, 10, -5, synth.centre)
    est = PosePipeline(models["SIFT"], cfg).estimate(synth.render(ihc_bgr, synth.width_m, T), synth.K, None)
    assert est.ok and est.reason == ""
    assert est.n_matches == len(est.image_pts) == len(est.model_pts) <= est.n_keypoints == len(est.keypoints_px)
    assert est.n_inliers == len(est.reproj_errors_px) and est.n_inliers > 50
    # inliers' matched model points project (true pose) onto their image points: matches are correct
    rvec = cv2.Rodrigues(T[:3, :3])[0]
    proj, _ = cv2.projectPoints(est.inlier_model_pts, rvec, T[:3, 3], synth.K, None)
    assert np.median(np.linalg.norm(proj.reshape(-1, 2) - est.inlier_image_pts, axis=1)) < 0.5
    assert est.factors[0] == est.n_inliers
    assert set(est.timings) >= {"detect", "match", "ransac", "factors"} and all(v >= 0 for v in est.timings.values())


def test_ratio_test_skips_near_duplicate_model_points(ihc_bgr, synth):
    """A model holding every descriptor twice (two identical scales): the plain ratio test sees
    d1 == d2 and rejects everything; the separation rule compares with a different target point."""
    model = build_target_model(ihc_bgr, synth.width_m, "SIFT", scales=(0.5, 0.5))
    T = synth.look_at(0.4, 5, 5, synth.centre)
    image = synth.render(ihc_bgr, synth.width_m, T)
    plain = PosePipeline(model, PoseConfig("SIFT", "SQPnP", min_separation_m=0.0)).estimate(image, synth.K)
    fixed = PosePipeline(model, PoseConfig("SIFT", "SQPnP")).estimate(image, synth.K)
    assert plain.n_matches < 5
    assert fixed.ok and fixed.n_matches > 50
    rot, trans = pose_errors(fixed.T_cam_target, T)
    assert rot < 0.5 and trans < 1.0


def test_blank_image_gives_no_pose_with_reason(models, synth):
    est = PosePipeline(models["SIFT"], PoseConfig()).estimate(np.full((480, 640, 3), 90, np.uint8), synth.K)
    assert not est.ok and "matches" in est.reason
    assert np.all(np.isnan(est.T_cam_target)) and np.all(np.isnan(est.factors))


def test_sanity_checks_reject_implausible_poses(models):
    pipe = PosePipeline(models["SIFT"], PoseConfig())
    good = np.eye(4)
    good[:3, 3] = [-0.07, -0.07, 0.4]
    assert pipe._sanity(good, 50) == ""
    far = good.copy()
    far[:3, 3] = [0, 0, 1e57]
    assert "distance" in pipe._sanity(far, 50)
    assert "non-finite" in pipe._sanity(np.full((4, 4), np.nan), 50)
    behind = good.copy()
    behind[2, 3] = -0.4
    assert "behind" in pipe._sanity(behind, 50)
    flipped = good.copy()
    flipped[:3, :3] = np.diag([1.0, -1.0, -1.0])   # seen from the back of the print
    flipped[:3, 3] = [-0.07, 0.07, 0.4]
    assert "from behind" in pipe._sanity(flipped, 50)
    assert "inliers" in pipe._sanity(good, 3)


def test_config_names_and_errors(models):
    assert [PoseConfig.from_name(n).name for n in CONFIGURATIONS] == list(CONFIGURATIONS)
    assert PoseConfig.from_name("sift-sqnp").name == "SIFT-SQPnP"   # the paper's spelling
    with pytest.raises(ConfigError, match="unknown feature detector"):
        PoseConfig("SURF")
    with pytest.raises(ConfigError, match="PnP"):
        PoseConfig("SIFT", "DLT")
    with pytest.raises(ConfigError, match="built with SIFT"):
        PosePipeline(models["SIFT"], PoseConfig("KAZE"))


def test_deterministic_and_same_after_model_file_round_trip(models, synth, ihc_bgr, tmp_path):
    """Same image, same result (sweeps must not depend on the executor); a saved model behaves the same."""
    from surgapp_glenoid.target_model import TargetModel
    T = synth.look_at(0.5, -8, 12, synth.centre)
    image = synth.render(ihc_bgr, synth.width_m, T)
    cfg = PoseConfig("SIFT", "EPnP")
    first = PosePipeline(models["SIFT"], cfg).estimate(image, synth.K)
    loaded = TargetModel.load(models["SIFT"].save(tmp_path / "m.npz"))
    again = PosePipeline(loaded, cfg).estimate(image, synth.K)
    np.testing.assert_array_equal(first.T_cam_target, again.T_cam_target)
    np.testing.assert_array_equal(first.inliers, again.inliers)
    np.testing.assert_array_equal(first.factors, again.factors)


def test_exact_separation_ratio_test_matches_opencv_brute_force_oracle(models, synth, ihc_bgr):
    """The matrix-product matcher gives what OpenCV's BFMatcher over the whole model gives when the
    second neighbour is the nearest descriptor of a model point >= min_separation_m from the first."""
    import cv2
    pipe = PosePipeline(models["SIFT"], PoseConfig("SIFT", "SQPnP"))
    image = synth.render(ihc_bgr, synth.width_m, synth.look_at(0.45, 12, -8, synth.centre))
    _, desc = cv2.SIFT_create(nfeatures=2000, enable_precise_upscale=True).detectAndCompute(
        cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), None)
    model = models["SIFT"]
    rows = cv2.BFMatcher(cv2.NORM_L2).knnMatch(desc, np.ascontiguousarray(model.descriptors), k=model.n_features)
    want_q, want_m = [], []
    for i, row in enumerate(rows):
        first = row[0]
        p1 = model.points_m[first.trainIdx]
        second = next(m for m in row[1:] if np.linalg.norm(model.points_m[m.trainIdx] - p1) >= 0.003)
        if first.distance < 0.75 * second.distance:
            want_q.append(i)
            want_m.append(first.trainIdx)
    got_q, got_m = pipe._match(desc)
    assert len(want_q) > 50
    # float ties / last-digit differences may flip a match sitting exactly at the ratio
    assert len(set(zip(got_q, got_m)) ^ set(zip(want_q, want_m))) <= 2


@pytest.mark.parametrize("detector", ["SIFT", "ORB"])
def test_shared_features_give_the_same_estimates_as_separate_runs(detector, models, synth, ihc_bgr):
    """EPnP and SQPnP configurations of one detector share detection + matching (experiment units
    compute them once per image): each estimate equals the configuration's own estimate()."""
    image = synth.render(ihc_bgr, synth.width_m, synth.look_at(0.42, -9, 11, synth.centre))
    epnp = PosePipeline(models[detector], PoseConfig(detector, "EPnP"))
    sqpnp = PosePipeline(models[detector], PoseConfig(detector, "SQPnP"))
    assert epnp.feature_key == sqpnp.feature_key
    shared = epnp.features(image)
    for pipe in (epnp, sqpnp):
        alone, from_shared = pipe.estimate(image, synth.K), pipe.estimate_from(shared, synth.K)
        assert alone.ok and from_shared.ok
        np.testing.assert_array_equal(alone.T_cam_target, from_shared.T_cam_target)
        np.testing.assert_array_equal(alone.inliers, from_shared.inliers)
        np.testing.assert_array_equal(alone.image_pts, from_shared.image_pts)
        np.testing.assert_array_equal(alone.factors, from_shared.factors)
    assert PosePipeline(models[detector], PoseConfig(detector, "EPnP", ratio=0.7)).feature_key != epnp.feature_key
