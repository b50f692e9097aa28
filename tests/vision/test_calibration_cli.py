"""A bad calibration file given to a real camera backend: `surgapp run` exits 2 with one line naming the file
and the key (issue: distortion 1e308, cx = -5000 and an RMS that is a string were accepted or crashed)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

SESSION = Path(__file__).resolve().parents[2] / "sessions" / "markers-webcam.toml"
GOOD = {"camera_matrix": [[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]],
        "distortion_coefficients": [0.01, -0.02, 0.0, 0.0, 0.0], "image_width": 640, "image_height": 480}


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (640, 480))
    for i in range(3):
        writer.write(np.full((480, 640, 3), 40 * i, np.uint8))
    writer.release()
    return path


@pytest.mark.parametrize("change, key", [
    ({"distortion_coefficients": [1e308, 0.0, 0.0, 0.0, 0.0]}, "distortion_coefficients[0]"),
    ({"camera_matrix": [[600.0, 0.0, -5000.0], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]]}, "cx"),
    ({"rms": "0.3 px"}, "rms"),
])
def test_bad_calibration_is_exit_2_naming_file_and_key(tmp_path, video, change, key):
    calib = tmp_path / "camera.json"
    calib.write_text(json.dumps({**GOOD, **change}))
    out = subprocess.run(
        [sys.executable, "-m", "surgapp.cli", "run", str(SESSION), "--quiet", "--out", str(tmp_path / "runs"),
         "--set", f"devices.camera.source={json.dumps(str(video))}",
         "--set", f"devices.camera.calibration={json.dumps(str(calib))}",
         "--set", "devices.camera.width=640", "--set", "devices.camera.height=480", "--set", "params.max_frames=2"],
        capture_output=True, text=True, timeout=120, cwd=str(tmp_path))
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr
    assert any(str(calib) in line and key in line for line in lines), out.stderr
