"""The plugin's bad input: parameters out of range, a camera without a measured calibration, a bad mesh."""

import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from surgapp.errors import ConfigError
from surgapp.vision.calibration import CameraCalibration
from surgapp_needle_ar.plugin import NeedleARPlugin
from surgapp_needle_ar.runner import camera_calibration, parse_sequences


@pytest.mark.parametrize("params,key", [
    ({"radius_mm": 0.0}, "radius_mm"), ({"radius_mm": -3.0}, "radius_mm"), ({"arc_deg": 0.0}, "arc_deg"),
    ({"h_min": 400.0}, "h_min"), ({"h_max": -1.0}, "h_max"), ({"s_min": 1.5}, "s_min"), ({"i_min": -0.1}, "i_min"),
    ({"h_min": 170.0, "h_max": 100.0}, "h_min"), ({"wire_mm": 9.0}, "wire_mm"), ({"method": "magic"}, "method")])
def test_parameters_out_of_range(params, key):
    with pytest.raises(ConfigError, match=f"params.{key}"):
        NeedleARPlugin().validate(params)


def test_defaults_are_the_papers():
    c = NeedleARPlugin().validate({})
    assert (c["h_min"], c["h_max"], c["s_min"], c["i_min"], c["min_area_px"]) == (65, 160, 0.15, 0.06, 100)
    assert (c["radius_mm"], c["wire_mm"], c["arc_deg"], c["search_px"], c["margin_px"], c["max_change"]) == \
        (8.5, 1.0, 180, 200, 50, 0.3)


def test_camera_without_calibration_names_camera_calib():
    with pytest.raises(ConfigError, match="camera_calib"):
        camera_calibration(SimpleNamespace(calibration=None))
    approx = CameraCalibration(K=np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), dist=np.zeros(5),
                               size=(640, 480), approximate=True)
    with pytest.raises(ConfigError, match="camera_calib"):
        camera_calibration(SimpleNamespace(calibration=approx))


def test_sequences():
    assert parse_sequences([])[0].name == "all"
    with pytest.raises(ConfigError, match="sequences"):
        parse_sequences([{"name": "x", "start_s": 5.0, "end_s": 1.0}])


@pytest.mark.slow
def test_cli_exit_2_on_bad_radius(tmp_path):
    out = subprocess.run([sys.executable, "-m", "surgapp.cli", "run", "needle-sim", "--set", "params.radius_mm=0.0",
                          "--out", str(tmp_path / "run")], capture_output=True, text=True, timeout=300)
    assert out.returncode == 2
    assert "params.radius_mm" in (out.stderr + out.stdout)


@pytest.mark.slow
def test_no_green_is_bad_input_with_the_histogram_recorded(tmp_path):
    """No needle colour in the first frames (here: a hue range nothing in the scene has): exit 2 (bad input),
    the message suggests the white balance, the run's recording is kept."""
    from surgapp.session.config import load_session
    from surgapp.session.runner import run_session
    cfg = load_session("needle-sim", ["params.h_min=300.0", "params.h_max=310.0", "params.no_green_frames=3",
                                      "params.max_frames=5", "params.experiments=false", "params.mesh=''",
                                      "params.tracker_tool=''"])
    out = run_session(cfg, out=tmp_path / "run")
    assert out.status == "failed" and out.error_kind == "config"
    assert "no green component in the first 3 frames" in out.error and "white balance" in out.error
    assert (out.run_dir / "recording.rrd").stat().st_size > 0
