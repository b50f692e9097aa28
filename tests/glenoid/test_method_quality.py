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


@pytest.mark.parametrize("standardize", [False, True])
def test_json_round_trip_reproduces_decisions(tmp_path, standardize):
    X, y = _factor_data()
    pred = QualityPredictor(standardize=standardize, f3_clip_px=6.0).fit(X, y)
    path = pred.save(tmp_path / "svm.json")
    text = path.read_text()
    assert json.loads(text)["feature_names"] == list(FACTOR_NAMES)
    back = QualityPredictor.load(path, f3_clip_px=6.0)
    np.testing.assert_array_equal(back.decision_function(X), pred.decision_function(X))
    assert back.standardize == standardize and back.C == 1.0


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
    with pytest.raises(QualityModelError, match="not a version-1"):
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
