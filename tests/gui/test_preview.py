"""Frames from a run's worker processes reach the VisualSink (the GUI's AR view) through the preview server."""

from __future__ import annotations

import multiprocessing
import time

import numpy as np

from surgapp.plugin.visuals import Overlay2D, Text, VisualSink
from surgapp.session import preview


def _worker_sends(n: int) -> int:
    """In a spawned process: send n frames as fast as due() allows; returns how many went out."""
    sent = 0
    end = time.monotonic() + 10
    while sent < n and time.monotonic() < end:
        if preview.due():
            img = np.full((48, 64, 3), 10 * (sent + 1), np.uint8)
            items = [Overlay2D("marks", "cam", points=((5.0, 6.0),), label=f"f{sent}"), Text("line", f"frame {sent}")]
            T = np.eye(4)
            T[:3, 3] = [0.1 * sent, 0.0, 0.5]
            sent += preview.send(img, np.eye(3), np.zeros(5), "cam", items, index=sent, T_world_camera=T)
        time.sleep(0.005)
    return sent


def test_a_spawned_worker_frames_reach_the_sink_under_the_preview_camera() -> None:
    sink = VisualSink()
    with preview.PreviewServer(sink, clock=lambda: 42.0, interval_s=0.05):
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(1) as pool:
            assert pool.apply(_worker_sends, (3,)) == 3
        end = time.monotonic() + 5
        while sink.snapshot().background is None or sink.snapshot().background.index != 2:
            assert time.monotonic() < end, "the worker's frames did not arrive"
            time.sleep(0.01)
    scene = sink.snapshot()
    bg = scene.background
    assert bg.frame == "preview/cam" and bg.stamp == 42.0 and bg.image.shape == (48, 64, 3)
    assert int(bg.image[0, 0, 0]) == 30  # the third frame's pixels, unchanged
    marks = scene.items["preview/marks"]
    assert marks.camera == "preview/cam" and marks.points == ((5.0, 6.0),) and marks.label == "f2"
    assert scene.items["preview/line"].text == "frame 2"
    assert scene.items["preview/path"].frame == "world"
    assert np.allclose(scene.items["preview/path"].points, [(0.0, 0.0, 0.5), (0.1, 0.0, 0.5), (0.2, 0.0, 0.5)])
    assert np.allclose(scene.items["preview/frustum"].points[0], (0.2, 0.0, 0.5))  # its apex: the last camera
    assert preview.ENV not in __import__("os").environ  # the server's address is gone with it


def test_without_a_server_nothing_is_due_and_nothing_is_sent(monkeypatch) -> None:
    monkeypatch.delenv(preview.ENV, raising=False)
    assert not preview.due()
    assert not preview.send(np.zeros((4, 4, 3), np.uint8), np.eye(3), None, "cam")


def test_a_client_without_the_token_is_ignored(monkeypatch) -> None:
    sink = VisualSink()
    with preview.PreviewServer(sink, interval_s=0.0) as server:
        host, port, token, interval = preview._config()
        monkeypatch.setenv(preview.ENV, f"{host}:{port}:{'0' * 32}:{interval}")
        monkeypatch.setitem(preview._state, "sock", None)
        monkeypatch.setitem(preview._state, "broken", False)
        assert preview.send(np.zeros((4, 4, 3), np.uint8), np.eye(3), None, "cam")
        time.sleep(0.3)
        assert server.received == 0 and sink.snapshot().background is None
        preview._state["sock"].close()
