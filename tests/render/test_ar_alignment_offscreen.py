"""The offscreen AR view projects 3D points where OpenCV does (off-centre principal point, fx != fy)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from surgapp.devices.base import CameraFrame
from surgapp.frames import FrameRegistry
from surgapp.geometry import make_T
from surgapp.render.offscreen import OffscreenAR, render_ar
from surgapp.plugin.visuals import Mesh, Overlay2D, Points, Scene, Text
from scipy.spatial.transform import Rotation

W, H = 640, 480


def camera(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A K with fx != fy and a principal point well off the centre, and a random camera pose."""
    rng = np.random.default_rng(seed)
    fx = rng.uniform(500, 700)
    K = np.array([[fx, 0, W / 2 + rng.uniform(-60, 60)],
                  [0, fx * rng.uniform(1.08, 1.2), H / 2 + rng.uniform(-50, 50)],
                  [0, 0, 1]])
    T_world_camera = make_T(Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix(), rng.normal(0, 0.05, 3))
    return K, T_world_camera


def black_frame(K: np.ndarray) -> CameraFrame:
    return CameraFrame(np.zeros((H, W, 3), np.uint8), 0.0, K, np.zeros(5), "cam")


def registry(T_world_camera: np.ndarray) -> FrameRegistry:
    reg = FrameRegistry(clock=lambda: 0.0)
    reg.set("world", "cam", T_world_camera, static=True, source="test")
    return reg


def project(P_world: np.ndarray, K: np.ndarray, T_world_camera: np.ndarray) -> np.ndarray:
    T_cw = np.linalg.inv(T_world_camera)
    rvec, _ = cv2.Rodrigues(T_cw[:3, :3])
    uv, _ = cv2.projectPoints(P_world.reshape(-1, 1, 3), rvec, T_cw[:3, 3], K, np.zeros(5))
    return uv.reshape(-1, 2)


def blob_centroid(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    assert len(xs) > 0, "nothing rendered"
    return np.array([xs.mean(), ys.mean()])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_spheres_land_on_projectpoints(seed: int) -> None:
    K, T_wc = camera(seed)
    rng = np.random.default_rng(100 + seed)
    view = OffscreenAR((W, H))
    # points in front of the camera, spread over the whole image including the corners
    n = 8
    uv = np.column_stack([rng.uniform(40, W - 40, n), rng.uniform(40, H - 40, n)])
    z = rng.uniform(0.3, 0.8, n)
    P_cam = np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z])
    P_world = (T_wc[:3, :3] @ P_cam.T).T + T_wc[:3, 3]
    expected = project(P_world, K, T_wc)
    reg = registry(T_wc)
    errors = []
    for p, e in zip(P_world, expected):
        scene = Scene({"p": Points("p", "world", (tuple(p),), color=(1, 1, 1), radius=0.0015)}, "cam", black_frame(K))
        rgb = view.render(scene, reg)
        errors.append(np.linalg.norm(blob_centroid(rgb[:, :, 0] > 128) - e))
    view.close()
    assert max(errors) < 1.0, errors


def test_triangle_area_centroid_subpixel() -> None:
    """A large rendered triangle's pixel centroid equals the mean of its projected vertices (tight check)."""
    K, T_wc = camera(7)
    view = OffscreenAR((W, H))
    rng = np.random.default_rng(7)
    reg = registry(T_wc)
    errs = []
    while len(errs) < 6:
        c = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), rng.uniform(0.4, 0.7)])
        tri_cam = c + rng.normal(0, 0.05, (3, 3)) * [1, 1, 0.3]
        tri_world = (T_wc[:3, :3] @ tri_cam.T).T + T_wc[:3, 3]
        uv = project(tri_world, K, T_wc)
        if not (np.all(uv > 2) and np.all(uv < [W - 3, H - 3])) or _min_altitude(uv) < 15:
            continue  # unclipped and not a sliver: then the pixel centroid is the vertex mean to < 0.1 px
        expected = uv.mean(axis=0)
        path = _write_triangle(tri_world)
        scene = Scene({"t": Mesh("t", "world", path=str(path), color=(1, 1, 1))}, "cam", black_frame(K))
        rgb = view.render(scene, reg)
        errs.append(np.linalg.norm(blob_centroid(rgb.max(axis=2) > 0) - expected))
    view.close()
    assert max(errs) < 0.25, errs


def _min_altitude(uv: np.ndarray) -> float:
    a, b, c = uv
    area2 = abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
    longest = max(np.linalg.norm(b - a), np.linalg.norm(c - b), np.linalg.norm(a - c))
    return area2 / longest


