"""MotionGuard refusals, and the real-robot adapters' safety behaviour against stand-in client libraries.

The stand-ins (``franky``, ``crtk``/``dvrk`` modules injected into sys.modules) implement only the few
calls the adapters use, with instant moves; what is tested is OUR side: the permission rule, limits,
workspace, pose age, timeouts and publishing.  Nothing here talks to real hardware.
"""

from __future__ import annotations

import math
import sys
import threading
import types

import numpy as np
import pytest

from surgapp.session.clock import SimClock
from surgapp.devices.factory import DeviceEnv, open_device
from surgapp.devices.safety import MotionGuard, StalePoseRefused, WorkspaceBox
from surgapp.errors import ConfigError, DeviceError, MotionRefused
from surgapp.frames import FrameRegistry


def make_guard(**kw):
    clock = kw.pop("clock", SimClock())
    frames = kw.pop("frames", FrameRegistry(clock=clock))
    defaults = dict(role="arm", joint_names=["j1", "j2", "slide"], limits=[[-1, 1], [-2, 0.5], [0, 0.2]],
                    max_velocity=[1.0, 2.0, 0.1], kinds=["revolute", "revolute", "prismatic"],
                    workspace=WorkspaceBox((-0.5, -0.5, 0.0), (0.5, 0.5, 1.0)), max_age=0.3,
                    allow_motion=True, requires_permission=True, frames=frames, clock=clock)
    defaults.update(kw)
    return MotionGuard(**defaults)


def test_real_hardware_needs_explicit_permission():
    with pytest.raises(MotionRefused, match=r"set `allow_motion = true` in \[devices\.arm\]"):
        make_guard(allow_motion=False).check_allowed()
    make_guard(allow_motion=True).check_allowed()
    make_guard(allow_motion=False, requires_permission=False).check_allowed()  # simulation


def test_joint_limit_messages_name_joint_and_excess():
    g = make_guard()
    with pytest.raises(MotionRefused) as err:
        g.check_joints(np.array([1.1, -2.5, 0.25]))
    msg = str(err.value)
    assert f"joint j1 = {math.degrees(1.1):.2f} deg is {math.degrees(0.1):.2f} deg beyond" in msg
    assert f"joint j2 = {math.degrees(-2.5):.2f} deg is {math.degrees(0.5):.2f} deg beyond" in msg
    assert "joint slide = 250.0 mm is 50.0 mm beyond its limit [0.0 mm, 200.0 mm]" in msg
    with pytest.raises(MotionRefused, match="has 2 joint values, the arm has 3"):
        g.check_joints(np.array([0.0, 0.0]))
    with pytest.raises(MotionRefused, match="not finite"):
        g.check_joints(np.array([0.0, np.nan, 0.0]))
    g.check_joints(np.array([1.0, 0.5, 0.0]))  # limits are inclusive


def test_workspace_distance_is_euclidean_to_the_box():
    box = WorkspaceBox((-0.5, -0.5, 0.0), (0.5, 0.5, 1.0))
    assert box.distance_outside([0.0, 0.0, 0.5]) == 0.0
    assert box.distance_outside([0.8, 0.0, 0.5]) == pytest.approx(0.3)
    assert box.distance_outside([0.8, 0.9, -0.2]) == pytest.approx(math.sqrt(0.3**2 + 0.4**2 + 0.2**2))
    g = make_guard()
    with pytest.raises(MotionRefused, match=r"path sample 2/3: \(0\.0000, 0\.0000, -0\.1000\) m is 100\.0 mm outside"):
        g.check_workspace(np.array([[0, 0, 0.5], [0, 0, -0.1], [0, 0, 0.5]]))
    with pytest.raises(ConfigError, match="lower < upper"):
        WorkspaceBox((0, 0, 0), (1, -1, 1))
    with pytest.raises(ConfigError, match=r"expected \[\[xmin"):
        WorkspaceBox.from_param([1, 2, 3], "arm")


def test_the_joint_path_is_checked_not_only_the_target():
    g = make_guard()

    def points(Q):  # a made-up tool that dips below z = 0 half way along the path
        s = np.linspace(0, 1, len(Q) + 1)[1:]
        return np.column_stack([np.zeros_like(s), np.zeros_like(s), 0.5 - np.sin(np.pi * s) * 0.7])

    with pytest.raises(MotionRefused, match="path sample"):
        g.check_motion(np.zeros(3), np.array([0.5, 0.0, 0.1]), speed=1.0, timeout=10, path_points=points)


