"""The AR view inside the Qt window projects like cv2.projectPoints (off-centre principal point, fx != fy),
drops stale frames instead of queueing them, and renders the VTK overlay only when the scene changed."""

from __future__ import annotations

import threading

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
    from surgapp.gui.ar_view import ARView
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
    assert (view.width(), view.height()) == widget_size
    frame = CameraFrame(np.zeros((H, W, 3), np.uint8), 0.0, K, np.zeros(5), "cam")
    T_cw = np.linalg.inv(T_wc)
    rvec, _ = cv2.Rodrigues(T_cw[:3, :3])
    errors = []
    for _ in range(6):
        u, v, z = rng.uniform(50, W - 50), rng.uniform(50, H - 50), rng.uniform(0.3, 0.7)
        P_cam = np.array([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
        P = T_wc[:3, :3] @ P_cam + T_wc[:3, 3]
        expected = cv2.projectPoints(P.reshape(1, 1, 3), rvec, T_cw[:3, 3], K, np.zeros(5))[0].ravel()
        view.offer(Scene({"p": Points("p", "world", (tuple(P),), color=(1, 1, 1), radius=0.002)}, "cam", frame),
                   reg)
        rgb = view.rgb()
        ys, xs = np.nonzero(rgb[:, :, 0] > 128)
        assert len(xs), "the point was not drawn"
        vp = view.viewport
        # widget pixel centres -> image pixel coordinates (OpenCV: pixel centres at integers)
        got = np.array([(xs.mean() + 0.5 - vp.x0) / (vp.width / W) - 0.5,
                        (ys.mean() + 0.5 - vp.y0) / (vp.height / H) - 0.5])
        errors.append(np.linalg.norm(got - expected))
    assert max(errors) < 1.0, errors


def test_latest_slot_keeps_only_the_newest_item() -> None:
    import threading
    from surgapp.gui.latest import LatestSlot
    slot = LatestSlot()
    for i in range(5):
        slot.put(i)
    assert slot.take(0.1) == 4 and slot.dropped == 4
    assert slot.take(0.01) is None  # nothing new
    got = []
    t = threading.Thread(target=lambda: got.append(slot.take(2.0)))
    t.start()
    slot.put("late")
    t.join(2.0)
    assert got == ["late"]


def _frame(i: int):
    img = np.full((H, W, 3), 40 + i, np.uint8)
    K = np.array([[600.0, 0, 320.0], [0, 600.0, 240.0], [0, 0, 1]])
    return CameraFrame(img, 0.01 * i, K, np.zeros(5), "cam", index=i)


def test_a_burst_of_frames_is_dropped_down_to_the_newest(qtbot, monkeypatch) -> None:
    """While the preparer is busy, 40 frames offered at once are not queued: the view shows the last one
    soon after, having prepared only a few."""
    import surgapp.gui.ar_view as ar_view
    from surgapp.gui.ar_view import ARView
    busy, release = threading.Event(), threading.Event()
    real_picture = ar_view.display_picture

    def slow_picture(*args, **kw):  # the preparer stays busy with the first frame until the burst is offered
        busy.set()
        release.wait(10.0)
        return real_picture(*args, **kw)

    monkeypatch.setattr(ar_view, "display_picture", slow_picture)
    view = ARView()
    qtbot.addWidget(view)
    view.resize(640, 480)
    view.show()
    qtbot.waitExposed(view)
    reg = FrameRegistry(clock=lambda: 1.0)
    view.offer(Scene({}, "cam", _frame(0)), reg)
    assert busy.wait(10.0)
    for i in range(1, 40):
        view.offer(Scene({}, "cam", _frame(i)), reg)
    release.set()
    qtbot.waitUntil(lambda: bool(view.painted) and view.painted[-1].index == 39, timeout=10_000)
    assert view.slot.dropped >= 30
    assert len(view.prepare_s) <= 10  # each prepared frame was the newest at the time
    assert view.painted[-1].latency_s == pytest.approx(1.0 - 0.39)  # registry clock minus the image's stamp
    assert view.rgb()[240, 320].tolist() == [79, 79, 79]  # frame 39's grey (40 + 39)


def test_the_overlay_is_rendered_again_only_when_the_scene_changed(qtbot) -> None:
    from surgapp.gui.ar_view import ARView
    view = ARView()
    qtbot.addWidget(view)
    view.resize(640, 480)
    view.show()
    qtbot.waitExposed(view)
    reg = FrameRegistry(clock=lambda: 0.0)
    reg.set("cam", "tool", np.eye(4), static=True)
    items = {"p": Points("p", "tool", ((0.0, 0.0, 0.4),), color=(1, 1, 1), radius=0.01)}
    for i in range(6):  # new camera images, the same scene and poses
        view.offer(Scene(dict(items), "cam", _frame(i)), reg)
        assert view.wait_idle()
    assert view._overlay.renders == 1
    items["p"] = Points("p", "tool", ((0.02, 0.0, 0.4),), color=(1, 1, 1), radius=0.01)
    view.offer(Scene(dict(items), "cam", _frame(7)), reg)
    assert view.wait_idle()
    assert view._overlay.renders == 2
    rgb = view.rgb()
    ys, xs = np.nonzero(rgb[:, :, 0] > 200)
    assert abs(xs.mean() + 0.5 - (view.viewport.x0 + (320.0 + 600.0 * 0.02 / 0.4 + 0.5) * view.viewport.width / W)) < 1.5


def test_a_live_picture_is_painted_with_the_overlays_of_the_frame_they_were_computed_on(qtbot) -> None:
    """A live camera's newer picture behind overlays of an older frame: the 3D items are placed by their
    poses at THAT frame's stamp (not the newest ones), and the paint says which frame they belong to."""
    from surgapp.gui.ar_view import ARView
    view = ARView()
    qtbot.addWidget(view)
    view.resize(640, 480)
    view.show()
    qtbot.waitExposed(view)
    reg = FrameRegistry(clock=lambda: 1.0)
    for i, x in ((3, 0.0), (9, 0.05)):  # the tool moved between frame 3 (computed) and frame 9 (shown)
        T = np.eye(4)
        T[:3, 3] = [x, 0.0, 0.4]
        reg.set("cam", "tool", T, stamp=0.01 * i)
    items = {"p": Points("p", "tool", ((0.0, 0.0, 0.0),), color=(1, 1, 1), radius=0.01)}
    view.offer(Scene(dict(items), "cam", _frame(9), overlay_frame=_frame(3)), reg)
    # the picture is painted at once, its overlay when rendered (on another thread): then with frame 3's
    qtbot.waitUntil(lambda: bool(view.overlays_painted) and view.overlays_painted[-1].overlay_index == 3,
                    timeout=10_000)
    p = view.overlays_painted[-1]
    assert (p.index, p.overlay_index) == (9, 3) and view.painted[-1].index == 9
    assert p.latency_s == pytest.approx(1.0 - 0.09) and p.overlay_age_s == pytest.approx(1.0 - 0.03)
    rgb = view.rgb()
    ys, xs = np.nonzero(rgb[:, :, 0] > 200)
    centre = view.viewport.x0 + (320.0 + 0.5) * view.viewport.width / W  # x = 0 at frame 3's stamp
    assert abs(xs.mean() + 0.5 - centre) < 1.5


def test_2d_marks_land_where_the_distorted_image_puts_them(qtbot) -> None:
    """Overlay2D marks are pixels of the raw (distorted) image; the view draws them on a layer of their own at
    its size, each point undistorted and scaled: they must land where the same marks drawn into the raw image
    and resampled with it (``display_picture``, the oracle) land."""
    from surgapp.gui.ar_view import ARView
    from surgapp.plugin.visuals import Overlay2D
    from surgapp.render.overlay import Viewport, display_picture
    K = np.array([[900.0, 0, 655.0], [0, 905.0, 350.0], [0, 0, 1]])
    dist = np.array([-0.28, 0.09, 0.001, -0.0005, 0.0])  # a wide lens: corners move by tens of pixels
    image = np.full((720, 1280, 3), 60, np.uint8)
    frame = CameraFrame(image, 0.0, K, dist, "cam")
    view = ARView()
    qtbot.addWidget(view)
    view.resize(900, 560)
    view.show()
    qtbot.waitExposed(view)
    for u, v in [(250.0, 150.0), (1010.0, 590.0), (640.0, 360.0), (400.0, 560.0)]:
        mark = Overlay2D("m", "cam", points=((u, v),), color=(0, 255, 0))
        scene = Scene({"m": mark}, "cam", frame)
        view.offer(scene, FrameRegistry(clock=lambda: 0.0))
        rgb = view.rgb()
        vp = view.viewport
        got = rgb[vp.y0:vp.y0 + vp.height, vp.x0:vp.x0 + vp.width, 1].astype(int) - \
            rgb[vp.y0:vp.y0 + vp.height, vp.x0:vp.x0 + vp.width, 0]
        oracle = display_picture(frame, scene, Viewport(0, 0, vp.width, vp.height))
        want = oracle[:, :, 1].astype(int) - oracle[:, :, 2]
        centre = [np.argwhere(m > 60).mean(axis=0) for m in (got, want)]
        assert np.all(np.isfinite(centre)), (u, v)
        assert np.linalg.norm(centre[0] - centre[1]) < 1.0, (u, v, centre)
