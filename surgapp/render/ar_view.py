"""The AR camera view in any vtkRenderWindow: camera image behind, the scene through the calibrated camera.

Three renderers share the window: a dark fill (layer 0), the camera image letterboxed to keep its
aspect (layer 0, drawn over the fill, as that renderer's textured background), and the scene
(layer 1) with the same viewport and a vtkCamera set from the image's intrinsics and the camera's
registry pose.  The Qt widget and the
offscreen renderer both drive this class, so the GUI and batch artifacts look the same.
"""

from __future__ import annotations

import functools
from typing import Any

import cv2
import numpy as np
from vtkmodules.util.numpy_support import numpy_to_vtk
from vtkmodules.vtkCommonDataModel import vtkImageData
from vtkmodules.vtkRenderingCore import vtkRenderer, vtkTextActor, vtkTexture

from surgapp.render.ar_camera import Intrinsics, set_camera
from surgapp.render.scene import PoseCache, SceneLayer
from surgapp.plugin.visuals import Overlay2D, Scene

BACKDROP = (0.075, 0.085, 0.10)
DEFAULT_INTRINSICS = Intrinsics(800.0, 800.0, 639.5, 359.5, 1280, 720)


def compose_background(frame: Any, scene: Scene, undistort: bool = True) -> np.ndarray:
    """The camera image to show (BGR uint8): the scene's Overlay2D marks drawn on it, then undistorted.

    Overlays are pixels on the raw image, so they are drawn before the undistortion; the result is a
    pinhole image matching the VTK camera built from ``frame.K`` (no distortion in VTK's projection).
    """
    img = np.ascontiguousarray(frame.image)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    overlays = [it for it in scene.items.values()
                if isinstance(it, Overlay2D) and it.camera in (frame.frame, scene.camera_frame)]
    if overlays:
        img = img.copy()
        for ov in overlays:
            draw_overlay(img, ov)
    dist = getattr(frame, "dist", None)
    dist = np.zeros(0) if dist is None else np.asarray(dist, float).ravel()
    if undistort and dist.size and np.any(dist != 0):
        mx, my = _undistort_maps(np.asarray(frame.K, float).tobytes(), dist.tobytes(), img.shape[1], img.shape[0])
        img = cv2.remap(img, mx, my, cv2.INTER_LINEAR)
    return img


