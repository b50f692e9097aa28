"""A live camera read on its own thread: every frame reaches the view, a slow consumer gets the newest one,
and the overlays it shows stay attached to the frame they were computed on."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from surgapp.devices.factory import DeviceEnv
from surgapp.devices.live import CameraReader
from surgapp.devices.playback import open_playback_camera
from surgapp.errors import EndOfStream
from surgapp.frames import FrameRegistry
from surgapp.plugin.context import RunContext
from surgapp.plugin.visuals import Text, VisualSink

FPS = 40.0
N = 16


@pytest.fixture
def camera(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    for i in range(N):
        cv2.imwrite(str(d / f"{i:03d}.png"), np.full((8, 8, 3), i, np.uint8))
    t0 = time.monotonic()
    env = DeviceEnv(frames=FrameRegistry(), clock=lambda: time.monotonic() - t0)
    return open_playback_camera("camera", {"path": str(d), "fps": FPS, "realtime": True,
                                           "approximate_intrinsics": True}, env).open()


def test_a_slow_consumer_gets_the_newest_frame_and_the_view_gets_every_one(camera) -> None:
    assert camera.live
    seen: list[int] = []
    reader = CameraReader(camera, lambda f: seen.append(f.index)).start(yield_cpu=False)
    taken = []
    try:
        with pytest.raises(EndOfStream):
            while True:
                frame = reader.grab()
                taken.append(frame.index)
                assert int(frame.image[0, 0, 0]) == frame.index  # the image of that frame, not another's
                time.sleep(2.5 / FPS)  # a consumer that needs 2.5 frame periods per frame
    finally:
        reader.close()
    # the view: every frame the camera delivered, in order (on an idle machine all N: camera.skipped == 0;
    # a heavily loaded one may make the reader itself late)
    assert seen == sorted(set(seen)) and len(seen) == N - camera.skipped and len(seen) >= N / 2
    assert taken == sorted(set(taken)) and taken[-1] == N - 1  # newest first, never one twice, the last one
    assert set(taken) <= set(seen) and len(taken) < len(seen)  # the consumer skipped what it had no time for
    assert reader.skipped == len(seen) - len(taken)


def test_frames_of_shows_a_live_camera_at_its_rate_with_the_overlays_of_the_frame_they_belong_to(camera) -> None:
    sink = VisualSink()
    scenes = []
    sink.subscribe(scenes.append)
    ctx = RunContext(frames=FrameRegistry(), devices={"camera": camera}, recorder=None, artifacts=None, seed=0,
                     rng=np.random.default_rng(0), log=__import__("logging").getLogger("test"), visuals=sink)
    handled = []
    priority = {}

    def plugin() -> None:
        for frame in ctx.frames_of("camera"):
            time.sleep(2.5 / FPS)
            # the items belong to this frame; the picture is newer by the time they are shown
            sink.replace("p/", [Text("p/t", f"frame {frame.index}")], frame=frame)
            handled.append(frame.index)
        priority["after"] = __import__("os").getpriority(0, threading.get_native_id())

    t = threading.Thread(target=plugin)
    t.start()
    t.join(10)
    assert not t.is_alive()
    backgrounds = [s.background.index for s in scenes if s.background is not None]
    assert len(set(backgrounds)) == N - camera.skipped  # every frame the camera delivered became the picture
    assert backgrounds == sorted(backgrounds)  # never an older picture after a newer one
    assert len(handled) < len(set(backgrounds))
    for s in scenes:
        if s.overlay_frame is not None:
            assert s.items["p/t"].text == f"frame {s.overlay_frame.index}"  # items and their frame together
            assert s.overlay_frame.index <= s.background.index
    assert priority["after"] >= 5  # the consumer yielded the CPU to the reader (CONSUMER_NICE)


def test_without_a_view_or_for_a_camera_that_is_not_live_every_frame_goes_to_the_plugin(tmp_path, camera) -> None:
    ctx = RunContext(frames=FrameRegistry(), devices={"camera": camera}, recorder=None, artifacts=None, seed=0,
                     rng=np.random.default_rng(0), log=__import__("logging").getLogger("test"))
    got = [f.index for f in ctx.frames_of("camera", max_frames=3)]
    assert got == [0, 1, 2]  # no sink: no reader thread, the camera's own grab
    assert not any(t.name.startswith("surgapp-camera") for t in threading.enumerate())


def test_once_the_live_loop_ends_a_frame_the_plugin_shows_is_the_picture_again(camera) -> None:
    """A pen camera shown live while a plugin calibrates, then a scope video the plugin shows itself: the
    scope must become the picture (not be taken for the overlays' frame of a camera no longer live)."""
    from surgapp.devices.base import CameraFrame
    sink = VisualSink()
    ctx = RunContext(frames=FrameRegistry(), devices={"camera": camera}, recorder=None, artifacts=None, seed=0,
                     rng=np.random.default_rng(0), log=__import__("logging").getLogger("test"), visuals=sink)
    out = {}

    def plugin() -> None:
        for frame in ctx.frames_of("camera", max_frames=3):
            sink.replace("p/", [Text("p/t", f"frame {frame.index}")], frame=frame)
        out["during"] = sink.snapshot()
        scope = CameraFrame(np.zeros((8, 8, 3), np.uint8), 1.0, camera.K, camera.dist, "scope", 0)
        sink.replace("p/", [Text("p/t", "tool")])
        sink.show_frame(scope)
        out["after"] = sink.snapshot()

    t = threading.Thread(target=plugin)
    t.start()
    t.join(10)
    assert out["during"].background.frame == "camera" and out["during"].overlay_frame is not None
    assert out["after"].background.frame == "scope" and out["after"].camera_frame == "scope"
