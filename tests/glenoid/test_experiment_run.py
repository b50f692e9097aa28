"""A tiny glenoid run end to end through the session runner: results.json keys, artifacts, the recording
read back, consistency of the tables with the frame records, and bad input failing fast and clearly; reusing the
run's sampling reproduces its tables."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from surgapp.session.config import load_session
from surgapp.session.runner import run_session
from surgapp_glenoid.navigation import FAILURE_FLAGGED, REACHED
from surgapp_glenoid.protocol import TRAIN_ALL, training_cell
from surgapp_glenoid.records import FrameRecord, read_csv, to_arrays

SESSIONS = Path(__file__).resolve().parents[2] / "sessions"
TINY = ["params.datasets=[\"A\"]", "params.configurations=[\"SIFT-EPnP\"]", "params.train_dataset=\"A\"",
        "params.train_configuration=\"SIFT-EPnP\"", "params.layer_first_m=0.40", "params.layer_last_m=0.55",
        "params.layer_spacing_m=0.15", "params.grid=3", "params.frames_per_position=4",
        "params.nav_datasets=[\"A\"]", "params.nav_glare_direction=[0]", "params.nav_conditions=[\"lighting\"]",
        "params.nav_directions=[[0.0, 0.0], [5.0, -5.0]]",
        "params.nav_start_m=0.55", "params.nav_goal_m=0.45", "params.nav_frames=2", "params.nav_resample_frames=1",
        "params.executor=\"process\"", "params.batch_positions=9", "params.nav_threshold=0.5",
        # the 640 x 480 preset (glenoid-sim's 960 x 720 would double the run's time)
        "devices.camera.width=640", "devices.camera.height=480", "devices.camera.fx=615.0",
        "devices.camera.fy=613.0", "devices.camera.cx=322.5", "devices.camera.cy=236.8"]


def _entities(path: Path) -> dict[str, set[str]]:
    """Entity path -> component columns present in the recording."""
    out: dict[str, set[str]] = {}
    for chunk in rr.chunk.RrdReader(str(path)).stream().to_chunks():
        out.setdefault(str(chunk.entity_path), set()).update(chunk.to_record_batch().schema.names)
    return out


def _texts(path: Path) -> list[tuple[str, str]]:
    rows = []
    for chunk in rr.chunk.RrdReader(str(path)).stream().to_chunks():
        if str(chunk.entity_path) != "/glenoid/events":
            continue
        b = chunk.to_record_batch()
        if "TextLog:text" in b.schema.names:
            texts = b.column("TextLog:text").to_pylist()
            levels = b.column("TextLog:level").to_pylist() if "TextLog:level" in b.schema.names else [None] * len(texts)
            rows += [(str(t[0] if isinstance(t, list) else t), str(l[0] if isinstance(l, list) else l))
                     for t, l in zip(texts, levels) if t is not None]
    return rows


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("glenoid") / "run"
    outcome = run_session(load_session(SESSIONS / "glenoid-sim.toml", TINY), out=out)
    return outcome, out


@pytest.mark.slow
def test_tiny_run_results_and_tables_match_the_frame_records(tiny_run):
    outcome, out = tiny_run
    assert outcome.status == "completed", outcome.error
    doc = json.loads((out / "results.json").read_text())
    data = doc["data"]
    for key in ("table1", "table2", "table3", "navigation", "summary"):
        assert key in data
    recs = read_csv(out / "artifacts" / "frames.csv")
    assert len(recs) == 2 * 9 * 4  # layers x positions x frames, unreachable ones included
    held_out = [r for r in recs if r.ok and not r.in_training]
    row = data["table1"][0]
    assert (row["configuration"], row["dataset"]) == ("SIFT-EPnP", "A")
    assert row["n_baseline"] == len(held_out)
    assert row["median_rot_deg_baseline"] == pytest.approx(float(np.median([r.err_rot_deg for r in held_out])))
    kept = [r for r in held_out if r.predicted == 1]
    assert row["n_filtered"] == len(kept)
    assert set(data["table2"][0]) >= {"configuration", "dataset", "matched_recall", "precision_wrg", "precision_ours"}
    assert set(data["summary"]) >= {"table1_mean_rot_reduction", "table1_mean_trans_reduction",
                                    "table2_mean_precision_gain"}
    # Conditions and error sources are reported; the ArUco grid ground truth is checked against the simulator.
    cond = data["conditions"]
    assert cond["datasets"][0]["name"] == "A" and cond["error_sources"]["ground_truth"] == "grid"
    assert cond["reachable_positions"] + len(cond["unreachable"]) == 18
    # The board is registered from many views and graded against the simulator; the run warns (report and
    # results) exactly when a dataset's grid is outside the limits a ground truth must meet.
    gt = data["ground_truth"]
    a = gt["per_dataset"]["A"]
    assert a["sources"] == {"grid": a["positions"]} and a["registration"]["n_frames"] >= 6
    assert bool(gt["warnings"]) == (not _within_limits(a))
    assert ("Warning" in (out / "artifacts" / "report.md").read_text()) == (not _within_limits(a))
    for name in ("report.md", "table1.csv", "table2.csv", "positions.csv", "fig4_A_SIFT-EPnP.png",
                 "navigation_trial0_A.png", "svm_model.json", "table3_poses.csv", "navigation_frames_trial0.csv"):
        assert (out / "artifacts" / name).is_file(), name


def _within_limits(ds: dict) -> bool:
    return ds["median_rot_deg"] <= 0.5 and ds["median_trans_mm"] <= 1.0 and ds["p90_trans_mm"] <= 2.0


@pytest.mark.slow
def test_tiny_run_ground_truth_is_within_the_limits(tiny_run):
    """The registered grid (views at two camera rolls, protocol.REGISTRATION_ROLLS_DEG) is within the limits a
    ground truth must meet; registered from unrolled views it was 1.15 mm off here (the calibration's
    principal-point error times the 0.4 m distance)."""
    _, out = tiny_run
    gt = json.loads((out / "results.json").read_text())["data"]["ground_truth"]
    a = gt["per_dataset"]["A"]
    assert _within_limits(a), a
    assert a["registration"]["n_views"] == 18 and not gt["warnings"]


@pytest.mark.slow
def test_tiny_run_navigation_follows_its_R_values(tiny_run):
    outcome, out = tiny_run
    nav = outcome.results["navigation"]
    assert len(nav) == 1
    t = nav[0]
    assert t["outcome"] in (REACHED, FAILURE_FLAGGED)
    training = outcome.results["training"]  # the session's svm_factors, or the loaded model file's scaling
    loaded = json.loads(Path(training["loaded_from"]).read_text()) if training["loaded_from"] else None
    session = tomllib.loads((SESSIONS / "glenoid-sim.toml").read_text())["params"]["svm_factors"]
    # a version-1 file (no "factors" key) is raw: version-1 standardized files are refused
    assert training["factors"] == (loaded.get("factors", "raw") if loaded else session)
    starts = {s["direction"]: s["R"] for s in t["R_at_stops"] if s["stop"] == 0}
    assert set(starts) == {0, 1}
    # every stop's R is the share of its frames (navigation_frames_trial0.csv) the SVM predicted accurate
    frames = to_arrays(read_csv(out / "artifacts" / "navigation_frames_trial0.csv"))
    for s in t["R_at_stops"]:
        m = (frames["layer"] == 100 + s["stop"]) & (frames["row"] == s["direction"]) & frames["reachable"]
        if s["R"] is not None:
            assert s["R"] == pytest.approx(np.mean(frames["predicted"][m] == 1))
    for p in t["path"]:
        assert p["R"] is not None and p["R"] >= 0.5  # every traversed stop passed the threshold
    if t["outcome"] == REACHED:
        assert len(t["path"]) == 3 and t["path"][-1]["distance_m"] == pytest.approx(0.45)
    else:
        assert "user intervention needed" in t["message"]


@pytest.mark.slow
def test_tiny_run_scores_the_resampled_poses_correspondences_against_the_simulator(tiny_run):
    """Each re-sampled pose says how many of its inliers were true matches; accurate poses rest on true ones."""
    import csv
    _, out = tiny_run
    rows = [r for r in csv.DictReader((out / "artifacts" / "table3_poses.csv").open()) if r["ok"] == "True"]
    assert rows
    inl = np.array([float(r["n_inliers"]) for r in rows])
    true_inl = np.array([float(r["n_true_inliers"]) for r in rows])
    true_matches = np.array([float(r["n_true_matches"]) for r in rows])
    assert np.all(inl >= 6) and np.all(true_inl <= inl) and np.all(true_inl <= true_matches)
    good = np.array([float(r["err_rot_deg"]) < 1.0 and float(r["err_trans_mm"]) < 2.0 for r in rows])
    assert good.any() and np.mean(true_inl[good] / inl[good]) > 0.9
    oracle = np.array([float(r["oracle_trans_mm"]) for r in rows])
    assert np.nanmedian(oracle) < 4.0  # refit on true matches only: within the accuracy tolerance


@pytest.mark.slow
def test_tiny_run_recording_holds_images_overlays_poses_scalars_and_events(tiny_run):
    _, out = tiny_run
    ents = _entities(out / "recording.rrd")
    assert any("EncodedImage:blob" in c for e, c in ents.items() if e == "/glenoid/camera")
    assert "/glenoid/camera/keypoints" in ents and "/glenoid/camera/inliers" in ents
    assert "/glenoid/3d/camera/target_true" in ents
    assert "/glenoid/3d/scene/A/wound_edge" in ents
    assert any(e.startswith("/glenoid/scalars/SIFT") or "/glenoid/scalars/A/" in e for e in ents)
    assert any(e.startswith("/glenoid/scalars/R/") for e in ents)
    assert any(e.startswith("/glenoid/scalars/nav/") for e in ents)
    texts = _texts(out / "recording.rrd")
    assert any("trial 0" in t for t, _ in texts)


def test_svm_model_of_another_layout_fails_before_sampling(tmp_path):
    bad = tmp_path / "svm.json"
    bad.write_text(json.dumps({"format": "surgapp.glenoid.quality_predictor", "version": 1,
                               "feature_names": ["f1_inliers"], "C": 1.0}))
    outcome = run_session(load_session(SESSIONS / "glenoid-sim.toml", TINY + [f"params.svm_model=\"{bad}\""]),
                          out=tmp_path / "run")
    assert outcome.status == "failed" and outcome.error_kind == "config"
    assert "trained on features" in outcome.error
    assert not (tmp_path / "run" / "artifacts" / "frames.csv").exists()


def test_missing_user_target_image_is_a_config_error(tmp_path):
    outcome = run_session(load_session(SESSIONS / "glenoid-sim.toml",
                                       TINY + ["params.datasets=[\"U\"]", f"params.user_target=\"{tmp_path}/x.png\""]),
                          out=tmp_path / "run")
    assert outcome.status == "failed" and outcome.error_kind == "config"
    assert "x.png" in outcome.error and "does not exist" in outcome.error


@pytest.mark.parametrize("conditions, message", [("[\"lighting\", \"dataset\"]", "one entry per navigation trial"),
                                                 ("[\"clean\"]", "'clean' is not one of dataset, lighting")])
def test_bad_navigation_conditions_fail_before_sampling(tmp_path, conditions, message):
    outcome = run_session(load_session(SESSIONS / "glenoid-sim.toml", TINY + [f"params.nav_conditions={conditions}"]),
                          out=tmp_path / "run")
    assert outcome.status == "failed" and outcome.error_kind == "config"
    assert message in outcome.error
    assert not (tmp_path / "run" / "artifacts" / "frames.csv").exists()


def test_paper_session_runs_the_full_protocol_with_five_navigation_trials():
    """The shipped full-protocol session keeps the paper's design: every dataset and configuration, the
    6 x 7 x 7 grid at 20 frames, and five trials, the last on E under all of its conditions."""
    params = load_session(SESSIONS / "glenoid-paper.toml").params
    assert params["datasets"] == ["A", "B", "C", "D", "E"] and len(params["configurations"]) == 4
    assert (params["grid"], params["frames_per_position"], params["layer_first_m"], params["layer_last_m"]) == (7, 20, 0.35, 0.60)
    assert params["nav_datasets"] == ["A", "B", "C", "D", "E"]
    assert len(params["nav_conditions"]) == len(params["nav_glare_direction"]) == 5
    assert params["nav_conditions"][-1] == "dataset" and params["nav_configuration"] == params["train_configuration"]


# ---- reusing a run's workspace sampling (params.workspace_from), training on every dataset

NO_NAV = ["params.nav_datasets=[]", "params.nav_glare_direction=[]", "params.nav_conditions=[]"]



def _run(tmp_path: Path, overrides: list[str]):
    out = tmp_path / "reuse"
    return run_session(load_session(SESSIONS / "glenoid-sim.toml", TINY + overrides), out=out), out


@pytest.mark.slow
def test_reused_sampling_reproduces_the_tables_and_records(tiny_run, tmp_path):
    _, src = tiny_run
    outcome, out = _run(tmp_path, [f'params.workspace_from="{src}"'] + NO_NAV)
    assert outcome.status == "completed", outcome.error
    a = json.loads((src / "results.json").read_text())["data"]
    b = json.loads((out / "results.json").read_text())["data"]
    assert b["table1"] == a["table1"] and b["table2"] == a["table2"] and b["positions"] == a["positions"]
    assert b["training"]["n_train"] == a["training"]["n_train"] > 0
    assert b["conditions"]["workspace_from"] == str(src) and b["timings"]["workspace_from"] == str(src)
    assert "render_s" not in b["timings"] and b["ground_truth"] == a["ground_truth"]
    assert (out / "artifacts" / "frames.csv").read_text() == (src / "artifacts" / "frames.csv").read_text()


@pytest.mark.slow
@pytest.mark.parametrize("override, what", [("params.frames_per_position=2", "grid"),
                                            ("params.dataset_overrides={A={haze_alpha=0.1}}", "datasets"),
                                            ("params.ground_truth=\"truth\"", "error_sources")])
def test_sampling_under_other_conditions_is_refused_naming_them(tiny_run, tmp_path, override, what):
    _, src = tiny_run
    outcome, out = _run(tmp_path, [f'params.workspace_from="{src}"', override] + NO_NAV)
    assert outcome.status == "failed" and outcome.error_kind == "config"
    assert f"({what} differ" in outcome.error and "sample afresh" in outcome.error
    assert not (out / "artifacts" / "frames.csv").exists()


@pytest.mark.slow
@pytest.mark.timeout(1800)  # samples a dataset afresh (and may set up the tiny run): minutes on a loaded machine
def test_datasets_defined_as_before_are_reused_and_the_others_sampled(tiny_run, tmp_path):
    """Reuse A from the tiny run, sample B now: the same frames and tables as sampling both afresh."""
    _, src = tiny_run
    both = ['params.datasets=["B", "A"]'] + NO_NAV
    outcome, out = _run(tmp_path, [f'params.workspace_from="{src}"'] + both)
    assert outcome.status == "completed", outcome.error
    fresh = tmp_path / "fresh"
    assert run_session(load_session(SESSIONS / "glenoid-sim.toml", TINY + both), out=fresh).status == "completed"
    got = (out / "artifacts" / "frames.csv").read_text()
    assert got == (fresh / "artifacts" / "frames.csv").read_text()
    def sampled_part(text: str, dataset: str) -> list[str]:  # predicted, decision, in_training come from training
        return [line.rsplit(",", 3)[0] for line in text.splitlines()[1:] if line.startswith(dataset + ",")]
    src_a = sampled_part((src / "artifacts" / "frames.csv").read_text(), "A")
    assert src_a and sampled_part(got, "A") == src_a and sampled_part(got, "B")
    b, f = (json.loads((d / "results.json").read_text())["data"] for d in (out, fresh))
    assert b["table1"] == f["table1"] and b["table2"] == f["table2"]
    assert b["conditions"]["reused_datasets"] == ["A"] and b["conditions"]["sampled_datasets"] == ["B"]
    assert b["ground_truth"]["datasets"] == ["B"] and b["ground_truth"]["reused"]["datasets"] == ["A"]
    assert "render_s" in b["timings"] and b["timings"]["workspace_from"] == str(src)
    # every dataset rendered by one and the same renderer, whichever worker and run it came from
    assert sorted(b["conditions"]["renderers"]) == ["A", "B"]
    assert len({r for rs in b["conditions"]["renderers"].values() for r in rs}) == 1
    # sampling A again (workspace_resample) from that mixed run, reusing its B: the same frames again
    again = tmp_path / "again"
    outcome = run_session(load_session(SESSIONS / "glenoid-sim.toml", TINY + both + [
        f'params.workspace_from="{out}"', 'params.workspace_resample=["A"]']), out=again)
    assert outcome.status == "completed", outcome.error
    c = json.loads((again / "results.json").read_text())["data"]
    assert c["conditions"]["reused_datasets"] == ["B"] and c["conditions"]["sampled_datasets"] == ["A"]
    assert (again / "artifacts" / "frames.csv").read_text() == got


@pytest.mark.slow
@pytest.mark.parametrize("resample, message", [('["A"]', "lists every dataset workspace_from could reuse"),
                                               ('["Z"]', "['Z'] are not among params.datasets")])
def test_bad_resample_lists_are_config_errors(tiny_run, tmp_path, resample, message):
    _, src = tiny_run
    outcome, out = _run(tmp_path, [f'params.workspace_from="{src}"', f"params.workspace_resample={resample}"] + NO_NAV)
    assert outcome.status == "failed" and outcome.error_kind == "config" and message in outcome.error
    assert not (out / "artifacts" / "frames.csv").exists()


@pytest.mark.slow
def test_a_configuration_the_earlier_run_lacks_is_refused(tiny_run, tmp_path):
    _, src = tiny_run
    outcome, out = _run(tmp_path, [f'params.workspace_from="{src}"', 'params.configurations=["SIFT-EPnP", "SIFT-SQPnP"]']
                        + NO_NAV)
    assert outcome.status == "failed" and outcome.error_kind == "config"
    assert "holds configurations ['SIFT-EPnP']" in outcome.error and "a subset of them" in outcome.error
    assert not (out / "artifacts" / "frames.csv").exists()


def test_a_missing_run_directory_is_a_config_error(tmp_path):
    outcome, _ = _run(tmp_path, [f'params.workspace_from="{tmp_path}/nowhere"'] + NO_NAV)
    assert outcome.status == "failed" and outcome.error_kind == "config"
    assert "nowhere/run.json does not exist" in outcome.error and "completed glenoid run" in outcome.error


def test_the_all_training_cell_spans_every_dataset_of_one_configuration():
    def rec(ds: str, conf: str, ok: bool) -> FrameRecord:
        nan = float("nan")
        return FrameRecord(ds, conf, 0, 0, 0, 0, True, ok, 50.0 if ok else nan, 1.0 if ok else nan,
                           1.0 if ok else nan, 1.0 if ok else nan, 1.0 if ok else nan, ok)
    recs = [rec(d, c, ok) for d in "ABC" for c in ("SIFT-EPnP", "KAZE-EPnP") for ok in (True, False, True)]
    arr = to_arrays(recs)
    every = training_cell(arr, TRAIN_ALL, "SIFT-EPnP")
    one = training_cell(arr, "B", "SIFT-EPnP")
    assert [(recs[i].dataset, recs[i].configuration, recs[i].ok) for i in every] == \
        [(d, "SIFT-EPnP", True) for d in "ABC" for _ in range(2)]
    assert set(one) < set(every) and {recs[i].dataset for i in one} == {"B"}
    assert np.all(arr["ok"][every])


@pytest.mark.slow
@pytest.mark.timeout(1800)  # a full tiny run with navigation: minutes on a loaded 2-core machine
def test_a_feature_poor_user_target_completes_with_the_shipped_model_and_says_so(tmp_path):
    """A photo with a few small dots: the target model builds, but the frames give (almost) no pose, so the run
    cannot train its SVM; it predicts with the shipped model, completes, and the report says why and how often
    a pose came back."""
    import cv2
    rng = np.random.default_rng(4)
    photo = np.full((512, 512, 3), 170, np.uint8)
    for x, y in rng.integers(20, 492, (40, 2)):
        cv2.circle(photo, (int(x), int(y)), 4, (60, 60, 60), -1)
    cv2.imwrite(str(tmp_path / "photo.png"), photo)
    over = [o for o in TINY if not o.startswith(("params.datasets", "params.train_dataset", "params.nav_datasets"))]
    over += ["params.datasets=[\"U\"]", "params.train_dataset=\"U\"", "params.nav_datasets=[\"U\"]",
             f"params.user_target=\"{tmp_path / 'photo.png'}\""]
    outcome = run_session(load_session(SESSIONS / "glenoid-sim.toml", over), out=tmp_path / "run")
    assert outcome.status == "completed", outcome.error
    data = json.loads((tmp_path / "run" / "results.json").read_text())["data"]
    assert data["training"]["fallback"].startswith("too few poses of both classes")
    assert data["training"]["model_provenance"]["session"] == "glenoid-sim"
    report = (tmp_path / "run" / "artifacts" / "report.md").read_text()
    assert "the shipped model svm_model.json predicts instead" in report and "keypoints per frame" in report
    assert data["features"]["SIFT-EPnP/U"]["median_keypoints"] >= 0
