"""The 3D world view of the main window (the AR camera view is ``surgapp.gui.ar_view``).

A QVTKRenderWindowInteractor drawn on the GUI thread only, by ``refresh`` calls from the window's
timer when the registry or the scene changed; the drawing itself is ``surgapp.render``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import vtkmodules.qt

vtkmodules.qt.PyQtImpl = "PySide6"
# The OpenGL backend must be registered before the widget creates its render window (else a crash).
import vtkmodules.vtkInteractionStyle  # noqa: E402,F401
import vtkmodules.vtkRenderingFreeType  # noqa: E402,F401
import vtkmodules.vtkRenderingOpenGL2  # noqa: E402,F401
from PySide6.QtGui import QImage, QPainter, QPixmap  # noqa: E402
from PySide6.QtWidgets import QWidget  # noqa: E402
from vtkmodules.qt.QVTKRenderWindowInteractor import QVTKRenderWindowInteractor  # noqa: E402
from vtkmodules.vtkInteractionStyle import vtkInteractorStyleTrackballCamera  # noqa: E402
from vtkmodules.vtkRenderingAnnotation import vtkAxesActor  # noqa: E402
from vtkmodules.vtkInteractionWidgets import vtkOrientationMarkerWidget  # noqa: E402
from vtkmodules.vtkCommonDataModel import vtkImageData  # noqa: E402
from vtkmodules.vtkRenderingCore import (vtkActor, vtkBillboardTextActor3D, vtkPolyDataMapper, vtkRenderer,  # noqa: E402
                                         vtkTexture)

from surgapp.render.ar_view import BACKDROP, bgr_to_vtk_image  # noqa: E402
from surgapp.render.offscreen import read_pixels  # noqa: E402
from surgapp.render.scene import (FramesLayer, PoseCache, SceneLayer, choose_root,  # noqa: E402
                                  frustum_polydata, image_plane_polydata, polyline_polydata, vtk_matrix)
from surgapp.plugin.visuals import Mesh, Scene  # noqa: E402


class VTKView(QVTKRenderWindowInteractor):
    """A VTK widget that renders only when asked and can give its pixels for screenshots."""

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.setMinimumSize(160, 120)
        # no MSAA: 4x multisampling costs ~5x per frame on software GL (Mesa llvmpipe, CI machines)
        self.GetRenderWindow().SetMultiSamples(0)
        self._initialized = False

    def ensure_initialized(self) -> None:
        if not self._initialized and self.isVisible():
            self.Initialize()
            self._initialized = True

    def render_now(self) -> None:
        self.ensure_initialized()
        if self._initialized:
            self.GetRenderWindow().Render()

    def rgb(self) -> np.ndarray:
        """The view's current pixels (RGB, row 0 at the top); renders first."""
        self.render_now()
        return read_pixels(self.GetRenderWindow())


