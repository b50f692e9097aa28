"""Tracking a live stream: the pen camera goes through the core's camera loop (``ctx.frames_of``), read on its
own thread in a run with a view; every frame becomes the AR view's picture and the overlays over it are those
of the newest frame the plugin finished, paired with that frame (its id and the pose tracked on it).  With a
live scope the scope's video is the picture and the virtual instrument is drawn over it.

The pen is rendered exactly (``synthetic.render``) at a known pose per frame: the pose the registry holds at
an overlay frame's stamp must be the pose that frame was rendered at."""

from __future__ import annotations

import logging
import threading
import time

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp.devices.factory import DeviceEnv
from surgapp.devices.playback import open_playback_camera
from surgapp.frames import FrameRegistry
from surgapp.plugin.context import RunContext
from surgapp.plugin.visuals import Polyline, VisualSink
from surgapp.vision.calibration import CameraCalibration, save_calibration
from surgapp.vision.errors import pose_error
from surgapp_dodecapen.pen_model import nominal_model
from surgapp_dodecapen.plugin import DodecapenPlugin

from .synthetic import render

FPS = 20.0
N = 16
SIZE = (640, 480)
K = np.array([[600.0, 0, 320.0], [0, 600.0, 240.0], [0, 0, 1]])


class _Recorder:
    def __getattr__(self, name):
        return lambda *a, **k: None


def _truth(i: int) -> np.ndarray:
    """The pen's pose in frame ``i``: 0.25 m away, turning slowly and drifting (seeded, smooth)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [150 + 2.0 * i, 20 - 1.5 * i, 10 + i], degrees=True).as_matrix()
    T[:3, 3] = [-0.02 + 0.002 * i, 0.01 - 0.001 * i, 0.25]
    return T


def _playback(tmp_path, name: str, images, env: DeviceEnv):
    d = tmp_path / name
    d.mkdir()
    for i, img in enumerate(images):
        cv2.imwrite(str(d / f"{i:03d}.bmp"), img)
    calib = save_calibration(tmp_path / f"{name}-calibration.json", CameraCalibration(K, np.zeros(5), SIZE))
    return open_playback_camera(name, {"path": str(d), "fps": FPS, "realtime": True, "calibration": str(calib)},
                                env).open()


@pytest.fixture
def model():
    return nominal_model(0.022, 0.020, "DICT_4X4_50", tuple(range(11)), 0.12)


def _run(tmp_path, devices: dict, frames: FrameRegistry, params: dict):
    sink = VisualSink()
    scenes = []
    sink.subscribe(scenes.append)
    ctx = RunContext(frames=frames, devices=devices, recorder=_Recorder(), artifacts=tmp_path, seed=0,
                     rng=np.random.default_rng(0), log=logging.getLogger("dodecapen-live-test"), visuals=sink)
    from surgapp_dodecapen.procedure import Procedure
    out = {}
    # on its own thread, as the GUI's worker runs it (the live reader lowers its consumer's priority)
    t = threading.Thread(target=lambda: out.setdefault("results", Procedure(ctx, DodecapenPlugin().validate(
        {"model": "nominal", "pivot": False, **params})).run()))
    t.start()
    t.join(60)
    assert not t.is_alive() and "results" in out
    return out["results"], scenes


def test_a_live_pen_camera_shows_every_frame_with_the_overlays_of_the_frame_they_were_tracked_on(tmp_path, model):
    t0 = time.monotonic()
    frames = FrameRegistry()
    env = DeviceEnv(frames=frames, clock=lambda: time.monotonic() - t0)
    camera = _playback(tmp_path, "camera", [render(model, _truth(i), K, SIZE) for i in range(N)], env)
    results, scenes = _run(tmp_path, {"camera": camera}, frames, {})

    backgrounds = [s.background.index for s in scenes if s.background is not None]
    assert backgrounds == sorted(backgrounds)  # never an older picture after a newer one
    assert len(set(backgrounds)) == N - camera.skipped  # every frame the camera delivered was the picture
    handled = results.data["summary"]["frames"]
    assert 0 < handled <= N - camera.skipped and results.data["summary"]["raw_tracked_pct"] >= 90
    paired = [s for s in scenes if s.overlay_frame is not None and "dodecapen/state" in s.items]
    assert paired, "the live reader was not used: no picture newer than the plugin's frame"
    checked = set()
    for s in paired:
        of = s.overlay_frame
        assert s.items["dodecapen/state"].fields["frame"] == of.index  # items and their frame together
        assert of.index <= s.background.index and s.camera_frame == "camera"
        if of.index not in checked and "dodecapen/pen/marker_0" in s.items:
            checked.add(of.index)
            assert isinstance(s.items["dodecapen/pen/marker_0"], Polyline)
            err = pose_error(frames.lookup("camera", "dodecapen_raw", stamp=of.stamp), _truth(of.index))
            assert err.translation_mm < 1.0 and err.rotation_deg < 1.0, (of.index, err)
    assert len(checked) >= handled // 2


def test_a_live_scope_is_the_picture_and_the_instrument_is_drawn_over_it(tmp_path, model):
    t0 = time.monotonic()
    frames = FrameRegistry()
    env = DeviceEnv(frames=frames, clock=lambda: time.monotonic() - t0)
    camera = _playback(tmp_path, "camera", [render(model, _truth(i), K, SIZE) for i in range(N)], env)
    scope = _playback(tmp_path, "scope", [np.full((SIZE[1], SIZE[0], 3), 40 + i, np.uint8) for i in range(N)], env)
    results, scenes = _run(tmp_path, {"camera": camera, "scope": scope}, frames,
                           {"incision_frame": "scope", "incision": [0.0, 0.0, 0.12], "tool_offset": [0.0, 0.0, 0.03],
                            "scope_every": 2})
    first = next(k for k, s in enumerate(scenes) if s.background is not None and s.background.frame == "scope")
    later = scenes[first:]
    assert all(s.background.frame == "scope" and s.camera_frame == "scope" for s in later)
    shown = sorted({s.background.index for s in later})
    assert len(shown) >= N - scope.skipped - 1  # the scope's frames at its own rate (the first may precede a scene)
    with_tool = [s for s in later if s.overlay_frame is not None and "dodecapen/instrument/shaft" in s.items]
    assert with_tool and all(s.overlay_frame.frame == "camera" for s in with_tool)
    for s in with_tool:
        assert s.items["dodecapen/state"].fields["frame"] == s.overlay_frame.index
    # the instrument was placed at the pen frames' stamps, in the scope's frame: the view can draw it there
    assert frames.lookup("scope", "instrument", stamp=with_tool[-1].overlay_frame.stamp).shape == (4, 4)
    assert results.data["summary"]["raw_tracked_pct"] >= 90
