"""Simulated Franka Panda (pybullet_data ``franka_panda/panda.urdf``) behind the Robot interface.

* Kinematics: :class:`surgapp.kinematics.panda.PandaKinematics` (no world needed; FK from the URDF,
  verified IK: a residual above 1 mm / 0.5 deg is a MotionRefused with the numbers).
* The device (:class:`SimPanda`, backend ``sim-panda``): loaded into the session's SimWorld; publishes
  ``T_world_<base>`` (static) and ``T_<base>_<link>`` for every link with the current stamp; a
  wrist-camera mount frame (default ``panda_wrist_camera`` on ``panda_hand``) for a sim camera's
  ``mount``; motions interpolate at the speed limits and advance the world clock.

Link frame names are the URDF link names with ``panda_`` replaced by the ``prefix`` parameter.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from surgapp.devices.arm_settings import T_from_param, arm_settings
from surgapp.devices.factory import DeviceEnv, check_params, takes
from surgapp.devices.safety import MotionGuard, WorkspaceBox
from surgapp.errors import ConfigError
from surgapp.kinematics.fk import body_indices
from surgapp.kinematics.ik import time_ik
from surgapp.kinematics.panda import ARM_JOINTS, HOME_Q, PandaKinematics
from surgapp.sim.robot_base import SimRobot


class SimPanda(SimRobot):
    """The Panda in the session's pybullet world (see the module docstring)."""

    backend = "sim-panda"

    def __init__(self, role: str, *, world: Any, frames: Any, clock: Any, prefix: str = "panda_",
                 T_world_base: np.ndarray | None = None, tool_link: str = "hand",
                 camera_link: str = "hand", T_link_camera: np.ndarray | None = None,
                 camera_frame: str | None = None, workspace: WorkspaceBox | None = None,
                 max_age: float | None = 0.5, home_q: Sequence[float] = HOME_Q, seed: int = 0,
                 restarts: int = 8, control_dt: float = 0.02) -> None:
        self.kin = PandaKinematics(restarts=restarts, seed=seed)
        self.prefix = prefix
        self._frame_of = {ln: self._name(ln) for ln in self.kin.links}
        self._link_of = {v: k for k, v in self._frame_of.items()}
        self.base_frame = self._name(self.kin.chain.root)
        self.joint_names = [self._name(n) for n in ARM_JOINTS]
        self.joint_limits = self.kin.limits.copy()
        self.tool_link = self._resolve(tool_link)
        self.camera_link = self._resolve(camera_link)
        self.camera_frame = camera_frame or f"{prefix}wrist_camera"
        # Default mount: 5 cm out along the hand's x, 4 cm along its z, looking along the approach (z) axis.
        self.T_link_camera = np.asarray(T_link_camera, float) if T_link_camera is not None else \
            T_from_param([0.05, 0.0, 0.04], "T_link_camera")
        guard = MotionGuard(role, self.joint_names, self.kin.limits, self.kin.max_velocity, ["revolute"] * 7,
                            workspace=workspace, max_age=max_age, requires_permission=False,
                            allow_motion=True, frames=frames, clock=clock)
        home = np.asarray(home_q, float)
        super().__init__(role, world=world, frames=frames, clock=clock, guard=guard, home_q=home,
                         T_world_base=np.eye(4) if T_world_base is None else T_world_base, control_dt=control_dt)
        guard.check_joints(home, "home pose")
        self._world_index: dict[str, int] = {}

    def _name(self, urdf_name: str) -> str:
        return self.prefix + urdf_name[len("panda_"):] if urdf_name.startswith("panda_") else self.prefix + urdf_name

    def _resolve(self, link: str) -> str:
        """A frame name from a frame name, a URDF link name or a short name ('hand')."""
        for cand in (link, self.prefix + link, self._frame_of.get(link, "")):
            if cand in self._link_of:
                return cand
        raise ConfigError(f"sim-panda: unknown link {link!r}; links: {', '.join(sorted(self._link_of))}")

    def _load(self) -> int:
        body = self.world.load_urdf(str(self.kin.urdf_path), self.T_world_base, self.prefix.rstrip("_") or "panda")
        self._world_index, _ = body_indices(self.world.client, body)
        return body

    def _static_mounts(self):
        return [(self.camera_link, self.camera_frame, self.T_link_camera)]

    def _world_joint_targets(self, q: np.ndarray) -> Mapping[int, float]:
        m = self.kin.joint_map(q)
        return {self._world_index[n]: v for n, v in m.items()}

    def fk(self, q: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """T_<base>_<link> for every link (frame names) at ``q``; with q None, the current joints, and
        those poses are (re)published in the registry with the current stamp."""
        if q is None:
            q = self.joint_positions()
            if self._opened:
                self._publish(q)
        q = np.asarray(q, float)
        return {self._frame_of[k]: T for k, T in self.kin.fk(q).items()}

    def tool_positions(self, Q: np.ndarray, link: str | None = None) -> np.ndarray:
        urdf_link = self._link_of[self._resolve(link) if link else self.tool_link]
        return np.array([self.kin.link_pose(q, urdf_link)[:3, 3] for q in np.atleast_2d(Q)])

    def _published_poses(self, q: np.ndarray) -> Mapping[str, np.ndarray]:
        poses = self.fk(q)
        poses.pop(self.base_frame, None)
        return poses

    def ik(self, T_base_target: np.ndarray, link: str | None = None) -> np.ndarray:
        """Joints (7) putting ``link`` (default the tool link) at the target; MotionRefused if unreachable."""
        urdf_link = self._link_of[self._resolve(link) if link else self.tool_link]
        return self.kin.ik(T_base_target, urdf_link, q_seed=self.joint_positions(), home=self.home_q)

    def close(self) -> None:
        super().close()
        self.kin.close()


PARAMS: dict[str, type] = {
    "prefix": str, "base_pose": list, "tool_link": str, "camera_link": str, "camera_offset": list,
    "camera_frame": str, "workspace": list, "max_age": float, "home": list, "ik_restarts": int,
    "control_dt": float, "realtime": float, "allow_motion": bool,
}


@takes(PARAMS)
def open_sim_panda(role: str, params: dict, env: DeviceEnv) -> SimPanda:
    """Factory for ``backend = "sim-panda"``.

    Parameters: ``prefix`` (frame-name prefix, default "panda_"), ``base_pose`` (T_world_base: 4x4 or
    [x, y, z(, rx, ry, rz)]), ``tool_link`` (default "hand"), ``camera_link``/``camera_offset``/
    ``camera_frame`` (the wrist-camera mount), ``workspace`` ([[xmin, ymin, zmin], [xmax, ymax, zmax]] m
    in the base frame), ``max_age`` (s), ``home`` (7 joints, rad), ``ik_restarts``, ``control_dt`` (s),
    ``realtime`` (0 = as fast as possible, 1.0 = motions also take their duration in wall time).
    """
    check_params(role, params, PARAMS)
    arm = arm_settings(role, params, default_workspace=WorkspaceBox((-0.9, -0.9, -0.05), (0.9, 0.9, 1.25)), n_home=7)
    robot = SimPanda(
        role, world=env.world(), frames=env.frames, clock=env.clock, prefix=params.get("prefix", "panda_"),
        T_world_base=arm.T_world_base, tool_link=params.get("tool_link", "hand"),
        camera_link=params.get("camera_link", "hand"),
        T_link_camera=T_from_param(params["camera_offset"], f"devices.{role}.camera_offset")
        if "camera_offset" in params else None,
        camera_frame=params.get("camera_frame"), workspace=arm.workspace, max_age=arm.max_age,
        home_q=arm.home or HOME_Q, seed=env.seed, restarts=params.get("ik_restarts", 8),
        control_dt=params.get("control_dt", 0.02))
    robot.realtime = arm.realtime
    return robot


def ik_time(n: int = 50, seed: int = 0, link: str = "panda_hand") -> dict[str, float]:
    """Time Panda IK on ``n`` reachable targets (FK of seeded random joints): for bench/devices.py.

    Returns mean and median ms per solve, the success rate and the worst residual (mm, deg).
    """
    kin = PandaKinematics(seed=seed)
    return time_ik(kin.limits, lambda q: kin.link_pose(q, link), lambda T: kin.ik(T, link), n, seed)
