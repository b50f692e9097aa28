"""Tele-mentoring: the instrument pose a run computes reaches an OpenIGTLink client (3D Slicer's role) over
loopback through the core's streamer, as TRANSFORM messages in mm, equal to the registry's poses."""

import logging
import socket
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp.frames import FrameRegistry
from surgapp.plugin.context import RunContext
from surgapp.vision.errors import pose_error
from surgapp_dodecapen.pen_model import nominal_model
from surgapp_dodecapen.plugin import DodecapenPlugin
from surgapp_dodecapen.procedure import Procedure

from .synthetic import K, render

pyigtl = pytest.importorskip("pyigtl")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pen_pose(k: int) -> np.ndarray:
    """The pen 0.3 m in front, turning slowly: face 0 and its neighbours towards the camera."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [150 + 2 * k, 20 - k, 10 + 3 * k], degrees=True).as_matrix()
    T[:3, 3] = [0.005 * k, -0.01, 0.30]
    return T


class _PenCamera:
    """Synthetic frames of the nominal pen; from the second frame on, each grab also reads what the
    OpenIGTLink client received for the previous frame."""

    backend, frame = "playback", "camera"

    def __init__(self, model, port: int, n: int, frames: FrameRegistry):
        from surgapp.vision.calibration import CameraCalibration
        self.model, self.port, self.n, self.registry = model, port, n, frames
        self.K, self.dist = K, np.zeros(5)
        self.calibration = CameraCalibration(self.K, self.dist, (1280, 720))
        self.i, self.client, self.received, self.sent = 0, None, [], []

    def grab(self, timeout=5.0):
        from surgapp.devices.base import CameraFrame
        from surgapp.errors import EndOfStream
        if self.client is None:  # the run's streamer listens by now
            self.client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=self.port)
            t0 = time.monotonic()
            while not self.client.is_connected() and time.monotonic() - t0 < 5:
                time.sleep(0.01)
        elif self.registry.can_lookup("world", "instrument"):
            self.sent.append(self.registry.lookup("world", "instrument"))
            msg = self.client.wait_for_message("Instrument", timeout=3.0)
            pen = self.client.wait_for_message("DodecaPen", timeout=3.0)
            self.received.append((msg, pen, _pen_pose(self.i - 1)))
        if self.i >= self.n:
            raise EndOfStream("camera: end of the synthetic video")
        T = _pen_pose(self.i)
        self.i += 1
        return CameraFrame(render(self.model, T), self.i / 30, self.K, self.dist, self.frame, self.i)


def _ctx(camera, frames, tmp_path) -> RunContext:
    class _Recorder:
        def __getattr__(self, name):
            return lambda *a, **k: None
    return RunContext(frames=frames, devices={"camera": camera}, recorder=_Recorder(), artifacts=tmp_path, seed=0,
                      rng=np.random.default_rng(0), log=logging.getLogger("dodecapen-igtl-test"))


def test_instrument_pose_reaches_an_openigtlink_client(tmp_path):
    port = _free_port()
    config = DodecapenPlugin().validate({"model": "nominal", "pivot": False, "igtl_port": port})
    model = nominal_model()
    frames = FrameRegistry()
    camera = _PenCamera(model, port, 6, frames)
    try:
        results = Procedure(_ctx(camera, frames, tmp_path), config).run()
    finally:
        if camera.client is not None:
            camera.client.stop()
    assert results.data["summary"]["raw_tracked_pct"] == 100
    assert len(camera.received) >= 4 and all(m is not None and p is not None for m, p, _ in camera.received)
    for (msg, pen, T_true), sent in zip(camera.received, camera.sent):
        expected = np.array(sent, dtype=float)
        expected[:3, 3] *= 1000.0  # OpenIGTLink carries mm
        np.testing.assert_allclose(msg.matrix, expected, atol=1e-3)
        T_pen = np.array(pen.matrix, dtype=float)
        T_pen[:3, 3] /= 1000.0
        e = pose_error(T_pen, T_true)  # the streamed pen pose is the tracked one: the true pose within the noise
        assert e.translation_mm < 1.0 and e.rotation_deg < 1.0, e