def test_timeout_and_speed():
    g = make_guard()
    assert g.motion_time(np.zeros(3), np.array([0.5, -1.0, 0.1]), 0.5) == pytest.approx(2.0)  # slide: 0.1/(0.5*0.1)
    with pytest.raises(MotionRefused, match=r"takes 2\.00 s .* timeout of 1\.50 s"):
        g.check_motion(np.zeros(3), np.array([0.5, -1.0, 0.1]), speed=0.5, timeout=1.5)
    for bad in (0.0, -0.1, 1.01, "fast"):
        with pytest.raises(MotionRefused, match="speed must be a fraction"):
            g.check_speed(bad)


def test_stale_inputs_are_refused_by_stamp_and_by_registry_edge():
    clock = SimClock()
    frames = FrameRegistry(clock=clock)
    g = make_guard(clock=clock, frames=frames, max_age=0.3)
    frames.set("tracker", "needle", np.eye(4), stamp=0.0)
    frames.set("base", "tracker", np.eye(4), static=True)
    clock.advance(0.2)
    g.check_fresh([("base", "needle")], stamp=0.0)
    clock.advance(0.2)  # the needle sample is now 0.4 s old
    with pytest.raises(StalePoseRefused, match=r"target's input stamp is 0\.400 s old, older than max_age = 0\.300 s"):
        g.check_fresh(stamp=0.0)
    with pytest.raises(StalePoseRefused, match=r"depends on base <- needle.*max_age = 0\.300 s"):
        g.check_fresh([("base", "needle")])
    edge = {(e.parent, e.child): e for e in frames.edges()}
    with pytest.raises(StalePoseRefused, match="edge tracker -> needle is 0.400 s old"):
        g.check_fresh([edge[("tracker", "needle")]])
    g.check_fresh([edge[("base", "tracker")]])  # static edges never go stale
    with pytest.raises(MotionRefused, match="depends on base <- nowhere"):
        g.check_fresh([("base", "nowhere")])
    make_guard(clock=clock, frames=frames, max_age=None).check_fresh(stamp=-100.0)  # age checks off


# --- real adapters against stand-in client libraries ------------------------------------------------

class FakeFranky(types.ModuleType):
    """The few franky calls the adapter uses; moves are instant unless ``block`` is set."""

    def __init__(self):
        super().__init__("franky")
        self.moves = []
        self.block = threading.Event()
        self.released = threading.Event()
        fake = self

        class JointMotion:
            def __init__(self, target):
                self.target = list(target)

        class Robot:
            def __init__(self, host):
                self.host = host
                self.q = [0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4]
                self.relative_dynamics_factor = 1.0

            @property
            def current_joint_state(self):
                return types.SimpleNamespace(position=list(self.q))

            def recover_from_errors(self):
                pass

            def move(self, motion):
                fake.moves.append((motion.target, self.relative_dynamics_factor))
                if fake.block.is_set():
                    fake.released.wait(5.0)
                    return
                self.q = list(motion.target)

            def stop(self):
                fake.released.set()

        self.Robot, self.JointMotion = Robot, JointMotion


@pytest.fixture
def env():
    clock = SimClock()
    return DeviceEnv(frames=FrameRegistry(clock=clock), clock=clock, seed=0)


def test_missing_stacks_are_named(env, monkeypatch):
    monkeypatch.setitem(sys.modules, "franky", None)  # import franky -> ImportError
    arm = open_device("arm", "robot", {"backend": "franka", "host": "172.16.0.2"}, env)
    with pytest.raises(DeviceError, match="pip install franky-control"):
        arm.open()
    monkeypatch.setitem(sys.modules, "crtk", None)
    psm = open_device("psm", "robot", {"backend": "dvrk"}, env)
    with pytest.raises(DeviceError, match="dVRK ROS 2 workspace"):
        psm.open()
    monkeypatch.setitem(sys.modules, "crtk", types.ModuleType("crtk"))  # the unrelated PyPI 'crtk'
    with pytest.raises(DeviceError, match="is not the CRTK ROS client"):
        psm.open()
    with pytest.raises(ConfigError, match="host: the Franka's FCI address is required"):
        open_device("arm", "robot", {"backend": "franka"}, env)


