"""The AR view as two layers a painter composites: the camera picture and the VTK scene overlay.

A live view shows 30 camera images a second but its 3D scene changes only when an item or a pose
does, so the two are prepared apart, at the size they are shown:

- ``display_picture``: the camera image with its 2D overlays, undistorted (``compose_background``) and
  resized to the letterboxed viewport (cv2, which releases the GIL: this runs on a worker thread);
- ``OverlayRenderer``: the scene's 3D items rendered offscreen (EGL off the main thread) through the
  camera's intrinsics scaled to the viewport, over a transparent background, as premultiplied RGBA;
  rendered again only when the items, their poses at the image's stamp or the viewport change.

Both use ``surgapp.render.ar_view`` and ``scene`` like the offscreen batch renderer, so the GUI and the
batch AR frames project the same way (within 1 px of ``cv2.projectPoints``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from vtkmodules.util.numpy_support import vtk_to_numpy
from vtkmodules.vtkCommonCore import vtkUnsignedCharArray
from vtkmodules.vtkRenderingCore import vtkRenderer

from surgapp.plugin.visuals import Mesh, Points, Polyline, Scene
from surgapp.render.ar_camera import Intrinsics, set_camera
from surgapp.render.ar_view import compose_background, viewport_pixels
from surgapp.render.scene import PoseCache, SceneLayer

SCENE_ITEMS = (Mesh, Polyline, Points)


@dataclass(frozen=True)
class Viewport:
    """Where the image is shown in a widget: the letterboxed rectangle (x0, y0 from the TOP, w, h)."""

    x0: int
    y0: int
    width: int
    height: int

    @classmethod
    def fit(cls, widget_size: tuple[int, int], image_size: tuple[int, int]) -> "Viewport":
        x0, y0_bottom, vw, vh = viewport_pixels(widget_size, image_size)
        return cls(x0, max(1, int(widget_size[1])) - y0_bottom - vh, vw, vh)

    @property
    def size(self) -> tuple[int, int]:
        return (self.width, self.height)


def display_intrinsics(frame: Any, viewport: Viewport) -> Intrinsics:
    """The frame's camera intrinsics for its image resampled to the viewport (pixel centres kept)."""
    h, w = frame.image.shape[:2]
    intr = Intrinsics.from_K(frame.K, (w, h))
    return intr.scaled(viewport.width / w, viewport.height / h)


def display_picture(frame: Any, scene: Scene, viewport: Viewport) -> np.ndarray:
    """The camera image as shown: overlays drawn, undistorted, resized to the viewport (BGR uint8, contiguous).

    Undistortion and resizing are one remap straight from the view's pixels into the raw image (through
    the display intrinsics), so a 1280x720 frame shown at 860x484 costs a remap of the smaller size."""
    img = compose_background(frame, scene, undistort=False)
    h, w = img.shape[:2]
    dist = np.asarray(getattr(frame, "dist", None) if getattr(frame, "dist", None) is not None else [], float).ravel()
    if dist.size and np.any(dist != 0):
        intr = display_intrinsics(frame, viewport)
        mx, my = _display_maps(np.asarray(frame.K, float).tobytes(), dist.tobytes(), (intr.fx, intr.fy, intr.cx, intr.cy),
                               viewport.size)
        img = cv2.remap(img, mx, my, cv2.INTER_LINEAR)
    elif (w, h) != viewport.size:
        img = cv2.resize(img, viewport.size, interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(img)


@functools.lru_cache(maxsize=8)
def _display_maps(K: bytes, dist: bytes, display: tuple[float, float, float, float],
                  size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Remap tables from the view's pixels (pinhole, display intrinsics) into the raw distorted image."""
    fx, fy, cx, cy = display
    K_display = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return cv2.initUndistortRectifyMap(np.frombuffer(K, float).reshape(3, 3), np.frombuffer(dist, float), None,
                                       K_display, size, cv2.CV_16SC2)


def scene_key(scene: Scene, poses: PoseCache, intr: Intrinsics) -> tuple:
    """What the overlay's pixels depend on: the 3D items, the poses of their frames, the projection."""
    parts = []
    for key, item in sorted(scene.items.items()):
        if isinstance(item, SCENE_ITEMS):
            T = poses.get(item.frame)
            parts.append((key, item, None if T is None else np.round(T, 9).tobytes()))
    return (intr, tuple(parts))


class OverlayRenderer:
    """The scene's 3D items over a transparent background, re-rendered only when ``scene_key`` changes.

    Not thread-safe: create and use it on one thread (its VTK context lives there).
    """

    def __init__(self) -> None:
        self.window: Any = None
        self.renderer: vtkRenderer | None = None
        self.layer: SceneLayer | None = None
        self._key: tuple | None = None
        self._rgba: np.ndarray | None = None
        self.renders = 0  # VTK renders done (the rest were served from the cache)

    def render(self, scene: Scene, frames: Any, intr: Intrinsics, stamp: float | None = None) -> np.ndarray | None:
        """Premultiplied RGBA (h, w, 4), row 0 at the top, or None when no 3D item can be placed."""
        camera = scene.camera_frame or (scene.background.frame if scene.background is not None else None)
        poses = PoseCache(frames, camera or "__no_camera__", stamp)
        key = scene_key(scene, poses, intr)
        if key == self._key:
            return self._rgba
        self._key = key
        if not any(T is not None for _, _, T in key[1]):
            self._rgba = None
            if self.layer is not None:  # drop actors of items that went away
                self.layer.update(Scene(), poses)
            return None
        self._ensure_window((intr.width, intr.height))
        set_camera(self.renderer.GetActiveCamera(), intr, np.eye(4))
        self.layer.update(scene, poses, viewport_height=intr.height)
        self.window.Render()
        self.renders += 1
        self._rgba = read_rgba(self.window)
        return self._rgba

    def _ensure_window(self, size: tuple[int, int]) -> None:
        from surgapp.render.offscreen import offscreen_window
        if self.window is None:
            self.window = offscreen_window(size)
            self.window.SetAlphaBitPlanes(1)
            self.renderer = vtkRenderer()
            self.renderer.SetBackground(0.0, 0.0, 0.0)
            self.renderer.SetBackgroundAlpha(0.0)
            # order-independent transparency costs 3-4x per frame on software GL; the overlay's few
            # translucent faces (marker faces, planes) blend in draw order instead
            self.renderer.UseOITOff()
            self.window.AddRenderer(self.renderer)
            self.layer = SceneLayer(self.renderer)
        elif tuple(self.window.GetSize()) != tuple(size):
            self.window.SetSize(int(size[0]), int(size[1]))

    def close(self) -> None:
        if self.window is not None:
            self.window.Finalize()
            self.window = None


def read_rgba(render_window: Any) -> np.ndarray:
    """The window's pixels as RGBA (H, W, 4) uint8, row 0 at the top (VTK's alpha blending leaves them
    premultiplied)."""
    w, h = render_window.GetSize()
    arr = vtkUnsignedCharArray()
    render_window.GetRGBACharPixelData(0, 0, w - 1, h - 1, 0, arr)
    return np.ascontiguousarray(vtk_to_numpy(arr).reshape(h, w, 4)[::-1])
