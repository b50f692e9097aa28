"""Simulated Polaris-like tracker: noise statistics, volume, line of sight, dropouts, rate, registry."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp.session.clock import SimClock
from surgapp.devices.factory import DeviceEnv, open_device
from surgapp.errors import ConfigError
from surgapp.frames import FrameRegistry
from surgapp.sim.world import SimWorld, pose_T


def _session(bodies, seed=0):
    clock = SimClock()
    frames = FrameRegistry(clock=clock, history=1000.0)
    world = SimWorld.from_config({"bodies": bodies}, seed=seed, frames=frames, clock=clock)
    return world, DeviceEnv(frames=frames, clock=clock, seed=seed, world_factory=lambda: world)


TOOL = {"name": "probe", "kind": "primitive", "shape": "sphere", "size": 0.02, "xyz": [0.0, 0.0, 0.0],
        "rpy": [10, 20, 30]}
# Tracker 1.5 m from the tool, looking at it (tracker z axis = viewing direction).
TRACKER = {"backend": "sim", "frame": "polaris", "xyz": [0.0, -1.5, 0.3], "look_at": [0, 0, 0],
           "tools": {"probe_m": "probe"}}


def test_noise_rms_matches_the_configured_model():
    world, env = _session([TOOL], seed=4)
    with world, open_device("tracker", "tracker", {**TRACKER, "noise_rms": 0.00025, "marker_radius": 0.05}, env) as trk:
        T_true = env.frames.lookup("polaris", "probe")
        dp, dr = [], []
        for _ in range(3000):
            s = trk.read()
            T = s.tools["probe_m"].T_tracker_tool
            dp.append(T[:3, 3] - T_true[:3, 3])
            dr.append(Rotation.from_matrix(T[:3, :3] @ T_true[:3, :3].T).as_rotvec())
        rms_pos = np.sqrt((np.square(dp).sum(axis=1)).mean())  # 3D RMS
        rms_rot = np.sqrt((np.square(dr).sum(axis=1)).mean())
        assert rms_pos == pytest.approx(0.00025, rel=0.1)
        assert rms_rot == pytest.approx(0.00025 / 0.05, rel=0.1)
        assert np.abs(np.mean(dp, axis=0)).max() < 0.00003  # unbiased


def test_rate_stamps_and_registry_publication():
    world, env = _session([TOOL])
    with world, open_device("tracker", "tracker", {**TRACKER, "rate": 20.0}, env) as trk:
        stamps = []
        for _ in range(5):
            s = trk.read()
            stamps.append(s.stamp)
            T_reg = env.frames.lookup("polaris", "probe_m")
            np.testing.assert_allclose(T_reg, s.tools["probe_m"].T_tracker_tool)
        np.testing.assert_allclose(np.diff(stamps), 0.05, atol=1e-12)
        assert env.clock() == pytest.approx(stamps[-1])
        assert [e for e in env.frames.edges() if e.child == "probe_m"][0].stamp == pytest.approx(stamps[-1])


def test_moving_tool_is_tracked_at_the_sample_time():
    moving = {**TOOL, "motion": {"kind": "sine", "axis": [1, 0, 0], "amplitude": 0.1, "frequency": 0.5}}
    world, env = _session([moving])
    with world, open_device("tracker", "tracker", TRACKER, env) as trk:
        for _ in range(12):
            s = trk.read()
            x_true = 0.1 * np.sin(2 * np.pi * 0.5 * s.stamp)
            T_world = env.frames.lookup("world", "polaris") @ s.tools["probe_m"].T_tracker_tool
            assert T_world[0, 3] == pytest.approx(x_true, abs=0.002)


def test_occluder_on_the_line_of_sight_hides_the_tool():
    wall = {"name": "drape", "kind": "primitive", "shape": "box", "size": [0.3, 0.01, 0.3], "xyz": [0, -0.7, 0.14]}
    world, env = _session([TOOL, wall])
    with world, open_device("tracker", "tracker", TRACKER, env) as trk:
        assert not trk.read().tools["probe_m"].visible
        world.set_body_pose("drape", pose_T([1.0, -0.7, 0.14]))
        assert trk.read().tools["probe_m"].visible
    world2, env2 = _session([TOOL, wall])
    with world2, open_device("tracker", "tracker", {**TRACKER, "occlusion": False}, env2) as trk:
        assert trk.read().tools["probe_m"].visible


def test_working_volume_limits_visibility():
    world, env = _session([TOOL])
    with world, open_device("tracker", "tracker", TRACKER, env) as trk:
        assert trk.read().tools["probe_m"].visible  # 1.53 m: inside the Polaris-like pyramid
        world.set_body_pose("probe", pose_T([0.0, 1.2, -0.24]))  # 2.7 m away: beyond far = 2.4 m
        assert not trk.read().tools["probe_m"].visible
        world.set_body_pose("probe", pose_T([1.2, 0.0, 0.0]))  # 1.2 m sideways at 1.5 m depth: outside the pyramid
        assert not trk.read().tools["probe_m"].visible
    world, env = _session([TOOL])
    box = {"kind": "box", "min": [-0.1, -0.1, 1.0], "max": [0.1, 0.1, 1.4]}
    with world, open_device("tracker", "tracker", {**TRACKER, "volume": box}, env) as trk:
        assert not trk.read().tools["probe_m"].visible  # 1.53 m deep: beyond the box


def test_dropouts_follow_the_configured_rate_and_are_seeded():
    def run(seed):
        world, env = _session([TOOL], seed=seed)
        with world, open_device("tracker", "tracker", {**TRACKER, "dropout": 0.2}, env) as trk:
            return [trk.read().tools["probe_m"] for _ in range(1000)]
    a, b = run(3), run(3)
    lost = np.array([not s.visible for s in a])
    assert 0.16 < lost.mean() < 0.24  # binomial(1000, 0.2): sd 0.013
    assert [s.visible for s in a] == [s.visible for s in b]
    assert all(np.array_equal(x.T_tracker_tool, y.T_tracker_tool) for x, y in zip(a, b) if x.visible)


@pytest.mark.parametrize("params, key", [
    ({"nosie_rms": 0.001}, "noise_rms"),
    ({"volume": {"kind": "pyramd"}}, "pyramid"),
    ({"volume": {"kind": "box", "min": [0, 0, 0]}}, "max"),
    ({"tools": {"probe": "probe"}}, "probe_tracked"),
    ({"rate": 0.0}, "rate"),
])
def test_bad_tracker_params_raise_config_error(params, key):
    world, env = _session([TOOL])
    with world, pytest.raises(ConfigError, match=key):
        open_device("tracker", "tracker", {**TRACKER, **params}, env)
