"""SVM pose-quality predictor: sklearn as oracle, JSON round trip, layout checks, stratified split."""

import json

import numpy as np
import pytest
from sklearn.svm import SVC

from surgapp.errors import ConfigError
from surgapp_glenoid.factors import FACTOR_NAMES
from surgapp_glenoid.quality import QualityModelError, QualityPredictor, stratified_training_split


def _factor_data(n=400, seed=0):
    """Accurate poses: many inliers, wide spread, small reprojection error; inaccurate the opposite."""
    rng = np.random.default_rng(seed)
    y = (rng.random(n) < 0.75).astype(int)
    f1 = np.where(y, rng.normal(200, 50, n), rng.normal(40, 20, n)).clip(6, None)
    f2 = np.where(y, rng.normal(25, 5, n), rng.normal(12, 5, n)).clip(0, None)
    f3 = np.where(y, rng.normal(0.5, 0.2, n), rng.normal(3.0, 2.0, n)).clip(0, None)
    return np.column_stack([f1, f2, f3]), y


def test_matches_sklearn_svc_and_separates():
    X, y = _factor_data()
    pred = QualityPredictor(f3_clip_px=6.0).fit(X[:300], y[:300])
    oracle = SVC(kernel="rbf", C=1.0, gamma="scale").fit(np.c_[X[:300, :2], X[:300, 2].clip(None, 6.0)], y[:300])
    Xt = np.c_[X[300:, :2], X[300:, 2].clip(None, 6.0)]
    np.testing.assert_allclose(pred.decision_function(X[300:]), oracle.decision_function(Xt))
    np.testing.assert_array_equal(pred.predict(X[300:]), oracle.predict(Xt))
    labels, dec = pred.predict_with_decision(X[300:])
    np.testing.assert_array_equal(labels, pred.predict(X[300:]))
    assert np.mean(labels == y[300:]) > 0.85


def test_standardized_variant_differs_and_works():
    X, y = _factor_data()
    raw = QualityPredictor().fit(X, y)
    std = QualityPredictor(standardize=True).fit(X, y)
    assert std.variant == "standardized" and raw.variant == "raw"
    assert not np.allclose(raw.decision_function(X), std.decision_function(X))
    assert np.mean(std.predict(X) == y) > 0.85


def test_raw_factors_make_the_svm_an_inlier_cut_standardized_ones_see_the_spread():
    """The case that decided glenoid-sim's svm_factors: accuracy set by the inliers' spread f2 (a narrow strip of
    target gives a poorly conditioned pose) while the inlier count f1 varies several-fold from frame to frame and
    only weakly goes with accuracy.  Unscaled, f1's range sets the RBF width and f2 hardly moves the kernel."""
    rng = np.random.default_rng(3)
    n = 600
    y = (rng.random(n) < 0.5).astype(int)
    f2 = np.where(y, rng.uniform(18, 36, n), rng.uniform(6, 14, n))       # wide spread vs a narrow strip (mm)
    f1 = np.exp(rng.uniform(np.log(30), np.log(400), n)) * np.where(y, 1.0, 0.7)
    f3 = rng.uniform(0.3, 1.0, n)
    X = np.column_stack([f1, f2, f3])
    tr, te = np.arange(0, n, 5), np.setdiff1d(np.arange(n), np.arange(0, n, 5))  # a 20 % training split
    raw = QualityPredictor(f3_clip_px=6.0).fit(X[tr], y[tr])
    std = QualityPredictor(standardize=True, f3_clip_px=6.0).fit(X[tr], y[tr])
    accurate_few = te[(f1[te] < 80) & (y[te] == 1)]     # an accurate frame that happened to keep few inliers
    strip_many = te[(f1[te] > 80) & (y[te] == 0)]       # a narrow strip with many inliers
    assert np.mean(std.predict(X[te]) == y[te]) > 0.95
    assert np.mean(raw.predict(X[te]) == y[te]) < 0.92
    assert std.predict(X[accurate_few]).mean() > 0.95 and raw.predict(X[accurate_few]).mean() < 0.9
    assert std.predict(X[strip_many]).mean() < 0.05 and raw.predict(X[strip_many]).mean() > 0.1


def test_standardized_variant_judges_factors_beyond_the_training_range_as_its_edge():
    """Far from its training rows an RBF SVM's decision is its intercept: a pose with more inliers than any training
    pose must score as the most inliers seen, not as "no information" (the raw variant stays the paper's SVM)."""
    X, y = _factor_data()
    std = QualityPredictor(standardize=True, f3_clip_px=6.0).fit(X, y)
    best = X[np.argmax(X[:, 0])].copy()
    far = best.copy()
    far[0] = 5 * best[0]
    assert std.decision_function(far[None])[0] == pytest.approx(std.decision_function(best[None])[0])
    assert std.predict(far[None])[0] == 1
    svc = SVC(kernel="rbf", C=1.0, gamma="scale").fit(np.c_[(X - X.mean(0)) / X.std(0)], y)
    assert svc.decision_function(((far - X.mean(0)) / X.std(0))[None])[0] == pytest.approx(svc.intercept_[0], abs=0.05)


