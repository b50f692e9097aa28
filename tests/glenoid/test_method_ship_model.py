"""scripts/glenoid_ship_model.py: the shipped model's provenance names the session file relative to the
repository (never this machine's folders), and a run that loaded its model is refused."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def _script():
    spec = importlib.util.spec_from_file_location("glenoid_ship_model", ROOT / "scripts" / "glenoid_ship_model.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run_dir(tmp_path: Path, session_file: str, loaded_from=None) -> Path:
    from surgapp_glenoid.quality import QualityPredictor
    run = tmp_path / "run"
    (run / "artifacts").mkdir(parents=True)
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(6, 200, 40), rng.uniform(0.005, 0.05, 40), rng.uniform(0.5, 6, 40)])
    y = (X[:, 0] > 60).astype(int)
    QualityPredictor().fit(X, y).save(run / "artifacts" / "svm_model.json")
    (run / "run.json").write_text(json.dumps({"plugin": "glenoid", "status": "completed", "name": "glenoid-sim",
                                              "session_file": session_file, "run_id": "r1", "seed": 11,
                                              "git_commit": {"commit": "abc", "dirty": False}, "overrides": []}))
    (run / "results.json").write_text(json.dumps({"data": {"training": {"n_train": 40, "loaded_from": loaded_from},
                                                           "conditions": {"datasets": [{"name": "B"}]}}}))
    return run


def test_provenance_names_the_session_file_relative_to_the_repository(tmp_path):
    mod = _script()
    run = _run_dir(tmp_path, str(ROOT / "sessions" / "glenoid-sim.toml"))
    out = tmp_path / "svm_model.json"
    assert mod.main([str(run), "--out", str(out)]) == 0
    prov = json.loads(out.read_text())["provenance"]
    assert prov["session_file"] == "sessions/glenoid-sim.toml"
    assert prov["seed"] == 11 and prov["training"]["n_train"] == 40
    assert mod.main([str(run), "--out", str(out)]) == 2  # never overwritten without --overwrite
    assert mod.repo_relative("/elsewhere/my-session.toml") == "my-session.toml"


def test_a_run_that_loaded_its_model_is_refused(tmp_path, capsys):
    mod = _script()
    run = _run_dir(tmp_path, "sessions/glenoid-sim.toml", loaded_from="plugins/surgapp_glenoid/svm_model.json")
    assert mod.main([str(run), "--out", str(tmp_path / "m.json")]) == 2
    assert "loaded its model" in capsys.readouterr().err


def test_the_shipped_model_names_no_absolute_path():
    prov = json.loads((ROOT / "plugins" / "surgapp_glenoid" / "svm_model.json").read_text())["provenance"]
    assert not Path(prov["session_file"]).is_absolute() and (ROOT / prov["session_file"]).is_file()


def test_the_shipped_model_records_its_scaling_and_judges_a_pose_by_its_share_of_the_target():
    """The shipped model is applied exactly as trained (its file says relative f1, the range clip and the range),
    and a pose on a target with a quarter of the texture (a quarter of the model features, a quarter of the
    inliers) is judged as the same pose on the training target."""
    from surgapp_glenoid.factors import FACTOR_NAMES
    from surgapp_glenoid.quality import QualityPredictor
    path = ROOT / "plugins" / "surgapp_glenoid" / "svm_model.json"
    doc = json.loads(path.read_text())
    assert doc["version"] == 2 and doc["factors"] == "relative" and doc["range_clip"] is True
    assert doc["train_range"] is not None and len(doc["train_model_features"]) == len(doc["train_y"])
    model = QualityPredictor.load(path, feature_names=FACTOR_NAMES, f3_clip_px=doc["f3_clip_px"])
    X, y, mf = model.training_rows()
    poor = X.copy()
    poor[:, 0] /= 4.0
    np.testing.assert_allclose(model.decision_function(poor, mf / 4.0), model.decision_function(X, mf))
    assert np.mean(model.predict(X, mf) == y) > 0.7   # it learned something on its own rows
