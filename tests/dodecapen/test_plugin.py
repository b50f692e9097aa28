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