class WorldView(VTKView):
    """The registry's frames as axes (tree edges dashed), the scene's meshes, the run's robots, targets
    and cameras (``show_world``), the AR camera's frustum with its current picture and its path so far.

    Only important frames are named (the root, the AR camera, frames a plugin draws axes at); the name
    of any other frame appears when the pointer is over its origin.
    """

    TRAIL_POINTS = 3000
    HOVER_PX = 14

    def __init__(self, parent: QWidget | None = None, axis_length: float = 0.05) -> None:
        super().__init__(parent)
        self.renderer = vtkRenderer()
        self.renderer.SetBackground(*BACKDROP)
        self.renderer.SetBackground2(0.16, 0.18, 0.21)
        self.renderer.GradientBackgroundOn()
        self.GetRenderWindow().AddRenderer(self.renderer)
        self.GetRenderWindow().GetInteractor().SetInteractorStyle(vtkInteractorStyleTrackballCamera())
        self.frames_layer = FramesLayer(self.renderer, axis_length=axis_length)
        self.scene_layer = SceneLayer(self.renderer)
        self.world_layer = SceneLayer(self.renderer)  # robots, targets, cameras of the run (show_world)
        self._world_scene = Scene()
        self._trail: list[np.ndarray] = []
        self._trail_actor = vtkActor()
        self._trail_actor.SetMapper(vtkPolyDataMapper())
        self._trail_actor.GetProperty().SetColor(1.0, 0.55, 0.2)
        self._trail_actor.GetProperty().SetLineWidth(2.0)
        self._trail_actor.GetProperty().LightingOff()
        self.renderer.AddActor(self._trail_actor)
        self._hover = vtkBillboardTextActor3D()
        self._hover.GetTextProperty().SetFontSize(13)
        self._hover.GetTextProperty().SetColor(1.0, 0.9, 0.5)
        self._hover.SetDisplayOffset(8, 6)
        self._hover.VisibilityOff()
        self.renderer.AddActor(self._hover)
        self.hovered: str | None = None
        self.setMouseTracking(True)
        self._frustum = vtkActor()
        self._frustum.SetMapper(vtkPolyDataMapper())
        self._frustum.GetProperty().SetColor(1.0, 0.78, 0.25)
        self._frustum.GetProperty().SetLineWidth(2.0)
        self._frustum.GetProperty().LightingOff()
        self._frustum.VisibilityOff()
        self.renderer.AddActor(self._frustum)
        self._frustum_key: tuple | None = None
        # the camera's current image on the frustum's far plane, as in a 3D scene of a calibrated camera
        self._picture = vtkActor()
        self._picture.SetMapper(vtkPolyDataMapper())
        self._picture.GetProperty().LightingOff()
        self._picture.VisibilityOff()
        self._picture_texture = vtkTexture()
        self._picture_texture.InterpolateOn()
        self._picture.SetTexture(self._picture_texture)
        self._picture_source: np.ndarray | None = None
        self.renderer.AddActor(self._picture)
        self.root: str | None = None
        self._framed = 0  # frames placed when the camera was last fitted (re-fitted as more appear)
        self._user_moved = False
        self._marker: vtkOrientationMarkerWidget | None = None

    def ensure_initialized(self) -> None:
        super().ensure_initialized()
        if self._initialized and self._marker is None:
            axes = vtkAxesActor()
            axes.SetShaftTypeToCylinder()
            self._marker = vtkOrientationMarkerWidget()
            self._marker.SetOrientationMarker(axes)
            self._marker.SetInteractor(self.GetRenderWindow().GetInteractor())
            self._marker.SetViewport(0.0, 0.0, 0.16, 0.22)
            self._marker.EnabledOn()
            self._marker.InteractiveOff()

    def refresh(self, scene: Scene, frames: Any, picture: np.ndarray | None = None) -> None:
        """Redraw; ``picture`` is the AR view's current camera image, small (BGR), for the frustum."""
        self.ensure_initialized()
        if not self._initialized:
            return
        if picture is not None and picture is not self._picture_source:
            self._picture_source = picture
            self._picture_texture.SetInputData(bgr_to_vtk_image(picture, vtkImageData()))
        root = choose_root(frames)
        if root != self.root:
            self.root, self._framed, self._user_moved = root, 0, False
        poses = PoseCache(frames, root or "__none__")
        self.frames_layer.important = important_frames(scene, root)
        self.frames_layer.update(poses, frames.edges() if root is not None else [])
        self.scene_layer.update(scene, poses)
        self.world_layer.update(self._world_scene, poses)
        self._place_frustum(scene, poses)
        self._extend_trail(poses.get(scene.camera_frame) if scene.camera_frame else None)
        if root is not None:
            n = len(self.frames_layer.placed)
            if n > self._framed and not self._user_moved:
                self.reset_camera()
                self._framed = n
        self.GetRenderWindow().Render()

    def show_world(self, items: list[Any]) -> None:
        """Draw these items (``surgapp.render.world_items``) with the scene; placed by the registry."""
        self._world_scene = Scene({it.key: it for it in items})
        self._trail = []

    def _extend_trail(self, T: np.ndarray | None) -> None:
        """The AR camera's path: a point each time it moved more than 2 mm."""
        if T is None:
            return
        p = T[:3, 3].copy()
        if self._trail and np.linalg.norm(p - self._trail[-1]) < 0.002:
            return
        self._trail = (self._trail + [p])[-self.TRAIL_POINTS:]
        if len(self._trail) >= 2:
            self._trail_actor.GetMapper().SetInputData(polyline_polydata(np.array(self._trail)))

    def mouseMoveEvent(self, ev: Any) -> None:
        super().mouseMoveEvent(ev)
        if ev.buttons():
            return
        pos = ev.position() if hasattr(ev, "position") else ev.pos()
        name = self.frame_at(float(pos.x()), float(self.height() - pos.y()))
        if name != self.hovered:
            self.hovered = name
            if name is None:
                self._hover.VisibilityOff()
            else:
                self._hover.SetInput(name)
                self._hover.SetPosition(*self.frames_layer.placed[name][:3, 3])
                self._hover.VisibilityOn()
            self.GetRenderWindow().Render()

    def frame_at(self, x: float, y: float) -> str | None:
        """The frame whose origin is drawn nearest the display point (x, y from the bottom), within HOVER_PX."""
        best, best_d = None, float(self.HOVER_PX)
        ratio = self.devicePixelRatioF() or 1.0
        for name, T in self.frames_layer.placed.items():
            self.renderer.SetWorldPoint(*T[:3, 3], 1.0)
            self.renderer.WorldToDisplay()
            dx, dy, _ = self.renderer.GetDisplayPoint()
            d = float(np.hypot(dx / ratio - x, dy / ratio - y))
            if d < best_d:
                best, best_d = name, d
        return best

    def _place_frustum(self, scene: Scene, poses: PoseCache) -> None:
        bg = scene.background
        T = poses.get(scene.camera_frame) if scene.camera_frame else None
        if bg is None or T is None:
            self._frustum.VisibilityOff()
            self._picture.VisibilityOff()
            return
        h, w = bg.image.shape[:2]
        K = np.asarray(bg.K, float)
        key = (K.tobytes(), w, h)
        if key != self._frustum_key:
            depth = 2.0 * self.frames_layer.axis_length
            intr = (K[0, 0], K[1, 1], K[0, 2], K[1, 2], w, h, depth)
            self._frustum.GetMapper().SetInputData(frustum_polydata(*intr))
            self._picture.GetMapper().SetInputData(image_plane_polydata(*intr))
            self._frustum_key = key
        self._frustum.SetUserMatrix(vtk_matrix(T))
        self._frustum.VisibilityOn()
        self._picture.SetUserMatrix(vtk_matrix(T))
        self._picture.SetVisibility(self._picture_texture.GetInput() is not None)

    def mousePressEvent(self, ev: Any) -> None:
        self._user_moved = True
        super().mousePressEvent(ev)

    def wheelEvent(self, ev: Any) -> None:
        self._user_moved = True
        super().wheelEvent(ev)

    def reset_camera(self) -> None:
        """Look at everything from an oblique viewpoint above (z up)."""
        cam = self.renderer.GetActiveCamera()
        self.renderer.ResetCamera()
        fp = np.array(cam.GetFocalPoint())
        dist = max(cam.GetDistance(), 0.3)
        cam.SetPosition(*(fp + dist * np.array([1.2, -1.4, 1.0]) / np.linalg.norm([1.2, -1.4, 1.0])))
        cam.SetViewUp(0, 0, 1)
        self.renderer.ResetCamera()
        self.renderer.ResetCameraClippingRange()


def important_frames(scene: Scene, root: str | None) -> set[str]:
    """The frames the world view names: its root, the AR camera, and frames a plugin draws axes at."""
    out = {f for f in (root, scene.camera_frame) if f}
    out.update(it.frame for it in scene.items.values() if isinstance(it, Mesh) and it.primitive == "axes")
    return out


def composite_grab(window: QWidget, views: list[VTKView]) -> QPixmap:
    """The whole window as a pixmap, with the VTK views' GL pixels painted in (``grab`` leaves them black)."""
    pix = window.grab()
    ratio = pix.devicePixelRatio() or 1.0
    painter = QPainter(pix)
    try:
        for view in views:
            if not view.isVisible():
                continue
            rgb = np.ascontiguousarray(view.rgb())
            h, w = rgb.shape[:2]
            img = QImage(rgb.data, w, h, 3 * w, QImage.Format.Format_RGB888).copy()
            top_left = view.mapTo(window, view.rect().topLeft())
            painter.drawImage(int(top_left.x()), int(top_left.y()),
                              img.scaled(int(view.width()), int(view.height())) if ratio == 1.0 else img)
    finally:
        painter.end()
    return pix
