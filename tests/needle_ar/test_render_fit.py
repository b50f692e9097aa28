"""The sim endoscope's ``render_fit`` (the needle-sim session's camera): its ideal view drawn scaled into the
EGL window in one pass keeps the lens exact (OpenCV's projection as the oracle)."""

import cv2
import numpy as np
import pytest

from surgapp.sim.world import SimWorld

def test_endoscope_render_fit_keeps_the_lens_exact():
    """``render_fit``: the endoscope's ideal view (1065 x 799 for its barrel lens) is drawn scaled into the EGL
    window in one pass; chessboard corners still land where cv2.projectPoints puts them (< 0.2 px RMS)."""
    from surgapp.devices.factory import DeviceEnv, open_device
    from surgapp.frames import FrameRegistry
    from surgapp.session.clock import SimClock
    from surgapp.sim.world import _EGL_WINDOW
    clock = SimClock()
    frames = FrameRegistry(clock=clock)
    table = {"renderer": "auto", "bodies": [{"name": "cb", "kind": "target", "image": "chessboard:9x7",
                                            "square_size": 0.006,
                         "rpy": [5, -8, 3]}]}
    w = SimWorld.from_config(table, seed=0, frames=frames, clock=clock)
    if w.renderer != "egl":
        w.close()
        pytest.skip("render_fit concerns the EGL renderer")
    env = DeviceEnv(frames=frames, clock=clock, seed=0, world_factory=lambda: w)
    params = {"backend": "sim", "model": "endoscope", "render_fit": True, "depth_of_field": 0.0, "noise_sigma": 0.5,
              "xyz": [0.004, -0.003, 0.05], "look_at": [0, 0, 0]}
    with w, open_device("cam", "camera", params, env) as cam:
        assert cam._remap.render_size[0] <= _EGL_WINDOW[0] and cam._remap.render_size[1] <= _EGL_WINDOW[1]
        f = cam.grab()
        b = w.body("cb")
        obj = b.texture.to_target(b.texture.meta["corners_px"], b.size_m[0])
        T_w_cb = w.body_pose("cb")
        pts = (T_w_cb[:3, :3] @ obj.T).T + T_w_cb[:3, 3]
        T = np.linalg.inv(frames.lookup("world", "cam"))
        expected = cv2.projectPoints(pts, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], cam.K_true,
                                     cam.dist_true)[0].reshape(-1, 2)
        g = cv2.cvtColor(f.image, cv2.COLOR_BGR2GRAY)
        ok, c = cv2.findChessboardCorners(g, (8, 6))
        assert ok
        c = cv2.cornerSubPix(g, c, (5, 5), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4))
        d = np.linalg.norm(expected[:, None] - c.reshape(-1, 2)[None], axis=2)
        off = c.reshape(-1, 2)[d.argmin(axis=1)] - expected
        assert np.sqrt((off ** 2).sum(axis=1).mean()) < 0.2