def test_f3_is_clipped_before_the_svm():
    X, y = _factor_data()
    pred = QualityPredictor(f3_clip_px=6.0).fit(X, y)
    far = X[:5].copy()
    far[:, 2] = 1e6
    at_clip = X[:5].copy()
    at_clip[:, 2] = 6.0
    np.testing.assert_allclose(pred.decision_function(far), pred.decision_function(at_clip))


@pytest.mark.parametrize("scaling", ["raw", "standardized", "relative"])
def test_json_round_trip_reproduces_decisions_and_records_the_scaling(tmp_path, scaling):
    X, y = _factor_data()
    mf = np.where(np.arange(len(y)) % 2, 600.0, 2400.0)   # rows from two targets
    pred = QualityPredictor.with_scaling(scaling, f3_clip_px=6.0).fit(X, y, mf if scaling == "relative" else None)
    path = pred.save(tmp_path / "svm.json")
    doc = json.loads(path.read_text())
    assert doc["feature_names"] == list(FACTOR_NAMES)
    assert doc["factors"] == scaling and doc["range_clip"] == (scaling != "raw")
    assert (doc["train_range"] is None) == (scaling == "raw") and doc["relative_f1"] == (scaling == "relative")
    back = QualityPredictor.load(path, f3_clip_px=6.0)
    args = (X, mf) if scaling == "relative" else (X,)
    np.testing.assert_array_equal(back.decision_function(*args), pred.decision_function(*args))
    assert back.variant == scaling and back.range_clip == pred.range_clip and back.C == 1.0
    far = X[np.argmax(X[:, 0])].copy()
    far[0] *= 5   # beyond the training range: the clip must act on the loaded model exactly as trained
    np.testing.assert_array_equal(back.decision_function(far[None], *args[1:2] and [2400.0]),
                                  pred.decision_function(far[None], *args[1:2] and [2400.0]))


def test_the_range_clip_is_applied_as_the_file_says(tmp_path):
    """A standardized model saved without the clip is loaded without it, one with the clip with it; a file whose
    recorded range was edited, or an old (version 1) standardized file that does not record the clip, is refused."""
    X, y = _factor_data()
    far = X[np.argmax(X[:, 0])].copy()
    far[0] *= 5
    unclipped = QualityPredictor(standardize=True, range_clip=False, f3_clip_px=6.0).fit(X, y)
    clipped = QualityPredictor(standardize=True, f3_clip_px=6.0).fit(X, y)
    assert unclipped.decision_function(far[None])[0] != pytest.approx(clipped.decision_function(far[None])[0])
    for pred, name in ((unclipped, "u.json"), (clipped, "c.json")):
        back = QualityPredictor.load(pred.save(tmp_path / name))
        assert back.range_clip == pred.range_clip
        assert back.decision_function(far[None])[0] == pytest.approx(pred.decision_function(far[None])[0])
    doc = json.loads((tmp_path / "c.json").read_text())
    doc["train_range"][1][0] *= 2
    (tmp_path / "edited.json").write_text(json.dumps(doc))
    with pytest.raises(QualityModelError, match="training range does not match"):
        QualityPredictor.load(tmp_path / "edited.json")
    doc = json.loads((tmp_path / "c.json").read_text())
    doc["version"] = 1
    (tmp_path / "v1.json").write_text(json.dumps(doc))
    with pytest.raises(QualityModelError, match="version-1 model on standardized factors"):
        QualityPredictor.load(tmp_path / "v1.json")


def test_relative_f1_carries_a_model_to_a_target_with_less_texture():
    """The case that decided the shipped model's factors: accuracy set by the spread f2 and by the share of the
    target's features recovered; a target with a quarter of the texture gives a quarter of the inliers in the same
    view.  Trained on the rich target, the count-based SVM calls the poor target's accurate poses inaccurate; the
    relative f1 (inliers / target model features) judges both targets alike.  Closed-form data, no simulation."""
    rng = np.random.default_rng(4)
    n = 800
    y = (rng.random(n) < 0.5).astype(int)
    share = np.where(y, rng.uniform(0.04, 0.12, n), rng.uniform(0.005, 0.03, n))   # of the target's features
    f2 = np.where(y, rng.uniform(12, 30, n), rng.uniform(6, 24, n))              # a weaker cue (mm)
    f3 = rng.uniform(0.3, 1.0, n)
    rich, poor = 2400.0, 600.0
    X_rich = np.column_stack([share * rich, f2, f3])
    X_poor = np.column_stack([share * poor, f2, f3])
    tr = np.arange(0, n, 5)
    counts = QualityPredictor(standardize=True, f3_clip_px=6.0).fit(X_rich[tr], y[tr])
    relative = QualityPredictor.with_scaling("relative", f3_clip_px=6.0).fit(X_rich[tr], y[tr], rich)
    te = np.setdiff1d(np.arange(n), tr)
    # on the training target, the relative f1 is the count over a constant: z-scored, the same SVM
    np.testing.assert_allclose(relative.decision_function(X_rich[te], rich), counts.decision_function(X_rich[te]))
    accurate_poor = te[y[te] == 1]
    assert counts.predict(X_poor[accurate_poor]).mean() < 0.5
    assert relative.predict(X_poor[accurate_poor], poor).mean() > 0.9
    assert np.mean(relative.predict(X_poor[te], poor) == y[te]) > 0.9 > np.mean(counts.predict(X_poor[te]) == y[te])
    with pytest.raises(ConfigError, match="target model's size"):
        relative.predict(X_poor[:3])