def test_franka_moves_only_when_allowed(env, monkeypatch):
    fake = FakeFranky()
    monkeypatch.setitem(sys.modules, "franky", fake)
    with open_device("arm", "robot", {"backend": "franka", "host": "10.0.0.2"}, env) as arm:
        q = arm.joint_positions()
        target = q.copy()
        target[0] += 0.3
        with pytest.raises(MotionRefused, match="allow_motion = true"):
            arm.move_joints(target)
        assert fake.moves == []
        # joint state is still published for a read-only session
        np.testing.assert_allclose(env.frames.lookup("panda_link0", "panda_hand"), arm.fk(q)["panda_hand"])
    with open_device("arm", "robot", {"backend": "franka", "host": "10.0.0.2", "allow_motion": True}, env) as arm:
        env.clock.advance(1.0)
        arm.move_joints(target, speed=0.3)
        assert fake.moves == [(pytest.approx(target.tolist()), 0.3)]
        edge = {(e.parent, e.child): e for e in env.frames.edges()}[("panda_link0", "panda_hand")]
        assert edge.stamp == 1.0
        np.testing.assert_allclose(env.frames.lookup("panda_link0", "panda_hand"), arm.fk(target)["panda_hand"])
        T = arm.fk()["panda_hand"].copy()
        T[:3, 3] += [0.05, 0.02, -0.05]
        q = arm.move_to_pose(T)
        np.testing.assert_allclose(arm.fk(q)["panda_hand"][:3, 3], T[:3, 3], atol=1e-3)
        beyond = target.copy()
        beyond[3] = 0.3
        n = len(fake.moves)
        with pytest.raises(MotionRefused, match="panda_joint4"):
            arm.move_joints(beyond)
        env.frames.set("panda_link0", "target", T, stamp=env.clock())
        env.clock.advance(1.0)
        with pytest.raises(StalePoseRefused):
            arm.move_to_frame("target")
        assert len(fake.moves) == n
    env.allow_motion = True  # the session-level switch also allows motion
    with open_device("arm", "robot", {"backend": "franka", "host": "10.0.0.2"}, env) as arm:
        arm.move_joints(arm.joint_positions())


def test_franka_timeout_halts_the_arm(env, monkeypatch):
    fake = FakeFranky()
    monkeypatch.setitem(sys.modules, "franky", fake)
    with open_device("arm", "robot", {"backend": "franka", "host": "h", "allow_motion": True}, env) as arm:
        fake.block.set()
        target = arm.joint_positions() + np.array([0.01, 0, 0, 0, 0, 0, 0])
        with pytest.raises(DeviceError, match=r"did not finish within 0\.3 s; the arm was told to stop"):
            arm.move_joints(target, speed=1.0, timeout=0.3)
        assert fake.released.is_set()


class FakeDvrk:
    """crtk + dvrk stand-ins: ``crtk.ral`` and ``dvrk.psm(ral, name)`` with measured_jp / move_jp / jaw."""

    def __init__(self):
        self.commands = []
        state = {"q": np.zeros(6), "jaw": np.zeros(1)}
        outer = self

        class Handle:
            def wait(self, *a, **k):
                return True

        class Jaw:
            def measured_jp(self):
                return state["jaw"].copy()

            def move_jp(self, v):
                outer.commands.append(("jaw", np.array(v)))
                state["jaw"] = np.array(v, float)
                return Handle()

        class Psm:
            def __init__(self, ral, name):
                self.name, self.jaw = name, Jaw()

            def measured_jp(self):
                return state["q"].copy()

            def move_jp(self, q):
                outer.commands.append(("arm", np.array(q)))
                state["q"] = np.array(q, float)
                return Handle()

        class Ral:
            def __init__(self, node):
                self.node = node

            def check_connections(self, timeout=5.0):
                pass

            def spin(self):
                pass

        self.crtk = types.ModuleType("crtk")
        self.crtk.ral = Ral
        self.dvrk = types.ModuleType("dvrk")
        self.dvrk.psm = Psm


def test_dvrk_psm_adapter_moves_with_permission_and_model(env, monkeypatch):
    fake = FakeDvrk()
    monkeypatch.setitem(sys.modules, "crtk", fake.crtk)
    monkeypatch.setitem(sys.modules, "dvrk", fake.dvrk)
    with open_device("psm", "robot", {"backend": "dvrk", "arm": "PSM2"}, env) as psm:
        with pytest.raises(MotionRefused, match="allow_motion"):
            psm.move_joints(np.array([0, 0, 0.1, 0, 0, 0, 0.3]))
        assert fake.commands == []
    params = {"backend": "dvrk", "allow_motion": True, "workspace": [[-0.1, -0.1, -0.15], [0.1, 0.1, 0.05]]}
    with open_device("psm", "robot", params, env) as psm:
        psm.move_joints(np.array([0.1, 0, 0.1, 0, 0, 0, 0.3]))
        assert [c[0] for c in fake.commands] == ["arm", "jaw"]
        np.testing.assert_allclose(psm.joint_positions(), [0.1, 0, 0.1, 0, 0, 0, 0.3])
        T = psm.kin.fk([0.1, 0.2, 0.12, 0.1, 0.2, -0.2])
        psm.move_to_pose(T)
        np.testing.assert_allclose(env.frames.lookup("psm_base", "psm_tool_tip")[:3, 3], T[:3, 3], atol=1e-3)
        n = len(fake.commands)
        with pytest.raises(MotionRefused, match=r"43\.5 mm outside"):
            psm.move_joints(np.array([0.0, 0.0, 0.2, 0, 0, 0, 0]))
        assert len(fake.commands) == n
