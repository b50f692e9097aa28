"""Simulated robots as devices in the shared SimWorld: registry publishing, motion, refusals.

Ground truth is pybullet's own link states of the body in the world (getLinkState), the SimClock
and closed-form motion times.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest

from surgapp.session.clock import SimClock
from surgapp.devices.factory import DeviceEnv, open_device
from surgapp.devices.safety import MotionStopped, StalePoseRefused
from surgapp.errors import ConfigError, DeviceError, MotionRefused
from surgapp.frames import FrameRegistry
from surgapp.kinematics.dh import PAPER_004_OFFSETS
from surgapp.sim.world import SimWorld


@pytest.fixture
def env():
    clock = SimClock()
    frames = FrameRegistry(clock=clock)
    world = SimWorld(seed=0, frames=frames, clock=clock, renderer="tiny")
    e = DeviceEnv(frames=frames, clock=clock, seed=3, world_factory=lambda: world)
    yield e
    world.close()


def link_state(robot, link_name):
    """T_world_link from pybullet for the robot's body in the world."""
    client = robot.world.client
    for i in range(p.getNumJoints(robot.body, physicsClientId=client)):
        if p.getJointInfo(robot.body, i, physicsClientId=client)[12].decode() == link_name:
            s = p.getLinkState(robot.body, i, computeForwardKinematics=True, physicsClientId=client)
            T = np.eye(4)
            T[:3, :3] = np.array(p.getMatrixFromQuaternion(s[5])).reshape(3, 3)
            T[:3, 3] = s[4]
            return T
    raise KeyError(link_name)