def test_layout_and_clip_mismatch_are_refused(tmp_path):
    X, y = _factor_data()
    path = QualityPredictor(f3_clip_px=6.0).fit(X, y).save(tmp_path / "svm.json")
    with pytest.raises(QualityModelError, match="trained on features .* retrain"):
        QualityPredictor.load(path, feature_names=("f1_inliers", "f2_spread_m", "f3_reproj_px"))
    with pytest.raises(QualityModelError, match="clipped at 6.0 px .* 8.0 px"):
        QualityPredictor.load(path, f3_clip_px=8.0)
    other = QualityPredictor(feature_names=("a", "b")).fit(X[:, :2], y).save(tmp_path / "two.json")
    with pytest.raises(QualityModelError, match=r"\['a', 'b'\]"):
        QualityPredictor.load(other)


def test_tampered_or_bad_files_are_refused(tmp_path):
    X, y = _factor_data()
    path = QualityPredictor().fit(X, y).save(tmp_path / "svm.json")
    doc = json.loads(path.read_text())
    doc["train_y"] = [1 - v for v in doc["train_y"]]
    (tmp_path / "tampered.json").write_text(json.dumps(doc))
    with pytest.raises(QualityModelError, match="does not reproduce"):
        QualityPredictor.load(tmp_path / "tampered.json")
    with pytest.raises(QualityModelError, match="does not exist"):
        QualityPredictor.load(tmp_path / "nope.json")
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(QualityModelError, match="not a JSON"):
        QualityPredictor.load(tmp_path / "junk.json")
    (tmp_path / "other.json").write_text('{"format": "something else"}')
    with pytest.raises(QualityModelError, match="not a version-2"):
        QualityPredictor.load(tmp_path / "other.json")
    narrow = dict(json.loads(path.read_text()))
    narrow["probe_X"] = [row[:2] for row in narrow["probe_X"]]
    (tmp_path / "narrow.json").write_text(json.dumps(narrow))
    with pytest.raises(QualityModelError, match="malformed SVM model file .*3 columns"):
        QualityPredictor.load(tmp_path / "narrow.json")
    (tmp_path / "nan.json").write_text(path.read_text().replace("[", "[NaN, ", 1))
    with pytest.raises(QualityModelError, match="NaN is not a JSON number"):
        QualityPredictor.load(tmp_path / "nan.json")


def test_bad_training_and_prediction_input():
    X, y = _factor_data()
    with pytest.raises(ConfigError, match="both classes"):
        QualityPredictor().fit(X[y == 1], y[y == 1])
    with pytest.raises(ConfigError, match="not trained"):
        QualityPredictor().predict(X)
    pred = QualityPredictor().fit(X, y)
    with pytest.raises(ValueError, match="3 columns"):
        pred.predict(X[:, :2])
    with pytest.raises(ValueError, match="NaN"):
        pred.predict(np.array([[np.nan, 1.0, 1.0]]))


def test_stratified_split_keeps_class_ratio_and_is_seeded():
    y = np.r_[np.ones(800, int), np.zeros(200, int)]
    train, test = stratified_training_split(y, 0.2, seed=5)
    assert len(train) == 200 and len(test) == 800 and not set(train) & set(test)
    assert y[train].mean() == pytest.approx(0.8) and y[test].mean() == pytest.approx(0.8)
    again, _ = stratified_training_split(y, 0.2, seed=5)
    other, _ = stratified_training_split(y, 0.2, seed=6)
    np.testing.assert_array_equal(train, again)
    assert not np.array_equal(train, other)
    with pytest.raises(ConfigError, match="class counts"):
        stratified_training_split(np.ones(10), 0.2, 0)


def test_relative_model_without_target_sizes_is_refused_clearly(tmp_path):
    """A relative model asked about a target of no features, or a relative file that lost its training rows'
    target sizes: a one-line error (naming the file), not a traceback."""
    X, y = _factor_data()
    pred = QualityPredictor.with_scaling("relative", f3_clip_px=6.0).fit(X, y, np.full(len(y), 2400.0))
    with pytest.raises(ConfigError, match="positive numbers"):
        pred.decision_function(X[:3], 0.0)
    doc = json.loads(pred.save(tmp_path / "svm.json").read_text())
    del doc["train_model_features"]
    (tmp_path / "lost.json").write_text(json.dumps(doc))
    with pytest.raises(QualityModelError, match="lost.json is a malformed SVM model file"):
        QualityPredictor.load(tmp_path / "lost.json", f3_clip_px=6.0)
