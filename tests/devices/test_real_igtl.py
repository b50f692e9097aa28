"""OpenIGTLink over loopback against a real pyigtl server/client started by the test (127.0.0.1 only)."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pyigtl = pytest.importorskip("pyigtl")

from surgapp.session.clock import SimClock  # noqa: E402
from surgapp.devices.factory import DeviceEnv, open_device  # noqa: E402
from surgapp.devices.igtl import IGTLStreamer  # noqa: E402
from surgapp.errors import ConfigError, DeviceError  # noqa: E402
from surgapp.frames import FrameRegistry  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def server():
    """A PLUS-Server-like OpenIGTLink server (created on the main thread, as pyigtl requires)."""
    srv = pyigtl.OpenIGTLinkServer(port=_free_port(), local_server=True)
    yield srv
    srv.stop()


def _pose_mm(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-200, 200, 3)  # millimetres, as IGTL carries them
    return T


def _wait(pred, timeout=2.0):
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("timed out")
        time.sleep(0.005)


def test_tracker_reads_transforms_in_metres_and_publishes_them(server):
    frames = FrameRegistry()
    env = DeviceEnv(frames=frames, clock=time.monotonic)
    tracker = open_device("tracker", "tracker", {"backend": "igtl", "port": server.port, "frame": "plus",
                                                 "tools": {"stylus": "StylusToTracker", "ref": "RefToTracker"},
                                                 "visible_timeout": 0.3}, env)
    with tracker:
        _wait(server.is_connected)
        T_mm = _pose_mm(1)
        server.send_message(pyigtl.TransformMessage(T_mm, device_name="StylusToTracker"), wait=True)
        server.send_message(pyigtl.TransformMessage(_pose_mm(9), device_name="OtherToTracker"), wait=True)
        sample = tracker.read(timeout=2.0)
        expected = T_mm.copy()
        expected[:3, 3] /= 1000.0
        np.testing.assert_allclose(sample.tools["stylus"].T_tracker_tool, expected, atol=1e-6)  # float32 on the wire
        assert not sample.tools["ref"].visible and set(sample.tools) == {"stylus", "ref"}
        np.testing.assert_allclose(frames.lookup("plus", "stylus"), expected, atol=1e-6)
        # The reference arrives; the stylus stops: after visible_timeout it is "not visible".
        time.sleep(0.35)
        server.send_message(pyigtl.TransformMessage(_pose_mm(2), device_name="RefToTracker"), wait=True)
        sample = tracker.read(timeout=2.0)
        assert sample.tools["ref"].visible and not sample.tools["stylus"].visible


def test_tracker_times_out_with_a_clear_error(server):
    env = DeviceEnv(frames=None, clock=time.monotonic)
    with open_device("t", "tracker", {"backend": "igtl", "port": server.port, "tools": ["ToolToTracker"]}, env) as t:
        with pytest.raises(DeviceError, match="no TRANSFORM message for ToolToTracker"):
            t.read(timeout=0.2)


def test_camera_reads_image_messages(server):
    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    stop = threading.Event()

    def pump():  # a video source streaming IMAGE messages
        while not stop.is_set():
            if server.is_connected():
                server.send_message(pyigtl.ImageMessage(rgb[None], device_name="Video"), wait=False)
            time.sleep(0.02)

    thread = threading.Thread(target=pump, daemon=True)
    thread.start()
    try:
        env = DeviceEnv(frames=None, clock=time.monotonic)
        cam = open_device("cam", "camera", {"backend": "igtl", "port": server.port, "device_name": "Video",
                                            "approximate_intrinsics": True}, env)
        with cam:
            f0, f1 = cam.grab(2.0), cam.grab(2.0)
            assert cam.size == (64, 48) and (f0.index, f1.index) == (0, 1)
            np.testing.assert_array_equal(f1.image, rgb[:, :, ::-1])  # RGB on the wire, BGR inside
    finally:
        stop.set()
        thread.join()


def test_streamer_sends_registry_transforms_in_mm():
    frames = FrameRegistry(clock=SimClock(1.0))
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix()
    T[:3, 3] = [0.1, -0.05, 0.3]
    frames.set("tracker", "needle", T, stamp=1.0)
    port = _free_port()
    with IGTLStreamer(frames, [("tracker", "needle", "NeedleToTracker"), ("tracker", "missing", "X")],
                      port=port) as streamer:
        client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)
        try:
            _wait(streamer.connected)
            assert streamer.send() == 1  # the missing transform is skipped, not an error
            msg = client.wait_for_message("NeedleToTracker", timeout=2.0)
            assert msg is not None
            expected = T.copy()
            expected[:3, 3] *= 1000.0
            np.testing.assert_allclose(msg.matrix, expected, atol=1e-4)
            streamer.start(rate_hz=50)
            msg2 = client.wait_for_message("NeedleToTracker", timeout=2.0)
            assert msg2 is not None and streamer.sent >= 2
        finally:
            client.stop()


def test_connect_failure_and_bad_params():
    env = DeviceEnv(frames=None, clock=time.monotonic)
    port = _free_port()  # nothing listens here
    t = open_device("t", "tracker", {"backend": "igtl", "port": port, "tools": ["A"], "connect_timeout": 0.2}, env)
    with pytest.raises(DeviceError, match=f"cannot connect to an OpenIGTLink server at 127.0.0.1:{port}"):
        t.open()
    with pytest.raises(ConfigError, match="list the TRANSFORM device names"):
        open_device("t", "tracker", {"backend": "igtl", "tools": []}, env)
    with pytest.raises(ConfigError, match="did you mean 'port'"):
        open_device("t", "tracker", {"backend": "igtl", "tools": ["A"], "prot": 1}, env)
    with pytest.raises(ConfigError, match="each transform is"):
        IGTLStreamer(FrameRegistry(), [("a", "b")], port=_free_port())


def test_round_trip_streamer_to_tracker_backend():
    """Our two ends against each other: registry -> IGTLStreamer (server) -> TRANSFORM messages in mm ->
    the igtl tracker backend (client) -> another registry, in metres, equal to what was sent.  A transform
    that goes stale on the sending side stops being sent, so the receiver reports it "not visible"; a
    server that goes away is a clear error."""
    clock = SimClock(5.0)
    sender = FrameRegistry(clock=clock)
    rng = np.random.default_rng(12)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-0.2, 0.2, 3)
    sender.set("polaris", "stylus", T, stamp=5.0)
    port = _free_port()
    received = FrameRegistry()
    env = DeviceEnv(frames=received, clock=time.monotonic)
    streamer = IGTLStreamer(sender, [("polaris", "stylus", "StylusToTracker")], port=port, max_age=0.5)
    tracker = open_device("tracker", "tracker", {"backend": "igtl", "port": port, "frame": "slicer",
                                                 "tools": {"pen": "StylusToTracker"}, "visible_timeout": 0.2}, env)
    try:
        with tracker:
            _wait(streamer.connected)
            assert streamer.send() == 1
            sample = tracker.read(timeout=2.0)
            np.testing.assert_allclose(sample.tools["pen"].T_tracker_tool, T, atol=1e-6)  # float32 on the wire
            np.testing.assert_allclose(received.lookup("slicer", "pen"), T, atol=1e-6)
            clock.advance(1.0)  # the sender's stylus pose is now 1 s old, beyond max_age
            assert streamer.send() == 0
            time.sleep(0.25)
            t0 = time.monotonic()
            sample = tracker.read(timeout=2.0)  # out of view is a sample, not an error
            assert not sample.tools["pen"].visible
            assert time.monotonic() - t0 < 1.0  # returned after visible_timeout, not the read timeout
            streamer.close()
            with pytest.raises(DeviceError, match="closed the connection"):
                tracker.read(timeout=2.0)
    finally:
        streamer.close()
