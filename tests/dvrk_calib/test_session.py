"""dvrk-calib-sim end to end on a small protocol through the session runner, graded on the simulator's
truth; then the saved calibration reused (step 3 only) and refused for another robot."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from surgapp.session.config import load_session
from surgapp.session.runner import run_session

SESSION = Path(__file__).resolve().parents[2] / "sessions" / "dvrk-calib-sim.toml"
SMALL = ["params.step1_samples=40", "params.board_poses=2", "params.points_per_pose=5", "params.rotation_trials=2",
         "params.update_configurations=1", "params.update_sets=1", "params.peer_samples=20", "params.arc_points=8",
         "params.wrist_grid=3", "params.random_poses=10"]


@pytest.mark.slow
@pytest.mark.timeout(1800)  # three runs; minutes each on a loaded machine
def test_small_protocol_reaches_sub_millimetre_and_beats_the_peer(tmp_path):
    out = tmp_path / "run"
    outcome = run_session(load_session(SESSION, SMALL), out=out)
    assert outcome.status == "completed", outcome.error
    data = json.loads((out / "results.json").read_text())["data"]
    assert data["step1"]["g_McC_error"]["translation_mm"] < 1.0
    assert data["dh_identified"]["fk_error_vs_true"]["rms_mm"] < 0.5 < data["dh_identified"]["nominal_fk_error_vs_true"]["rms_mm"]
    assert data["reaching"]["points"] == 10 and data["reaching"]["max_mm"] < 1.5
    assert data["rotation"]["mean_deg"] < 0.5
    assert data["update"]["rms_mm"] < 1.5
    assert data["peer_ratio"] > 2.0
    saved = out / "artifacts" / "dvrk_calibration.json"
    again = run_session(load_session(SESSION, SMALL + [f'params.calibration_file="{saved}"', "params.peer=false",
                                                       "params.board_poses=1", "params.update_configurations=0"]),
                        out=tmp_path / "again")
    assert again.status == "completed", again.error
    data2 = json.loads((tmp_path / "again" / "results.json").read_text())["data"]
    assert "step1" not in data2 and data2["reaching"]["points"] == 5 and data2["reaching"]["max_mm"] < 1.5
    refused = run_session(load_session(SESSION, SMALL + [f'params.calibration_file="{saved}"',
                                                         'params.robot_id="PSM2"']), out=tmp_path / "refused")
    assert refused.status == "failed" and "made for robot 'sim-psm'" in str(refused.error)