def pose_err(T, T_ref):
    R = T_ref[:3, :3].T @ T[:3, :3]
    return (float(np.linalg.norm(T[:3, 3] - T_ref[:3, 3])),
            math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


BASE = [0.3, -0.2, 0.1, 0.0, 0.0, 0.5]


def open_panda(env, **params):
    return open_device("arm", "robot", {"backend": "sim-panda", "base_pose": BASE, **params}, env)


# --- Panda --------------------------------------------------------------------------------------------

def test_panda_publishes_every_link_matching_pybullet(env):
    with open_panda(env) as arm:
        rng = np.random.default_rng(4)
        lo, hi = arm.joint_limits[:, 0], arm.joint_limits[:, 1]
        for _ in range(5):
            q = np.clip(arm.joint_positions() + rng.uniform(-0.4, 0.4, 7), lo, hi)
            arm.move_joints(q, speed=1.0)
            now = env.clock()
            for link in ("panda_link3", "panda_link7", "panda_hand", "panda_leftfinger", "panda_grasptarget"):
                T_world = env.frames.lookup("world", link, max_age=1e-9)  # stamped now
                np.testing.assert_allclose(T_world, link_state(arm, link), atol=1e-6)
            edge = {(e.parent, e.child): e for e in env.frames.edges()}[("panda_link0", "panda_hand")]
            assert edge.stamp == now and not edge.static
        # the base hangs (static) under the world body "panda"; world -> base is the configured base pose
        assert {(e.parent, e.child): e for e in env.frames.edges()}[("panda", "panda_link0")].static
        assert env.frames.path("world", "panda_link0") == ["world", "panda", "panda_link0"]
        from surgapp.devices.arm_settings import T_from_param
        np.testing.assert_allclose(env.frames.lookup("world", "panda_link0"), T_from_param(BASE, "base"), atol=1e-9)
        np.testing.assert_allclose(arm.joint_positions(), q)
        client = arm.world.client
        got = [p.getJointState(arm.body, i, physicsClientId=client)[0] for i in range(7)]
        np.testing.assert_allclose(got, q, atol=1e-12)


def test_panda_motion_takes_the_speed_limited_time(env):
    with open_panda(env) as arm:
        q0 = arm.joint_positions()
        q1 = q0.copy()
        q1[0] += 0.8
        q1[3] += 0.3
        t0 = env.clock()
        arm.move_joints(q1, speed=0.25)
        vmax = 2.1750  # joint 1 limit from the URDF
        assert env.clock() - t0 == pytest.approx(0.8 / (0.25 * vmax), rel=1e-9)
        times = env.frames.history_of("panda_link0", "panda_link1")[0]
        assert len(times) > 5  # intermediate states were published while moving


def test_panda_move_to_pose_reaches_the_target_in_the_world(env):
    with open_panda(env) as arm:
        T = arm.fk()["panda_hand"].copy()
        T[:3, 3] += [0.08, -0.05, -0.1]
        q = arm.move_to_pose(T)
        np.testing.assert_allclose(arm.joint_positions(), q)
        T_world = env.frames.lookup("world", "panda_link0") @ T
        mm, deg = pose_err(link_state(arm, "panda_hand"), T_world)
        assert mm < 1e-3 and deg < 0.5
        assert arm.reachable(T)
        far = T.copy()
        far[:3, 3] = [2.0, 0.0, 0.5]
        assert not arm.reachable(far)


def test_panda_wrist_camera_mount(env):
    with open_panda(env, camera_offset=[0.05, 0.0, 0.04, 0.0, 0.0, math.pi / 2]) as arm:
        T_hand_cam = env.frames.lookup("panda_hand", "panda_wrist_camera")
        np.testing.assert_allclose(T_hand_cam[:3, 3], [0.05, 0.0, 0.04], atol=1e-12)
        np.testing.assert_allclose(T_hand_cam[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
        q = arm.joint_positions()
        q[5] += 0.3
        arm.move_joints(q)
        np.testing.assert_allclose(env.frames.lookup("world", "panda_wrist_camera"),
                                   link_state(arm, "panda_hand") @ T_hand_cam, atol=1e-6)


def test_panda_refusals_leave_the_arm_and_the_clock_untouched(env):
    with open_panda(env, workspace=[[-0.5, -0.5, 0.0], [0.5, 0.5, 0.9]]) as arm:
        q0, t0 = arm.joint_positions(), env.clock()
        beyond = q0.copy()
        beyond[3] = 0.2  # joint 4 upper limit is 0.0 rad
        with pytest.raises(MotionRefused, match=r"joint panda_joint4 = 11\.46 deg is 11\.46 deg beyond its limit"):
            arm.move_joints(beyond)
        T = arm.fk()["panda_hand"].copy()
        T[:3, 3] = [0.55, 0.0, 0.4]  # reachable, 50 mm beyond the box's x = 0.5 m face
        assert not arm.reachable(T)
        with pytest.raises(MotionRefused, match=r"workspace box at the target: \(0\.5500, 0\.0000, 0\.4000\) m is "
                                                r"50\.0 mm outside"):
            arm.move_to_pose(T)
        slow = q0.copy()
        slow[0] += 2.0
        with pytest.raises(MotionRefused, match=r"takes 9\.20 s .* timeout of 1\.00 s"):
            arm.move_joints(slow, speed=0.1, timeout=1.0)
        with pytest.raises(MotionRefused, match="speed must be a fraction"):
            arm.move_joints(slow, speed=1.5)
        far = np.eye(4)
        far[:3, 3] = [1.6, 0.0, 0.3]
        with pytest.raises(MotionRefused, match="beyond the farthest"):
            arm.move_to_pose(far)
        np.testing.assert_array_equal(arm.joint_positions(), q0)
        assert env.clock() == t0


def test_panda_refuses_targets_computed_from_stale_poses(env):
    with open_panda(env, max_age=0.2) as arm:
        T_target = arm.fk()["panda_hand"].copy()
        T_target[:3, 3] += [0.05, 0.0, -0.05]
        env.frames.set("panda_link0", "needle", T_target, stamp=env.clock(), source="test")
        arm.world.step(0.5)  # the needle pose is now 0.5 s old
        q0 = arm.joint_positions()
        with pytest.raises(StalePoseRefused, match=r"needle.*max_age = 0\.200 s"):
            arm.move_to_frame("needle")
        with pytest.raises(StalePoseRefused, match=r"0\.500 s old"):
            arm.move_to_pose(T_target, stamp=env.clock() - 0.5)
        np.testing.assert_array_equal(arm.joint_positions(), q0)
        env.frames.set("panda_link0", "needle", T_target, stamp=env.clock(), source="test")
        arm.move_to_frame("needle")
        mm, _ = pose_err(arm.fk()["panda_hand"], T_target)
        assert mm < 1e-3


def test_a_fresh_target_seen_by_the_wrist_camera_is_not_refused_for_the_arm_standing_still(env):
    """The target hangs under the arm's own links (hand -> wrist camera -> needle); the arm has not moved for
    a second, but its joint state is known now, so only the detection's age counts."""
    with open_panda(env, max_age=0.2) as arm:
        arm.world.step(1.0)  # time passes (camera frames), the arm holds still
        T_cam_needle = np.eye(4)
        T_cam_needle[:3, 3] = [0.0, 0.02, 0.12]
        env.frames.set("panda_wrist_camera", "needle", T_cam_needle, stamp=env.clock(), source="test")
        T_base_needle = env.frames.lookup("panda_link0", "needle")
        arm.move_to_frame("needle")
        mm, _ = pose_err(arm.fk()["panda_hand"], T_base_needle)
        assert mm < 1e-3
        arm.world.step(0.5)  # now the detection itself is stale
        with pytest.raises(StalePoseRefused, match="needle"):
            arm.move_to_frame("needle")


def test_stop_interrupts_a_motion_and_reports_it(env):
    with open_panda(env) as arm:
        q0 = arm.joint_positions()
        target = q0.copy()
        target[0] += 1.0
        ticks = []

        def on_edge(info, T):
            if info.child == "panda_link1":
                ticks.append(info.stamp)
                if len(ticks) == 5:
                    arm.stop()

        unsubscribe = env.frames.subscribe(on_edge)
        with pytest.raises(MotionStopped, match="stopped at"):
            arm.move_joints(target, speed=0.5)
        unsubscribe()
        q = arm.joint_positions()
        assert q0[0] < q[0] < target[0]
        np.testing.assert_allclose(link_state(arm, "panda_link1"),
                                   env.frames.lookup("world", "panda_link1"), atol=1e-6)
        arm.move_joints(target)  # a new command runs normally
        np.testing.assert_allclose(arm.joint_positions(), target)


def test_panda_bad_parameters_name_the_fix(env):
    with pytest.raises(ConfigError, match="unknown parameter.*valid:"):
        open_device("arm", "robot", {"backend": "sim-panda", "tool_lnik": "hand"}, env)
    with pytest.raises(ConfigError, match="unknown link"):
        open_device("arm", "robot", {"backend": "sim-panda", "tool_link": "elbow"}, env)
    with pytest.raises(ConfigError, match="home: expected 7"):
        open_device("arm", "robot", {"backend": "sim-panda", "home": [0, 0]}, env)
    with pytest.raises(ConfigError, match="workspace"):
        open_device("arm", "robot", {"backend": "sim-panda", "workspace": [[1, 1, 1], [0, 0, 0]]}, env)
    for bad in ([[1, 2, 3], [0, 0]], ["a", "b", "c"], [float("nan")] * 3, (2 * np.eye(4)).tolist()):
        with pytest.raises(ConfigError, match="base_pose"):
            open_device("arm", "robot", {"backend": "sim-panda", "base_pose": bad}, env)
    with pytest.raises(ConfigError, match="home: expected 7"):
        open_device("arm", "robot", {"backend": "sim-panda", "home": ["a"] * 7}, env)
    with pytest.raises(ConfigError, match="max_age: .* must be positive"):
        open_device("arm", "robot", {"backend": "sim-psm", "max_age": 0.0}, env)
    arm = open_device("arm", "robot", {"backend": "sim-panda"}, env)
    with pytest.raises(DeviceError, match="not open"):
        arm.move_joints(arm.home_q)


# --- PSM --------------------------------------------------------------------------------------------

def open_psm(env, **params):
    return open_device("psm", "robot", {"backend": "sim-psm", "base_pose": [0.1, 0.2, 0.3, 0.2, -0.1, 0.3],
                                        **params}, env)


def test_psm_world_renders_the_true_arm_and_reports_the_nominal_one(env):
    with open_psm(env, marker_offset=[0.0, 0.02, 0.0]) as psm:
        rng = np.random.default_rng(8)
        lim = psm.joint_limits
        for _ in range(5):
            q = rng.uniform(lim[:, 0] * 0.8, lim[:, 1] * 0.8)
            q[2] = rng.uniform(0.05, 0.2)
            psm.move_joints(q, speed=1.0)
            for link in ("outer_pitch", "insertion", "outer_wrist_yaw", "tool_tip", "jaw_left"):
                truth = link_state(psm, f"psm_{link}")
                np.testing.assert_allclose(env.frames.lookup("world", f"psm_true_{link}"), truth, atol=1e-6)
                T_base = env.frames.lookup("world", "psm_base")
                np.testing.assert_allclose(T_base @ psm.fk(model="true")[f"psm_{link}"], truth, atol=1e-6)
            # the tracker's markers: one on the true tip, one fixed to the base
            np.testing.assert_allclose(env.frames.lookup("psm_true_tool_tip", "psm_tip_marker")[:3, 3], [0, 0.02, 0])
            tip = link_state(psm, "psm_tool_tip")  # pybullet's tip of the rendered (true) arm
            np.testing.assert_allclose(env.frames.lookup("world", "psm_tip_marker")[:3, 3],
                                       tip[:3, 3] + 0.02 * tip[:3, 1], atol=1e-6)
            np.testing.assert_allclose(env.frames.lookup("psm_base", "psm_base_marker")[:3, 3], [0.08, 0.05, 0.12])
            nominal = env.frames.lookup("psm_base", "psm_tool_tip")
            np.testing.assert_allclose(nominal, psm.kin.fk(q[:6], "nominal"), atol=1e-12)
            assert np.linalg.norm(nominal[:3, 3] - psm.fk(model="true")["psm_tool_tip"][:3, 3]) > 1e-3


def test_psm_true_table_follows_the_session_parameters(env):
    with open_psm(env, offsets="none", dh_offsets={"3": {"d": -0.005}, "2": {"a": 0.004}}) as psm:
        assert psm.true.offsets_from(psm.nominal) == {2: {"a": pytest.approx(0.004)}, 3: {"d": pytest.approx(-0.005)}}
    with open_psm(env, prefix="psm2_") as psm:  # default: paper 004's offsets, seeded by the session seed
        diff = psm.true.offsets_from(psm.nominal)
        for field, value in PAPER_004_OFFSETS[2].items():
            assert diff[2][field] == pytest.approx(value)
    with pytest.raises(ConfigError, match="offsets: unknown preset 'papr'"):
        open_psm(env, offsets="papr")
    with pytest.raises(ConfigError, match="unknown field"):
        open_psm(env, dh_offsets={"2": {"beta": 0.1}})


def test_psm_move_to_pose_uses_the_nominal_model(env):
    with open_psm(env) as psm:
        T = psm.kin.fk([0.2, -0.1, 0.15, 0.3, 0.2, -0.1])
        q = psm.move_to_pose(T)
        mm, deg = pose_err(env.frames.lookup("psm_base", "psm_tool_tip"), T)
        assert mm < 1e-3 and deg < 0.5
        true_mm, _ = pose_err(env.frames.lookup("psm_base", "psm_true_tool_tip"), T)
        assert true_mm > 2e-3  # what the uncalibrated arm really does: paper 004's problem
        # with the true model as the controller's model, the true tip lands on the target
        q_true = psm.ik(T, model="true")
        psm.move_joints(q_true)
        mm, deg = pose_err(env.frames.lookup("psm_base", "psm_true_tool_tip"), T)
        assert mm < 1e-3 and deg < 0.5
        assert q.shape == (7,)
        # an identified model loaded into the controller: move_to_pose and the reported frames follow it
        psm.set_model(psm.true)
        T2 = psm.kin.fk([-0.1, 0.15, 0.12, -0.3, 0.1, 0.2], "true")
        psm.move_to_pose(T2)
        for frame in ("psm_true_tool_tip", "psm_tool_tip"):
            mm, deg = pose_err(env.frames.lookup("psm_base", frame), T2)
            assert mm < 1e-3 and deg < 0.5


def test_psm_refusals(env):
    with open_psm(env, workspace=[[-0.1, -0.1, -0.15], [0.1, 0.1, 0.05]]) as psm:
        q0 = psm.joint_positions()
        T = psm.kin.fk([0.0, 0.0, 0.1, 0, 0, 0])
        T[:3, 3] = [0.0, 0.0, -0.45]
        with pytest.raises(MotionRefused, match=r"insertion = 4\d\d\.\d mm"):
            psm.move_to_pose(T)
        with pytest.raises(MotionRefused, match=r"joint psm_insertion = 300\.0 mm is 60\.0 mm beyond"):
            psm.move_joints(np.array([0, 0, 0.3, 0, 0, 0, 0]))
        # straight down the shaft, the tip sits at z = -(q3 - 0.4318 + 0.4162 + 0.0091) = -0.1935 m
        with pytest.raises(MotionRefused, match=r"\(0\.0000, 0\.0000, -0\.1935\) m is 43\.5 mm outside"):
            psm.move_joints(np.array([0.0, 0.0, 0.2, 0, 0, 0, 0]))
        np.testing.assert_array_equal(psm.joint_positions(), q0)
        psm.move_jaw(math.radians(40))
        assert psm.joint_positions()[6] == pytest.approx(math.radians(40))


def test_a_sim_camera_rides_on_the_wrist_mount(env):
    """End to end: the camera mounted on panda_wrist_camera sees a sphere where the arm's TRUE pose
    (pybullet link state of the hand, times the mount offset) says it should be."""
    import cv2

    with open_panda(env) as arm:
        q = arm.joint_positions()
        q[0] += 0.4
        q[5] -= 0.3
        arm.move_joints(q)
        cam = open_device("camera", "camera", {"backend": "sim", "mount": "panda_wrist_camera", "width": 320,
                                               "height": 240, "calibration": "truth", "noise_sigma": 0.0}, env)
        with cam:
            T_world_cam = link_state(arm, "panda_hand") @ env.frames.lookup("panda_hand", "panda_wrist_camera")
            np.testing.assert_allclose(cam.pose(), T_world_cam, atol=1e-6)
            p_cam = np.array([0.02, -0.015, 0.35])
            centre = T_world_cam[:3, :3] @ p_cam + T_world_cam[:3, 3]
            T_sphere = np.eye(4)
            T_sphere[:3, 3] = centre
            arm.world.add_primitive("ball", "sphere", 0.02, T_sphere, colour=(1.0, 0.0, 0.0))
            frame = cam.grab()
            img = frame.image.astype(int)
            red = (img[:, :, 2] > 150) & (img[:, :, 1] < 80) & (img[:, :, 0] < 80)
            assert red.sum() > 50
            ys, xs = np.nonzero(red)
            uv, _ = cv2.projectPoints(p_cam[None], np.zeros(3), np.zeros(3), frame.K, frame.dist)
            assert np.hypot(xs.mean() - uv[0, 0, 0], ys.mean() - uv[0, 0, 1]) < 1.0


def test_fk_of_the_current_state_republishes_it(env):
    with open_psm(env) as psm:
        env.clock.advance(0.7)
        poses = psm.fk()
        edge = {(e.parent, e.child): e for e in env.frames.edges()}[("psm_base", "psm_tool_tip")]
        assert edge.stamp == env.clock()
        np.testing.assert_allclose(env.frames.lookup("psm_base", "psm_tool_tip"), poses["psm_tool_tip"])
        other = psm.fk(np.array([0.1, 0.1, 0.1, 0, 0, 0, 0]))  # a hypothetical q is not published
        assert not np.allclose(other["psm_tool_tip"], env.frames.lookup("psm_base", "psm_tool_tip"))


def test_stop_from_another_thread_during_a_real_time_motion(env):
    import threading
    import time

    with open_panda(env, realtime=1.0) as arm:
        q0 = arm.joint_positions()
        target = q0.copy()
        target[0] += 1.0  # 0.92 s at speed 0.5
        threading.Timer(0.25, arm.stop).start()
        t0 = time.monotonic()
        with pytest.raises(MotionStopped):
            arm.move_joints(target, speed=0.5)
        assert time.monotonic() - t0 < 0.8
        q = arm.joint_positions()
        assert q0[0] + 0.05 < q[0] < target[0] - 0.05
    with pytest.raises(ConfigError, match="realtime"):
        open_panda(env, realtime=-1.0)


def test_close_and_reopen_keeps_the_arm(env):
    arm = open_panda(env)
    with arm:
        q = arm.joint_positions()
        q[1] += 0.2
        arm.move_joints(q)
    with pytest.raises(DeviceError, match="not open"):
        arm.move_joints(q)
    with arm:  # the same body, where it was left
        np.testing.assert_allclose(arm.joint_positions(), q)
        np.testing.assert_allclose(env.frames.lookup("world", "panda_link2"), link_state(arm, "panda_link2"), atol=1e-6)
