"""SimWorld: config parsing and errors, ground truth, motions, ray tests, determinism, isolation, no stripes."""

import cv2
import numpy as np
import pytest

from surgapp.session.clock import SimClock
from surgapp.errors import ConfigError
from surgapp.frames import FrameRegistry
from surgapp.sim.world import SimWorld, look_at, pose_T

K = np.array([[600.0, 0, 318.3], [0, 580.0, 243.1], [0, 0, 1]])


def test_from_config_builds_bodies_and_publishes_ground_truth():
    clock = SimClock()
    frames = FrameRegistry(clock=clock)
    table = {"bodies": [
        {"name": "box", "kind": "primitive", "shape": "box", "size": [0.1, 0.05, 0.02], "xyz": [0.1, 0.2, 0.3],
         "rpy": [10, 20, 30], "colour": [0.8, 0.2, 0.2]},
        {"name": "tgt", "kind": "target", "image": "skimage:ihc", "size": 0.12},
        {"name": "tray", "kind": "urdf", "path": "tray/traybox.urdf", "xyz": [1, 0, 0]},
    ]}
    with SimWorld.from_config(table, seed=0, frames=frames, clock=clock) as w:
        assert set(w.bodies()) == {"box", "tgt", "tray"}
        T = frames.lookup("world", "box")
        np.testing.assert_allclose(T, pose_T([0.1, 0.2, 0.3], [10, 20, 30]), atol=1e-6)
        # rpy are extrinsic x, y, z in degrees at the file edge
        from scipy.spatial.transform import Rotation
        np.testing.assert_allclose(Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True), [10, 20, 30], atol=1e-5)
        assert w.body("tgt").size_m[0] == pytest.approx(0.12)


def test_scripted_motion_follows_the_clock():
    clock = SimClock()
    frames = FrameRegistry(clock=clock)
    table = {"bodies": [{"name": "b", "kind": "primitive", "shape": "sphere", "size": 0.02, "xyz": [0, 0, 0.5],
                         "motion": {"kind": "sine", "axis": [1, 0, 0], "amplitude": 0.03, "frequency": 0.5}}]}
    with SimWorld.from_config(table, seed=0, frames=frames, clock=clock) as w:
        w.step(0.5)  # quarter period: x = amplitude
        np.testing.assert_allclose(frames.lookup("world", "b")[:3, 3], [0.03, 0, 0.5], atol=1e-9)
        assert clock() == pytest.approx(0.5)
        w.step(1.0)  # three quarters: x = -amplitude
        np.testing.assert_allclose(w.body_pose("b")[:3, 3], [-0.03, 0, 0.5], atol=1e-9)


@pytest.mark.parametrize("table, key", [
    ({"bodys": []}, "bodies"),
    ({"bodies": [{"name": "a", "kind": "primitve"}]}, "primitive"),
    ({"bodies": [{"name": "a", "kind": "primitive", "shape": "sphere", "colur": [1, 0, 0]}]}, "colour"),
    ({"bodies": [{"name": "a", "kind": "primitive", "shape": "cube"}]}, "shape"),
    ({"bodies": [{"name": "a", "kind": "target", "image": "skimage:retna", "size": 0.1}]}, "retina"),
    ({"bodies": [{"name": "a", "kind": "target", "image": "aruco:DICT_4X4_5:1", "marker_size": 0.1}]}, "DICT_4X4_50"),
    ({"bodies": [{"name": "a", "kind": "primitive", "motion": {"kind": "sin"}}]}, "sine"),
    ({"lights": [{"directon": [0, 0, 1]}]}, "direction"),
    ({"renderer": "egll"}, "egl"),
])
def test_bad_config_names_the_nearest_key(table, key):
    with pytest.raises(ConfigError, match=key):
        SimWorld.from_config(table, seed=0)


def test_duplicate_body_name_is_an_error():
    with SimWorld.empty() as w:
        w.add_primitive("a", "sphere", 0.01)
        with pytest.raises(ConfigError, match="twice"):
            w.add_primitive("a", "box", 0.01)


