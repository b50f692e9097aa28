"""ARFrameWriter saves AR overlay PNGs from a VisualSink; offscreen rendering works with no display (EGL)."""

from __future__ import annotations

import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from surgapp.devices.base import CameraFrame
from surgapp.frames import FrameRegistry
from surgapp.render.offscreen import ARFrameWriter
from surgapp.plugin.visuals import Points, VisualSink

K = np.array([[400.0, 0, 150.0], [0, 440.0, 110.0], [0, 0, 1]])


def frame(i: int) -> CameraFrame:
    img = np.full((240, 320, 3), 40, np.uint8)
    return CameraFrame(img, float(i), K, np.zeros(5), "cam", index=i)


def test_writer_saves_every_nth_frame_with_the_scene(tmp_path) -> None:
    reg = FrameRegistry(clock=lambda: 0.0)
    reg.set("world", "cam", np.eye(4), static=True)
    sink = VisualSink()
    writer = ARFrameWriter(tmp_path / "ar", reg, every=2).attach(sink)
    sink.put(Points("tip", "world", ((0.0, 0.0, 0.5),), color=(1.0, 1.0, 0.0), radius=0.004))
    for i in range(5):
        sink.show_frame(frame(i))
        sink.put(Points("tip", "world", ((0.0, 0.0, 0.5),), color=(1.0, 1.0, 0.0), radius=0.004))
    writer.close()
    names = sorted(p.name for p in (tmp_path / "ar").glob("*.png"))
    assert names == ["ar_000000.png", "ar_000002.png", "ar_000004.png"]
    img = cv2.imread(str(tmp_path / "ar" / "ar_000002.png"))
    ys, xs = np.nonzero((img[:, :, 2] > 200) & (img[:, :, 1] > 200) & (img[:, :, 0] < 100))
    assert abs(xs.mean() - 150.0) < 1.0 and abs(ys.mean() - 110.0) < 1.0  # the principal point, by projection
    assert abs(int(img[5, 5, 0]) - 40) <= 2  # background image behind


def test_writer_refuses_to_overwrite(tmp_path) -> None:
    (tmp_path / "ar_000000.png").write_bytes(b"keep")
    sink = VisualSink()
    writer = ARFrameWriter(tmp_path, None).attach(sink)
    sink.show_frame(frame(0))
    writer.close()
    assert (tmp_path / "ar_000000.png").read_bytes() == b"keep"
    assert writer.errors and "already exists" in writer.errors[0]


def test_every_must_be_positive(tmp_path) -> None:
    with pytest.raises(ValueError, match="every"):
        ARFrameWriter(tmp_path, None, every=0)


def test_render_without_display_uses_egl() -> None:
    code = ("import numpy as np\n"
            "from surgapp.render.offscreen import render_ar, OffscreenAR\n"
            "from surgapp.devices.base import CameraFrame\n"
            "from surgapp.plugin.visuals import Scene\n"
            "K = np.array([[300., 0, 80], [0, 300., 60], [0, 0, 1]])\n"
            "img = np.full((120, 160, 3), 200, np.uint8)\n"
            "rgb = render_ar(Scene({}, 'cam', CameraFrame(img, 0., K, np.zeros(5), 'cam')), None)\n"
            "v = OffscreenAR((16, 16)); print(v.window.GetClassName(), int(rgb.mean()))\n")
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    name, mean = out.stdout.split()
    assert name == "vtkEGLRenderWindow" and int(mean) == 200


def test_writer_thread_renders_with_egl() -> None:
    """The writer renders off the main thread, so it must not use X (Xlib is not thread-safe)."""
    import threading
    from surgapp.render.offscreen import offscreen_window
    names = []
    t = threading.Thread(target=lambda: names.append(offscreen_window((8, 8)).GetClassName()))
    t.start()
    t.join()
    assert names == ["vtkEGLRenderWindow"]
