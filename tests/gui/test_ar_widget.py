"""The AR view inside the Qt window projects like cv2.projectPoints (off-centre principal point, fx != fy)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp.devices.base import CameraFrame
from surgapp.frames import FrameRegistry
from surgapp.plugin.visuals import Points, Scene

pytestmark = pytest.mark.gui

W, H = 640, 480


@pytest.mark.parametrize("widget_size", [(640, 480), (900, 560)])  # exact, and letterboxed + scaled
def test_points_in_the_widget_land_on_projectpoints(qtbot, widget_size) -> None:
    from surgapp.gui.vtk_views import ARView
    rng = np.random.default_rng(11)
    K = np.array([[575.0, 0, 371.0], [0, 640.0, 203.0], [0, 0, 1]])
    T_wc = np.eye(4)
    T_wc[:3, :3] = Rotation.from_rotvec([0.2, -0.3, 0.1]).as_matrix()
    T_wc[:3, 3] = [0.02, -0.01, 0.03]
    reg = FrameRegistry(clock=lambda: 0.0)
    reg.set("world", "cam", T_wc, static=True)
    view = ARView()
    qtbot.addWidget(view)
    view.resize(*widget_size)
    view.show()
    qtbot.waitExposed(view)
    assert tuple(view.GetRenderWindow().GetSize()) == widget_size
    frame = CameraFrame(np.zeros((H, W, 3), np.uint8), 0.0, K, np.zeros(5), "cam")
    T_cw = np.linalg.inv(T_wc)
    rvec, _ = cv2.Rodrigues(T_cw[:3, :3])
    errors = []
    for _ in range(6):
        u, v, z = rng.uniform(50, W - 50), rng.uniform(50, H - 50), rng.uniform(0.3, 0.7)
        P_cam = np.array([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
        P = T_wc[:3, :3] @ P_cam + T_wc[:3, 3]
        expected = cv2.projectPoints(P.reshape(1, 1, 3), rvec, T_cw[:3, 3], K, np.zeros(5))[0].ravel()
        view.refresh(Scene({"p": Points("p", "world", (tuple(P),), color=(1, 1, 1), radius=0.002)}, "cam", frame),
                     reg)
        rgb = view.rgb()
        ys, xs = np.nonzero(rgb[:, :, 0] > 128)
        assert len(xs), "the point was not drawn"
        x0, y0_bottom, vw, vh = view.ar.viewport()
        top = rgb.shape[0] - (y0_bottom + vh)
        # window pixel centres -> image pixel coordinates (OpenCV: pixel centres at integers)
        k = vw / W
        got = np.array([(xs.mean() + 0.5 - x0) / k - 0.5, (ys.mean() + 0.5 - top) / (vh / H) - 0.5])
        errors.append(np.linalg.norm(got - expected))
    assert max(errors) < 1.0, errors