def test_ray_test_hits_and_ignores():
    with SimWorld.empty() as w:
        w.add_primitive("wall", "box", [0.2, 0.2, 0.01], pose_T([0, 0, 0.5]))
        w.add_primitive("far", "box", [0.2, 0.2, 0.01], pose_T([0, 0, 1.0]))
        assert w.ray_test([0, 0, 0], [0, 0, 2]) == "wall"
        assert w.ray_test([0, 0, 0], [0, 0, 2], ignore={"wall"}) == "far"
        assert w.ray_test([0, 0, 0], [0, 0, 0.3]) is None
        assert w.ray_test([0.5, 0, 0], [0.5, 0, 2]) is None


def _scene(w: SimWorld) -> None:
    w.add_textured_plane("skimage:ihc", 0.2, pose_T([0, 0, 0], [0, 0, 0]), "tgt")
    w.add_primitive("ball", "sphere", 0.03, pose_T([0.03, 0.02, 0.03]), colour=[0.9, 0.3, 0.1])


def test_worlds_are_isolated_and_deterministic():
    T = look_at([0.05, -0.2, 0.4], [0, 0, 0])
    first = SimWorld.empty(seed=1)  # holds the process's one EGL client when EGL loads
    a, b, empty = (SimWorld.empty(seed=1, renderer="tiny") for _ in range(3))
    try:
        for w in (first, a):
            _scene(w)
        img_first, img_a = first.render(T, K, (320, 240)), a.render(T, K, (320, 240))
        _scene(b)
        assert np.array_equal(img_a, b.render(T, K, (320, 240)))
        blank = empty.render(T, K, (320, 240))
        assert np.all(blank == blank[0, 0])  # nothing of the other worlds leaks into the empty one
        b.close()  # closing one world must not disturb another's renderer
        assert np.array_equal(img_a, a.render(T, K, (320, 240)))
        assert np.array_equal(img_first, first.render(T, K, (320, 240)))
        if first.renderer == "egl":
            with SimWorld.empty() as second:  # EGL is held: "auto" falls back to TinyRenderer
                assert second.renderer == "tiny"
            with pytest.raises(ConfigError, match="another open SimWorld"):
                SimWorld.empty(renderer="egl")
        renderer = first.renderer
        first.close()
        with SimWorld.empty(seed=1) as again:  # the reused (reset) client renders the same scene the same
            assert again.renderer == renderer
            _scene(again)
            assert np.array_equal(img_first, again.render(T, K, (320, 240)))
    finally:
        for w in (first, a, b, empty):
            w.close()


def _stripe_metrics(img, mask):
    g = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(float)
    hp = g - cv2.GaussianBlur(g, (0, 0), 4)
    rows = np.array([g[i][mask[i]].mean() for i in range(g.shape[0]) if mask[i].sum() > 20])
    cols = np.array([g[:, j][mask[:, j]].mean() for j in range(g.shape[1]) if mask[:, j].sum() > 20])
    return hp[mask].std(), max(np.abs(np.diff(rows, 2)).max(), np.abs(np.diff(cols, 2)).max())


K_HALF = np.array([[300.0, 0, 161.2], [0, 290.0, 118.6], [0, 0, 1]])