@functools.lru_cache(maxsize=8)
def _undistort_maps(K: bytes, dist: bytes, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Remap tables from the distorted image to the pinhole image with the same K (cached per camera)."""
    Km = np.frombuffer(K, float).reshape(3, 3)
    return cv2.initUndistortRectifyMap(Km, np.frombuffer(dist, float), None, Km, (w, h), cv2.CV_16SC2)


def draw_overlay(img: np.ndarray, ov: Overlay2D) -> None:
    """Draw one Overlay2D in place (sub-pixel positions through cv2's fixed-point shift)."""
    shift = 4
    s = 1 << shift
    color = tuple(int(c) for c in ov.color)
    thick = max(1, round(img.shape[0] / 480))
    for line in ov.lines:
        pts = np.round(np.asarray(line, float).reshape(-1, 1, 2) * s).astype(np.int32)
        if len(pts) >= 2:
            cv2.polylines(img, [pts], False, color, thick, cv2.LINE_AA, shift)
    for p in ov.points:
        c = tuple(int(round(v * s)) for v in p[:2])
        cv2.circle(img, c, 3 * thick * s, color, thick, cv2.LINE_AA, shift)
    if ov.label:
        anchor = ov.points[0] if ov.points else (ov.lines[0][0] if ov.lines and ov.lines[0] else (10, 30))
        org = (int(anchor[0]) + 8, int(anchor[1]) - 8)
        cv2.putText(img, ov.label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.5 * thick, (0, 0, 0), 3 * thick, cv2.LINE_AA)
        cv2.putText(img, ov.label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.5 * thick, color, thick, cv2.LINE_AA)


def bgr_to_vtk_image(img: np.ndarray, out: vtkImageData | None = None) -> vtkImageData:
    """A BGR (H, W, 3) array as RGB vtkImageData with row 0 at the top of the picture."""
    h, w = img.shape[:2]
    rgb = np.ascontiguousarray(img[::-1, :, ::-1]).reshape(-1, 3)
    out = out or vtkImageData()
    out.SetDimensions(w, h, 1)
    out.SetSpacing(1.0, 1.0, 1.0)
    out.SetOrigin(0.0, 0.0, 0.0)
    arr = numpy_to_vtk(rgb, deep=True)
    arr.SetName("rgb")
    out.GetPointData().SetScalars(arr)
    out.Modified()
    return out


def viewport_pixels(window_size: tuple[int, int], image_size: tuple[int, int]) -> tuple[int, int, int, int]:
    """The integer pixel rectangle (x0, y0, w, h) of the letterboxed image in the window (y from the bottom)."""
    ww, wh = max(1, int(window_size[0])), max(1, int(window_size[1]))
    iw, ih = image_size
    k = min(ww / iw, wh / ih)
    vw, vh = max(1, round(iw * k)), max(1, round(ih * k))
    return ((ww - vw) // 2, (wh - vh) // 2, vw, vh)


class ARRenderer:
    """Owns the AR view's renderers inside ``render_window`` and redraws them from a Scene snapshot."""

    def __init__(self, render_window, placeholder: str = "waiting for the camera ...") -> None:
        self.window = render_window
        render_window.SetNumberOfLayers(2)
        self.fill = vtkRenderer()
        self.fill.SetBackground(*BACKDROP)
        self.fill.SetLayer(0)
        self.fill.InteractiveOff()
        self.image_renderer = vtkRenderer()
        self.image_renderer.SetLayer(0)
        self.image_renderer.SetBackground(0.02, 0.02, 0.025)
        self.image_renderer.InteractiveOff()
        self.scene_renderer = vtkRenderer()
        self.scene_renderer.SetLayer(1)
        self.scene_renderer.InteractiveOff()
        for r in (self.fill, self.image_renderer, self.scene_renderer):
            render_window.AddRenderer(r)
        self._image = vtkImageData()
        # The image is the image renderer's textured background: it fills the letterboxed viewport
        # exactly (pixel edges on the viewport's edges) and is cheaper on software GL than an image actor.
        self._texture = vtkTexture()
        self._texture.InterpolateOn()
        self._texture.SetInputData(self._image)
        self.image_renderer.SetBackgroundTexture(self._texture)
        self.image_renderer.TexturedBackgroundOff()
        self._placeholder = vtkTextActor()
        self._placeholder.SetInput(placeholder)
        self._placeholder.GetTextProperty().SetFontSize(20)
        self._placeholder.GetTextProperty().SetColor(0.55, 0.6, 0.65)
        self._placeholder.GetTextProperty().SetJustificationToCentered()
        self._placeholder.GetTextProperty().SetVerticalJustificationToCentered()
        self._placeholder.GetPositionCoordinate().SetCoordinateSystemToNormalizedViewport()
        self._placeholder.SetPosition(0.5, 0.5)
        self.image_renderer.AddViewProp(self._placeholder)
        self.layer = SceneLayer(self.scene_renderer, texts=True)
        self.intrinsics = DEFAULT_INTRINSICS
        self._last_background: Any = None
        self.camera_pose_known = False

    def update(self, scene: Scene, frames: Any, window_size: tuple[int, int] | None = None) -> None:
        """Set images, camera and actors from ``scene`` (call on the thread that renders)."""
        size = tuple(window_size or self.window.GetSize())
        bg = scene.background
        if bg is not None:
            h, w = bg.image.shape[:2]
            self.intrinsics = Intrinsics.from_K(bg.K, (w, h))
            if bg is not self._last_background:
                bgr_to_vtk_image(compose_background(bg, scene), self._image)
                self._last_background = bg
            self.image_renderer.TexturedBackgroundOn()
            self._placeholder.VisibilityOff()
        else:  # a new run that has not shown an image yet
            self.image_renderer.TexturedBackgroundOff()
            self._placeholder.VisibilityOn()
            self._last_background = None
        intr = self.intrinsics
        x0, y0, vw, vh = viewport_pixels(size, (intr.width, intr.height))
        vp = (x0 / size[0], y0 / size[1], (x0 + vw) / size[0], (y0 + vh) / size[1])
        self.image_renderer.SetViewport(*vp)
        self.scene_renderer.SetViewport(*vp)
        camera_frame = scene.camera_frame or (bg.frame if bg is not None else None)
        stamp = getattr(bg, "stamp", None)
        # Actors are placed in the camera frame, so the VTK camera sits at the origin.
        poses = PoseCache(frames, camera_frame or "__no_camera__", stamp)
        set_camera(self.scene_renderer.GetActiveCamera(), intr, np.eye(4))
        self.camera_pose_known = camera_frame is not None
        self.layer.update(scene, poses, viewport_height=vh)

    @property
    def picture(self) -> vtkImageData | None:
        """The camera image being shown (overlays drawn, undistorted), or None before the first one."""
        return self._image if self._last_background is not None else None

    def viewport(self) -> tuple[int, int, int, int]:
        """The image's pixel rectangle (x0, y0 from the bottom, w, h) in the window at its current size."""
        return viewport_pixels(tuple(self.window.GetSize()), (self.intrinsics.width, self.intrinsics.height))
