"""The plugin's bad input: a camera without calibration, a missing model file, bad parameters."""

import numpy as np
import pytest

from surgapp.errors import ConfigError
from surgapp_dodecapen.plugin import DodecapenPlugin


def test_plugin_module_is_light_and_validates():
    import subprocess
    import sys
    code = ("import sys; import surgapp_dodecapen.plugin; "
            "print(any(m in sys.modules for m in ('cv2', 'scipy', 'surgapp_dodecapen.tracking')))")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"
    p = DodecapenPlugin()
    with pytest.raises(ConfigError, match="params.ids"):
        p.validate({"ids": [1, 1, 2]})
    with pytest.raises(ConfigError, match="does not fit"):
        p.validate({"marker_size_m": 0.03})


class _Camera:
    frame, backend = "camera", "opencv"
    K, dist = np.eye(3), np.zeros(5)

    def __init__(self, calibration):
        self.calibration = calibration


class _Calib:
    approximate = True


class _Ctx:
    def __init__(self, camera):
        self.devices = {"camera": camera}
        self.world = None

    def device(self, role):
        return self.devices[role]


def test_a_camera_without_calibration_names_camera_calib():
    from surgapp_dodecapen.procedure import Procedure
    with pytest.raises(ConfigError, match="camera_calib"):
        Procedure(_Ctx(_Camera(_Calib())), DodecapenPlugin().validate({}))
    with pytest.raises(ConfigError, match="camera_calib"):
        Procedure(_Ctx(_Camera(None)), DodecapenPlugin().validate({}))


class _Stream:
    """A camera that delivers ``n`` blank frames (no pen in view), then ends like a video file."""

    backend = "playback"

    def __init__(self, frame, n, size=(320, 240)):
        from surgapp.vision.calibration import CameraCalibration
        self.frame, self.n, self.size = frame, n, size
        self.K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
        self.dist = np.zeros(5)
        self.calibration = CameraCalibration(self.K, self.dist, size)
        self.i = 0

    def grab(self, timeout=5.0):
        from surgapp.devices.base import CameraFrame
        from surgapp.errors import EndOfStream
        if self.i >= self.n:
            raise EndOfStream(f"{self.frame}: end of video")
        self.i += 1
        return CameraFrame(np.full((self.size[1], self.size[0], 3), 128, np.uint8), self.i / 30, self.K, self.dist,
                           self.frame, self.i)


class _Recorder:
    def __getattr__(self, name):
        return lambda *a, **k: None


def test_pen_never_seen_and_scope_ending_first_do_not_crash(tmp_path, caplog):
    import logging

    from surgapp.frames import FrameRegistry
    from surgapp.plugin.context import RunContext
    from surgapp_dodecapen.procedure import Procedure

    ctx = RunContext(frames=FrameRegistry(), devices={"camera": _Stream("camera", 8), "scope": _Stream("scope", 2)},
                     recorder=_Recorder(), artifacts=tmp_path, seed=0, rng=np.random.default_rng(0),
                     log=logging.getLogger("dodecapen-test"))
    config = DodecapenPlugin().validate({"model": "nominal", "pivot": False, "scope_every": 1})
    with caplog.at_level(logging.INFO):
        results = Procedure(ctx, config).run()
    s = results.data["summary"]
    assert s["frames"] == 8 and s["raw_tracked_pct"] == 0 and s["filtered_tracked_pct"] == 0
    assert "scope video ended" in caplog.text
    assert (tmp_path / "pen_model.json").is_file()