def _check_flat(w, renderer, body, eye, at):
    r = w.render_full(look_at(eye, at), K_HALF, (320, 240))
    mask = cv2.erode((r.segmentation == w.body_id(body)).astype(np.uint8), np.ones((15, 15)),
                     borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
    assert mask.sum() > 2000
    hp, step = _stripe_metrics(r.bgr, mask)
    assert hp < 0.7, f"{renderer}: stripes on {body} from {eye}: high-pass std {hp:.2f}"
    assert step < 2.5, f"{renderer}: shading step on {body} from {eye}: {step:.1f} grey levels"


EYES = [[0.0, -0.3, 0.5], [0.2, -0.5, 0.3], [-0.4, 0.3, 0.25], [0.0, -0.6, 0.15]]


@pytest.mark.parametrize("renderer", ["egl", "tiny"])
def test_no_shadow_stripes_on_flat_planes(renderer):
    """A floor (a plane primitive) and a uniform tilted target must render without shadow-acne stripes or
    shading steps (high-pass residual; second differences of row/column means), on both renderers."""
    try:
        w = SimWorld(renderer=renderer)
    except ConfigError as e:
        pytest.skip(str(e))
    with w:
        w.add_primitive("floor", "plane", [3, 3], colour=[0.8, 0.8, 0.8])
        for eye in EYES:
            _check_flat(w, renderer, "floor", eye, [0, 0, 0])
        w.add_textured_plane(np.full((64, 64, 3), 200, np.uint8), 0.3, pose_T([0, 0, 0.05], [30, 20, 0]), "card")
        for eye in (EYES[0], EYES[1], EYES[3]):  # EYES[2] sees the card from behind (culled)
            _check_flat(w, renderer, "card", eye, [0, 0, 0.05])
            _check_flat(w, renderer, "floor", eye, [0, 0, 0.05])


@pytest.mark.parametrize("renderer", ["auto", "tiny"])
def test_a_new_world_never_shows_a_closed_worlds_bodies(renderer):
    """Regression: EGL kept stale textures/visuals across resetSimulation of a reused client."""
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50),
                                  cv2.aruco.DetectorParameters())
    T = look_at([0.05, -0.1, 0.3], [0, 0, 0])
    for marker_id in (3, 4):
        with SimWorld.empty(renderer=renderer) as old:
            old.add_textured_plane("chessboard:9x7", 0.22, pose_T([0, 0, 0]), "board")
            old.add_primitive("ball", "sphere", 0.02)
            old.render(T, K, (64, 48))
        with SimWorld.empty(renderer=renderer) as w:
            w.add_body("target", "m", pose_T([0, 0.01, 0], [20, 10, 30]), image=f"aruco:DICT_4X4_50:{marker_id}",
                       marker_size=0.05)
            r = w.render_full(T, K, (640, 480))
            assert set(np.unique(r.segmentation)) == {-1, w.body_id("m")}
            ids = det.detectMarkers(cv2.cvtColor(r.bgr, cv2.COLOR_BGR2GRAY))[1]
            assert ids is not None and ids.ravel().tolist() == [marker_id]


def test_user_obj_mesh_takes_a_uv_texture(tmp_path):
    from surgapp.sim import meshes
    obj = meshes.write_obj(tmp_path / "card.obj", meshes.quad(0.22, 0.22 * 9 / 11))  # chessboard:9x7 aspect
    table = {"bodies": [{"name": "card", "kind": "obj", "path": str(obj), "texture": "chessboard:9x7",
                         "rpy": [10, -5, 0]}]}
    with SimWorld.from_config(table, seed=0) as w:
        img = w.render(pose_T([0.0, 0.0, 0.4], [180, 0, 0]), K, (640, 480))
        ok, corners = cv2.findChessboardCorners(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), (8, 6))
        assert ok and len(corners) == 48


def test_light_flicker_changes_brightness_per_frame():
    table = {"background": [0, 0, 0], "light": {"intensity": 0.8, "flicker": {"amplitude": 0.25, "frequency": 1.0}},
             "bodies": [{"name": "card", "kind": "target", "image": "skimage:ihc", "size": 0.3}]}
    with SimWorld.from_config(table, seed=0) as w:
        T = pose_T([0.0, 0.0, 0.4], [180, 0, 0])
        dim = w.render(T, K, (320, 240)).astype(float)
        w.step(0.25)  # sin peak: intensity x 1.25
        bright = w.render(T, K, (320, 240)).astype(float)
        lit = (dim > 10) & (bright < 250)
        assert np.median(bright[lit] / dim[lit]) == pytest.approx(1.25, abs=0.03)
