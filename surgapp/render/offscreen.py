"""Offscreen AR rendering (EGL when there is no display): the GUI's AR view as images and PNG artifacts.

``render_ar`` renders one Scene to an array; ``ARFrameWriter`` attaches to a run's VisualSink and
saves an AR overlay PNG for every Nth new camera image, for batch runs and reports.
"""

from __future__ import annotations

import logging
import os
import threading
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
from vtkmodules.util.numpy_support import vtk_to_numpy
from vtkmodules.vtkCommonCore import vtkUnsignedCharArray

from surgapp.results.fileio import atomic_write_bytes
from surgapp.render.ar_view import ARRenderer
from surgapp.plugin.visuals import Scene, VisualSink

log = logging.getLogger(__name__)


def offscreen_window(size: tuple[int, int]):
    """A hidden render window.

    EGL (no X at all) without a display, and off the main thread: Xlib is not thread-safe, and in the
    GUI process the main thread's Qt owns the X connection.  The platform's default window otherwise.
    """
    rw = None
    if not os.environ.get("DISPLAY") or threading.current_thread() is not threading.main_thread():
        try:
            from vtkmodules.vtkRenderingOpenGL2 import vtkEGLRenderWindow
            rw = vtkEGLRenderWindow()
        except ImportError:  # a VTK build without EGL
            rw = None
    if rw is None:
        from vtkmodules.vtkRenderingCore import vtkRenderWindow
        rw = vtkRenderWindow()
    rw.SetOffScreenRendering(1)
    rw.SetSize(int(size[0]), int(size[1]))
    rw.SetMultiSamples(0)
    return rw


def write_png(path: Path, rgb: np.ndarray, *, overwrite: bool = False) -> Path:
    """An RGB image as a PNG, written atomically."""
    ok, png = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    if not ok:
        raise ValueError(f"cannot encode {path} as PNG")
    return atomic_write_bytes(path, png.tobytes(), overwrite=overwrite, backup=False)


def read_pixels(render_window) -> np.ndarray:
    """The window's back buffer as an RGB (H, W, 3) uint8 array, row 0 at the top."""
    w, h = render_window.GetSize()
    arr = vtkUnsignedCharArray()
    render_window.GetPixelData(0, 0, w - 1, h - 1, 0, arr, 0)
    return vtk_to_numpy(arr).reshape(h, w, 3)[::-1].copy()


class OffscreenAR:
    """A reusable offscreen AR view; not thread-safe: use it from one thread."""

    def __init__(self, size: tuple[int, int]) -> None:
        self.size = (int(size[0]), int(size[1]))
        self.window = offscreen_window(self.size)
        self.ar = ARRenderer(self.window, placeholder="no camera image")

    def render(self, scene: Scene, frames: Any) -> np.ndarray:
        """RGB (H, W, 3) of ``scene`` drawn through its camera."""
        self.ar.update(scene, frames, self.size)
        self.window.Render()
        return read_pixels(self.window)

    def close(self) -> None:
        self.window.Finalize()


def render_ar(scene: Scene, frames: Any, size: tuple[int, int] | None = None) -> np.ndarray:
    """Render ``scene`` offscreen through its background camera; RGB (H, W, 3) at ``size`` (the image's by default)."""
    if size is None:
        if scene.background is None:
            raise ValueError("render_ar needs a size when the scene has no camera image (scene.background)")
        h, w = scene.background.image.shape[:2]
        size = (w, h)
    view = OffscreenAR(size)
    try:
        return view.render(scene, frames)
    finally:
        view.close()


class ARFrameWriter:
    """Save ``ar_%06d.png`` AR overlay frames into ``out_dir`` as a run publishes camera images.

    Rendering happens on a private thread (VTK contexts stay on one thread and the plugin is not
    slowed beyond a bounded queue); poses are looked up at the image's stamp when rendered.
    Existing PNGs in ``out_dir`` are never overwritten (FileExistsRefused is logged, the frame skipped).
    """

    def __init__(self, out_dir: str | os.PathLike, frames: Any, *, every: int = 1,
                 size: tuple[int, int] | None = None, max_queue: int = 4) -> None:
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        self.out_dir = Path(out_dir)
        self.frames = frames
        self.every = every
        self.size = size
        self.written: list[Path] = []
        self.errors: list[str] = []
        self._seen = 0
        self._last_bg: Any = None
        self._queue: list[Scene] = []
        self._cv = threading.Condition()
        self._max_queue = max_queue
        self._closed = False
        self._unsubscribe: Callable[[], None] | None = None
        self._thread = threading.Thread(target=self._loop, name="ar-frame-writer", daemon=True)
        self._thread.start()

    def attach(self, sink: VisualSink) -> "ARFrameWriter":
        """Start writing from ``sink``'s updates; returns self."""
        self._unsubscribe = sink.subscribe(self._on_scene)
        return self

    def _on_scene(self, scene: Scene) -> None:
        bg = scene.background
        if bg is None or bg is self._last_bg:
            return
        self._last_bg = bg
        self._seen += 1
        if (self._seen - 1) % self.every:
            return
        with self._cv:
            while len(self._queue) >= self._max_queue and not self._closed:
                self._cv.wait(0.5)
            self._queue.append(scene)
            self._cv.notify_all()

    def _loop(self) -> None:
        view: OffscreenAR | None = None
        try:
            while True:
                with self._cv:
                    while not self._queue and not self._closed:
                        self._cv.wait(0.5)
                    if not self._queue:
                        return
                    scene = self._queue.pop(0)
                    self._cv.notify_all()
                h, w = scene.background.image.shape[:2]
                size = self.size or (w, h)
                if view is None or view.size != tuple(size):
                    if view is not None:
                        view.close()
                    view = OffscreenAR(size)
                self._write(view.render(scene, self.frames), scene.background)
        finally:
            if view is not None:
                view.close()

    def _write(self, rgb: np.ndarray, bg: Any) -> None:
        index = int(getattr(bg, "index", len(self.written)))
        path = self.out_dir / f"ar_{index:06d}.png"
        try:
            self.written.append(write_png(path, rgb))
        except Exception as exc:  # a refused overwrite or a full disk must not stop the run
            self.errors.append(str(exc))
            log.warning("AR frame not saved: %s", exc)

    def close(self) -> None:
        """Stop listening, render what is queued, and wait for the writer thread."""
        if self._unsubscribe is not None:
            try:
                self._unsubscribe()
            except ValueError:
                pass
            self._unsubscribe = None
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self._thread.join()

    def __enter__(self) -> "ARFrameWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
