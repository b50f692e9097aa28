"""SimWorld base poses are URDF root-link origins, not pybullet's base inertial frame (centre of mass).

Ground truth: the pose the URDF was loaded at (pybullet's loadURDF places the root-link origin there) and
pybullet's own getLinkState of every link, which must not move when a body is re-set to its own pose.
"""

import numpy as np
import pybullet as p
import pytest

from surgapp.session.clock import SimClock
from surgapp.frames import FrameRegistry
from surgapp.sim.world import SimWorld, pose_T

# a base link whose centre of mass is offset AND rotated from its origin, plus one child link
_URDF = """<?xml version="1.0"?>
<robot name="offset">
  <link name="root">
    <inertial><origin xyz="0.03 -0.02 0.05" rpy="0.3 -0.2 0.5"/><mass value="1.0"/>
      <inertia ixx="1e-3" ixy="0" ixz="0" iyy="2e-3" iyz="0" izz="3e-3"/></inertial>
    <visual><geometry><box size="0.02 0.02 0.02"/></geometry></visual>
  </link>
  <link name="child">
    <inertial><origin xyz="0 0 0.01" rpy="0 0 0"/><mass value="0.1"/>
      <inertia ixx="1e-5" ixy="0" ixz="0" iyy="1e-5" iyz="0" izz="1e-5"/></inertial>
  </link>
  <joint name="j" type="revolute"><parent link="root"/><child link="child"/>
    <origin xyz="0.1 0 0.2" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
</robot>
"""

T_LOAD = pose_T([0.2, -0.1, 0.1], [15, -25, 40])


def _link_states(w: SimWorld, body: int) -> np.ndarray:
    """Every link's world frame (pybullet's link frame = URDF link origin) as (n, 7) pos + quat."""
    rows = []
    for i in range(p.getNumJoints(body, physicsClientId=w.client)):
        s = p.getLinkState(body, i, computeForwardKinematics=True, physicsClientId=w.client)
        rows.append(list(s[4]) + list(s[5]))
    return np.array(rows)


@pytest.fixture(params=["tiny", "panda"])
def urdf_path(request, tmp_path):
    if request.param == "panda":
        return "franka_panda/panda.urdf"
    path = tmp_path / "offset.urdf"
    path.write_text(_URDF)
    return str(path)


def test_urdf_body_reports_the_pose_it_was_loaded_at(urdf_path):
    with SimWorld.empty(seed=0) as w:
        body = w.load_urdf(urdf_path, T_LOAD, "arm")
        d = p.getDynamicsInfo(body, -1, physicsClientId=w.client)
        assert np.linalg.norm(d[3]) > 0.01  # the case under test: the base COM is off its origin
        np.testing.assert_allclose(w.body_pose("arm"), T_LOAD, atol=1e-9)
        # independent check: the first child link sits at T_LOAD @ (its joint origin) when the joint is at 0
        if urdf_path.endswith("offset.urdf"):
            child = p.getLinkState(body, 0, computeForwardKinematics=True, physicsClientId=w.client)[4]
            np.testing.assert_allclose(child, (T_LOAD @ [0.1, 0, 0.2, 1])[:3], atol=1e-9)


def test_set_body_pose_of_its_own_pose_moves_no_link(urdf_path):
    with SimWorld.empty(seed=0) as w:
        body = w.load_urdf(urdf_path, T_LOAD, "arm")
        before = _link_states(w, body)
        w.set_body_pose("arm", w.body_pose("arm"))
        np.testing.assert_allclose(_link_states(w, body), before, atol=1e-9)
        np.testing.assert_allclose(w.body_pose("arm"), T_LOAD, atol=1e-9)
        # a new pose: the body reports exactly that and its links move rigidly with it
        T_new = pose_T([-0.3, 0.4, 0.2], [-30, 10, 100])
        w.set_body_pose("arm", T_new)
        np.testing.assert_allclose(w.body_pose("arm"), T_new, atol=1e-9)
        w.set_body_pose("arm", T_LOAD)
        np.testing.assert_allclose(_link_states(w, body), before, atol=1e-9)


def test_scripted_motion_and_registry_use_the_urdf_origin(tmp_path):
    path = tmp_path / "offset.urdf"
    path.write_text(_URDF)
    clock = SimClock()
    frames = FrameRegistry(clock=clock)
    table = {"bodies": [{"name": "arm", "kind": "urdf", "path": str(path), "xyz": [0.2, -0.1, 0.1],
                         "rpy": [15, -25, 40],
                         "motion": {"kind": "sine", "axis": [1, 0, 0], "amplitude": 0.03, "frequency": 0.5}}]}
    with SimWorld.from_config(table, seed=0, frames=frames, clock=clock) as w:
        np.testing.assert_allclose(frames.lookup("world", "arm"), T_LOAD, atol=1e-9)  # t = 0: sine is 0
        w.step(0.5)  # quarter period: displaced by the amplitude, orientation kept
        T = frames.lookup("world", "arm")
        np.testing.assert_allclose(T[:3, :3], T_LOAD[:3, :3], atol=1e-9)
        assert np.linalg.norm(T[:3, 3] - T_LOAD[:3, 3]) == pytest.approx(0.03, abs=1e-9)
        np.testing.assert_allclose(T, w.body_pose("arm"), atol=1e-12)
