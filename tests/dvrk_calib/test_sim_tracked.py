"""The simulation pieces paper 004 needs, against independent truth: the tracked board's grid frame is where
OpenCV finds the rendered board, its marker sits at eq. 2's offset, a holder carries its marker, and the
tracker's distortion is the fixed field it claims to be."""

from __future__ import annotations

import numpy as np
import pytest

from surgapp.devices.factory import DeviceEnv, open_device
from surgapp.errors import ConfigError
from surgapp.frames import FrameRegistry
from surgapp.session.clock import SimClock
from surgapp.sim.tracker_distortion import TrackerDistortion
from surgapp.sim.world import SimWorld, look_at
from surgapp.vision.boards import parse_board
from surgapp.vision.detection import detect_board
from surgapp.vision.errors import pose_error
from surgapp.vision.pnp import solve_pnp

BOARD = {"kind": "charuco", "cols": 6, "rows": 5, "square_length_m": 0.01, "marker_length_m": 0.007,
         "dictionary": "DICT_4X4_50"}
G_MDD = [[0, 0, -1, 0], [-1, 0, 0, -0.08], [0, 1, 0, 0], [0, 0, 0, 1]]


def _world(bodies):
    clock = SimClock()
    frames = FrameRegistry(clock=clock)
    world = SimWorld.from_config({"bodies": bodies, "renderer": "tiny"}, seed=0, frames=frames, clock=clock)
    return world, frames, DeviceEnv(frames=frames, clock=clock, seed=0, world_factory=lambda: world)


def test_tracked_board_grid_frame_is_where_the_camera_finds_the_board():
    world, frames, env = _world([{"name": "board", "kind": "tracked_board", "board": BOARD, "marker_offset": G_MDD,
                                  "xyz": [0.01, -0.005, 0.0], "rpy": [15, -10, 30]}])
    eye = look_at([0.0, 0.06, 0.11], [0.0, 0.0, 0.0])
    cam = open_device("camera", "camera", {"backend": "sim", "width": 800, "height": 600, "fx": 600.0, "fy": 600.0,
                                           "xyz": eye[:3, 3].tolist(), "look_at": [0.0, 0.0, 0.0],
                                           "calibration": "truth", "noise_sigma": 0.0}, env)
    with world, cam:
        frame = cam.grab()
        spec = parse_board({"name": "b", **BOARD}, "board")
        obs = detect_board(frame.image, spec, cam.calibration)
        assert len(obs) >= 15
        T = solve_pnp(obs.object_points, obs.image_points, frame.K, frame.dist).T
        e = pose_error(T, frames.lookup("camera", "board_grid", stamp=frame.stamp))
        assert e.translation_mm < 0.3 and e.rotation_deg < 0.3, e
        # paper eq. 2: the marker frame Md sits at g_MdD from the grid D
        np.testing.assert_allclose(frames.lookup("board_marker", "board_grid"), np.array(G_MDD, float), atol=1e-12)


def test_holder_carries_its_marker_and_moves_it():
    world, frames, _ = _world([{"name": "holder", "kind": "holder", "marker_offset": [0.0, -0.04, -0.25, 0.2, 0.1, 0.0],
                                "xyz": [0.0, 0.07, 0.1]}])
    with world:
        T0 = frames.lookup("holder", "holder_marker")
        assert np.linalg.norm(T0[:3, 3] - [0.0, -0.04, -0.25]) < 1e-12
        T = world.body_pose("holder")
        T[:3, 3] += [0.05, 0.0, 0.0]
        world.set_body_pose("holder", T)
        world.publish()
        np.testing.assert_allclose(frames.lookup("world", "holder_marker"), T @ T0, atol=1e-9)


def test_bad_tracked_board_table_names_the_key():
    with pytest.raises(ConfigError, match=r"sim.bodies\[0\].board"):
        _world([{"name": "board", "kind": "tracked_board"}])


def test_distortion_is_fixed_smooth_and_of_the_configured_size():
    d = TrackerDistortion(0.0002, 0.6, seed=3)
    P = np.random.default_rng(0).uniform(-0.6, 0.6, (4000, 3)) + [0, 0, 1.5]
    D = np.array([d.displacement(p) for p in P])
    assert np.sqrt(np.mean(np.sum(D * D, axis=1))) == pytest.approx(0.0002, rel=0.1)
    # fixed: the same place, the same error; smooth: 1 mm away it barely changes (|grad| ~ 2 pi m / L)
    np.testing.assert_array_equal(d.displacement(P[0]), TrackerDistortion(0.0002, 0.6, seed=3).displacement(P[0]))
    assert np.linalg.norm(d.displacement(P[0] + 1e-3) - d.displacement(P[0])) < 1e-5
    T = np.eye(4)
    T[:3, 3] = P[1]
    out = d.apply(T)
    np.testing.assert_allclose(out[:3, 3] - P[1], d.displacement(P[1]), atol=1e-15)
    assert 0 < pose_error(out, T).rotation_deg < 0.5


def test_tracker_distortion_parameter_is_checked_and_applied():
    world, frames, env = _world([{"name": "probe", "kind": "primitive", "shape": "sphere", "size": 0.02,
                                  "xyz": [0.1, 0.0, 0.0], "collision": False}])
    base = {"backend": "sim", "frame": "N", "xyz": [0.0, -1.5, 0.3], "look_at": [0, 0, 0], "tools": {"p": "probe"},
            "noise_rms": 0.0}
    with world:
        with pytest.raises(ConfigError, match=r"devices.tracker.distortion: expected \{magnitude"):
            open_device("tracker", "tracker", {**base, "distortion": {"size": 1}}, env)
        with open_device("tracker", "tracker", {**base, "distortion": {"magnitude": 0.0003, "wavelength": 0.5}},
                         env) as trk:
            T_true = frames.lookup("N", "probe")
            a, b = trk.read().tools["p"].T_tracker_tool, trk.read().tools["p"].T_tracker_tool
            np.testing.assert_allclose(a, b, atol=1e-12)  # fixed: no noise, the same error every time
            np.testing.assert_allclose(a[:3, 3] - T_true[:3, 3], trk.distortion.displacement(T_true[:3, 3]), atol=1e-12)
