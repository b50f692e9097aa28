"""``realtime = true`` plays a camera recording at its recorded pace and skips what a busy reader missed."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from surgapp.devices.factory import DeviceEnv
from surgapp.devices.playback import open_playback_camera
from surgapp.errors import EndOfStream
from surgapp.frames import FrameRegistry


@pytest.fixture
def folder(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    for i in range(12):
        cv2.imwrite(str(d / f"{i:03d}.png"), np.full((8, 8, 3), i, np.uint8))
    return d


def test_frames_come_at_the_recorded_rate_and_late_ones_are_skipped(folder) -> None:
    t0 = time.monotonic()
    env = DeviceEnv(frames=FrameRegistry(), clock=lambda: time.monotonic() - t0)
    cam = open_playback_camera("camera", {"path": str(folder), "fps": 20.0, "realtime": True,
                                                  "approximate_intrinsics": True}, env).open()
    first = cam.grab()
    second = cam.grab()
    assert (first.index, second.index) == (0, 1)
    assert second.stamp - first.stamp >= 0.045  # 20 fps: 50 ms apart, not as fast as files load
    time.sleep(0.26)  # a busy reader: frames 2-6 came due meanwhile
    late = cam.grab()
    assert late.index >= 6 and cam.skipped == late.index - 2
    assert abs(late.stamp - (time.monotonic() - t0)) < 0.05  # stamped on the session clock at delivery
    n = late.index
    with pytest.raises(EndOfStream):
        while True:
            n = cam.grab().index
    assert n == 11  # the last frame is always delivered