def _write_triangle(tri: np.ndarray):
    import tempfile
    from pathlib import Path
    d = Path(tempfile.mkdtemp())
    p = d / "tri.obj"
    p.write_text("".join(f"v {x:.9f} {y:.9f} {z:.9f}\n" for x, y, z in tri) + "f 1 2 3\n")
    return p


def test_background_and_overlay_are_drawn_in_image_pixels() -> None:
    K, _ = camera(3)
    img = np.zeros((H, W, 3), np.uint8)
    img[100:140, 200:260] = (0, 0, 255)  # a red patch (BGR)
    frame = CameraFrame(img, 0.0, K, np.zeros(5), "cam")
    scene = Scene({"o": Overlay2D("o", "cam", points=((400.0, 300.0),), color=(0, 255, 0))}, "cam", frame)
    rgb = render_ar(scene, None)
    assert rgb.shape == (H, W, 3)
    red = (rgb[:, :, 0] > 200) & (rgb[:, :, 1] < 50)
    ys, xs = np.nonzero(red)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (200, 259, 100, 139)
    green = np.nonzero(rgb[:, :, 1] > 150)
    assert abs(np.mean(green[1]) - 400) < 1.0 and abs(np.mean(green[0]) - 300) < 1.0


def test_item_in_unconnected_frame_is_hidden_not_fatal() -> None:
    K, T_wc = camera(4)
    reg = registry(T_wc)
    scene = Scene({"m": Mesh("m", "elsewhere", primitive="sphere", size=(0.05,))}, "cam", black_frame(K))
    rgb = render_ar(scene, reg)
    assert rgb.max() == 0


def test_distorted_image_is_undistorted_so_the_overlay_meets_the_image_point() -> None:
    """A dot drawn where OpenCV projects a 3D point WITH distortion ends up under the rendered point."""
    K, _ = camera(5)
    dist = np.array([-0.28, 0.09, 0.001, -0.0015, 0.0])
    P_cam = np.array([[-0.13, 0.085, 0.45]])  # far off-axis: several px of distortion here
    uv_d = cv2.projectPoints(P_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)[0].ravel()
    uv_p = cv2.projectPoints(P_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, np.zeros(5))[0].ravel()
    assert np.linalg.norm(uv_d - uv_p) > 5
    img = np.zeros((H, W, 3), np.uint8)
    cv2.circle(img, tuple(int(round(v * 16)) for v in uv_d), 5 * 16, (0, 255, 0), -1, cv2.LINE_AA, 4)
    frame = CameraFrame(img, 0.0, K, dist, "cam")
    rgb = render_ar(Scene({}, "cam", frame), None)
    dot = blob_centroid(rgb[:, :, 1] > 100)
    assert np.linalg.norm(dot - uv_p) < 1.0, (dot, uv_p, uv_d)
    scene = Scene({"p": Points("p", "cam", (tuple(P_cam[0]),), color=(1, 0, 0), radius=0.002)}, "cam", frame)
    rgb = render_ar(scene, None)
    sphere = blob_centroid((rgb[:, :, 0] > 150) & (rgb[:, :, 1] < 100))
    assert np.linalg.norm(sphere - dot) < 1.0


def test_textured_plane_mesh_and_text_are_drawn(tmp_path) -> None:
    K, _ = camera(6)
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[:, :4] = (0, 0, 255)  # left half red, right half blue (BGR)
    tex[:, 4:] = (255, 0, 0)
    cv2.imwrite(str(tmp_path / "tex.png"), tex)
    T = ((1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0.5), (0, 0, 0, 1))
    scene = Scene({"plane": Mesh("plane", "cam", primitive="plane", size=(0.2, 0.2), T_frame_mesh=T,
                                 color=(1, 1, 1), texture=str(tmp_path / "tex.png")),
                   "hud": Text("hud", "HUD", position=(10, 10), color=(0.0, 1.0, 0.0), size=24)}, "cam",
                  black_frame(K))
    rgb = render_ar(scene, None)
    u0, v0 = K[0, 2], K[1, 2]  # the plane's centre projects on the principal point
    left, right = rgb[int(v0), int(u0) - 40], rgb[int(v0), int(u0) + 40]
    assert left[0] > 100 and left[2] < 60, left  # red on the left of the texture (x grows to the right)
    assert right[2] > 100 and right[0] < 60, right
    hud = rgb[10:40, 10:70]
    ink = hud[hud[:, :, 1] > 150].astype(float)
    assert len(ink) > 30 and ink[:, 1].mean() > ink[:, 0].mean() + 80  # green text at the top left
