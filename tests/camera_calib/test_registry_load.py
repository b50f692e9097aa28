"""``[registry] load = [...]``: a saved calibration (what hand_eye mode writes with registry.save) put into a later
session's registry before the plugin runs, so the plugin sees the calibrated mount while the simulator keeps
rendering from the true one; bad files are bad input naming the key."""

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp.errors import ConfigError
from surgapp.frames import FrameRegistry
from surgapp.geometry import make_T
from surgapp.session.config import load_session
from surgapp.session.runner import run_session


def calibrated_file(tmp_path: Path, T: np.ndarray, name: str = "hand_eye.json") -> Path:
    reg = FrameRegistry()
    reg.set("panda_hand", "camera", T, static=True, source="camera_calib hand-eye", meta={"method": "test"})
    return reg.save(tmp_path / name, note="test")


def test_a_loaded_mount_is_what_the_plugin_sees_and_the_simulator_keeps_the_truth(tmp_path, probe):
    truth, _ = probe.run(tmp_path / "a", probe.write_session(tmp_path, ""))
    T_true = np.array(truth["true"])
    assert np.allclose(truth["registry"], T_true)  # without a loaded file the registry holds the sim's mount
    # a calibration 2 mm and 0.5 deg off the truth, as a hand-eye run would save it
    off = make_T(Rotation.from_rotvec([0, 0.5, 0], degrees=True).as_matrix(), [0.002, 0, 0])
    calib = calibrated_file(tmp_path, T_true @ off)
    data, run = probe.run(tmp_path / "b", probe.write_session(tmp_path, f"[registry]\nload = [{json.dumps(str(calib))}]"))
    assert np.allclose(data["registry"], T_true @ off) and not np.allclose(data["registry"], T_true, atol=1e-4)
    assert np.allclose(data["true"], T_true)  # rendering is unaffected
    assert data["source"] == "camera_calib hand-eye"
    assert run["config"]["registry"]["load"] == [str(calib.resolve())]
    assert any("T_panda_hand_camera" in n and str(calib.resolve()) in n for n in run["notes"])


def test_a_relative_path_is_found_beside_the_session_file(tmp_path, monkeypatch, probe):
    calibrated_file(tmp_path, make_T(np.eye(3), [0.05, 0, 0.04]), "mount.json")
    monkeypatch.chdir(Path(__file__).parent)
    cfg = load_session(str(probe.write_session(tmp_path, "[registry]\nload = [\"mount.json\"]")), catalog=probe.catalog)
    assert cfg.registry["load"] == [str((tmp_path / "mount.json").resolve())]


@pytest.mark.parametrize("content, registry, expected", [
    (None, "[registry]\nload = [\"missing.json\"]", "registry.load (line 5): item 0: .*missing.json: no such file"),
    ("{\"format\": \"other\"}", "[registry]\nload = [\"bad.json\"]", "registry.load (line 5): item 0: .*not a surgapp frames file"),
    ("", "[registry]\nload = [\"bad.json\"]", "item 0: .*the file is empty"),
    (None, "[registry]\nlaod = [\"x.json\"]", "registry.laod (line 5): unknown key .did you mean 'load'.?.; valid: load"),
    (None, "[registry]\nload = \"x.json\"", "registry.load (line 5): expected "),
    (None, "[registry]\nload = [3]", "registry.load (line 5): item 0: expected the path of a frames file"),
])
def test_bad_registry_files_are_bad_input_naming_the_key(tmp_path, content, registry, expected, probe):
    if content is not None:
        (tmp_path / "bad.json").write_text(content)
    with pytest.raises(ConfigError, match=expected.replace("(line", r"\(line").replace("5)", r"5\)")):
        load_session(str(probe.write_session(tmp_path, registry)), catalog=probe.catalog)


def test_a_loaded_edge_a_device_also_publishes_fails_naming_the_file(tmp_path, probe):
    reg = FrameRegistry()  # the Panda publishes panda_hand's parent itself: a clash, reported before the run
    reg.set("world", "panda_hand", np.eye(4), static=True)
    reg.save(tmp_path / "clash.json")
    session = probe.write_session(tmp_path, f"[registry]\nload = [{json.dumps(str(tmp_path / 'clash.json'))}]")
    outcome = run_session(load_session(str(session), catalog=probe.catalog), out=tmp_path / "run", catalog=probe.catalog)
    assert outcome.status == "failed" and "panda_hand" in outcome.error
