"""A vtkCamera that reproduces an OpenCV pinhole camera (K, image size, pose) exactly.

Following scikit-surgeryvtk, the intrinsics go through the camera's view angle, window centre and
aspect instead of an explicit projection matrix (which breaks vtkWindowToImageFilter, VTK issue
17520).  VTK 9's explicit aspect ratio carries fx != fy, so the renderer's viewport only has to cover
the image rectangle; its pixel aspect does not matter.

Derivation (OpenCV pixel centres at integer coordinates, the image's left edge at u = -0.5):
vertical view angle ``2 atan(h / 2 fy)``, aspect ``(w / h) (fy / fx)``, window centre
``(1 - 2 (cx + 0.5) / w, 2 (cy + 0.5) / h - 1)``.  The camera looks down its +z axis with +y down
(OpenCV), so the VTK view-up is the camera's -y axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels for an image of ``width`` x ``height``."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def from_K(cls, K: np.ndarray, size: tuple[int, int]) -> "Intrinsics":
        """From a 3x3 camera matrix and the image size (width, height); ValueError on a bad K."""
        K = np.asarray(K, dtype=float)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"camera matrix K must be a finite 3x3 with fx, fy > 0, got {K.tolist()}")
        w, h = int(size[0]), int(size[1])
        if w <= 0 or h <= 0:
            raise ValueError(f"image size must be positive (width, height), got {size}")
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), w, h)

    def scaled(self, sx: float, sy: float) -> "Intrinsics":
        """The intrinsics of the same camera with the image resampled by (sx, sy)."""
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
                          max(1, round(self.width * sx)), max(1, round(self.height * sy)))


def set_camera(camera, intr: Intrinsics, T_world_camera: np.ndarray | None = None,
               near: float = 0.005, far: float = 10.0) -> None:
    """Make ``camera`` (a vtkCamera) project like OpenCV's ``projectPoints`` with ``intr`` at ``T_world_camera``.

    ``T_world_camera`` maps camera coordinates (OpenCV: x right, y down, z forward, metres) into the
    renderer's world; identity when None (actors placed in the camera frame).
    """
    T = np.eye(4) if T_world_camera is None else np.asarray(T_world_camera, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError("T_world_camera must be a finite 4x4 matrix")
    R, t = T[:3, :3], T[:3, 3]
    camera.SetPosition(*t)
    camera.SetFocalPoint(*(t + R[:, 2]))
    camera.SetViewUp(*(-R[:, 1]))
    camera.SetViewAngle(math.degrees(2.0 * math.atan2(intr.height / 2.0, intr.fy)))
    camera.SetUseExplicitAspectRatio(True)
    camera.SetExplicitAspectRatio((intr.width / intr.height) * (intr.fy / intr.fx))
    camera.SetWindowCenter(1.0 - 2.0 * (intr.cx + 0.5) / intr.width, 2.0 * (intr.cy + 0.5) / intr.height - 1.0)
    camera.SetClippingRange(near, far)


def letterbox(window_size: tuple[int, int], image_size: tuple[int, int]) -> tuple[float, float, float, float]:
    """The normalised viewport (xmin, ymin, xmax, ymax) that shows the whole image undistorted, centred."""
    ww, wh = max(1, window_size[0]), max(1, window_size[1])
    iw, ih = image_size
    k = min(ww / iw, wh / ih)
    vw, vh = iw * k / ww, ih * k / wh
    x0, y0 = (1.0 - vw) / 2.0, (1.0 - vh) / 2.0
    return (x0, y0, x0 + vw, y0 + vh)
