"""Simulated Franka Panda (pybullet_data ``franka_panda/panda.urdf``) behind the Robot interface.

* Kinematics (:class:`PandaKinematics`, no world needed): forward kinematics from the URDF in numpy,
  IK by pybullet's ``calculateInverseKinematics`` with the joint limits (null-space form), run from
  several seeds (current joints, home, seeded random restarts) with a few refinement passes each on
  a private DIRECT client, so IK never disturbs the shared world; every solution is clipped to the
  limits and verified by FK: a residual above 1 mm / 0.5 deg is a MotionRefused with the numbers.
* The device (:class:`SimPanda`, backend ``sim-panda``): loaded into the session's SimWorld; publishes
  ``T_world_<base>`` (static) and ``T_<base>_<link>`` for every link with the current stamp; a
  wrist-camera mount frame (default ``panda_wrist_camera`` on ``panda_hand``) for a sim camera's
  ``mount``; motions interpolate at the speed limits and advance the world clock.

Link frame names are the URDF link names with ``panda_`` replaced by the ``prefix`` parameter.
"""

from __future__ import annotations

import math
import threading
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from surgapp.devices.factory import DeviceEnv, check_params
from surgapp.devices.safety import MotionGuard, WorkspaceBox
from surgapp.errors import ConfigError, DeviceError, MotionRefused
from surgapp.sim.robot_base import (POS_TOL, ROT_TOL_DEG, SerialPath, SimRobot, T_from_param, UrdfChain, arm_settings,
                                    body_indices, pose_error, projected_lm, time_ik)

ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
#: A comfortable "ready" pose (Franka's own default), inside every limit.
HOME_Q = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)
#: The shoulder (joint 2 axis), 0.333 m above the base; Franka's datasheet reach from it is 0.855 m.
SHOULDER = np.array([0.0, 0.0, 0.333])


def panda_urdf_path() -> Path:
    import pybullet_data

    path = Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"
    if not path.is_file():
        raise DeviceError(f"pybullet_data has no {path}; reinstall pybullet (pip install --force-reinstall pybullet)")
    return path


_SHADOW: dict[str, tuple[int, int]] = {}
#: Guards the shared shadow body: pybullet's IK reads the body's joint state, so one solve at a time.
_SHADOW_LOCK = threading.RLock()


def _shadow_panda(urdf_path: Path) -> tuple[int, int]:
    """(client, body) of the process's one private DIRECT client holding a Panda for pybullet's IK.

    Shared and never disconnected: connecting and disconnecting clients per robot recycles client
    ids, which upsets the SimWorld's pooled (EGL) clients; one idle DIRECT client costs nothing.
    """
    import pybullet as p

    with _SHADOW_LOCK:
        key = str(urdf_path)
        if key not in _SHADOW or not p.isConnected(_SHADOW[key][0]):
            client = p.connect(p.DIRECT)
            _SHADOW[key] = (client, p.loadURDF(key, useFixedBase=True, physicsClientId=client))
        return _SHADOW[key]


class PandaKinematics:
    """FK and IK of the Panda arm in its base frame (``panda_link0``), independent of any world."""

    def __init__(self, *, restarts: int = 8, seed: int = 0, finger_opening: float = 0.02) -> None:
        import pybullet as p

        self.urdf_path = panda_urdf_path()
        self.chain = UrdfChain(self.urdf_path.read_text())
        self.limits = np.array([[self.chain.joint(n).lower, self.chain.joint(n).upper] for n in ARM_JOINTS])
        self.max_velocity = np.array([self.chain.joint(n).velocity for n in ARM_JOINTS])
        self.finger_opening = float(finger_opening)
        self.restarts = int(restarts)
        self._rng = np.random.default_rng(seed)
        self._client, self._body = _shadow_panda(self.urdf_path)
        self._joint_index, self._link_index = body_indices(self._client, self._body)
        self._arm = [self._joint_index[n] for n in ARM_JOINTS]
        # pybullet's IK works on every movable joint (arm + fingers) in index order.
        self._movable = [i for i in range(p.getNumJoints(self._body, physicsClientId=self._client))
                         if p.getJointInfo(self._body, i, physicsClientId=self._client)[2] != p.JOINT_FIXED]
        lim = {self._joint_index[n]: (self.chain.joint(n).lower, self.chain.joint(n).upper)
               for n in ARM_JOINTS + FINGER_JOINTS}
        self._lower = [lim[i][0] for i in self._movable]
        self._upper = [lim[i][1] for i in self._movable]
        self._ranges = [u - l for l, u in zip(self._lower, self._upper)]
        self._paths: dict[str, SerialPath] = {}

    def close(self) -> None:
        """Nothing to release: the shadow client is shared by the process (see ``_shadow_panda``)."""

    @property
    def links(self) -> list[str]:
        return list(self.chain.link_names)

    def joint_map(self, q: Sequence[float]) -> dict[str, float]:
        m = dict(zip(ARM_JOINTS, (float(v) for v in q)))
        m.update({f: self.finger_opening for f in FINGER_JOINTS})
        return m

    def fk(self, q: Sequence[float]) -> dict[str, np.ndarray]:
        """T_link0_link for every URDF link at arm joints q (7)."""
        return self.chain.fk(self.joint_map(q))

    def _full(self, q: np.ndarray) -> list[float]:
        m = self.joint_map(q)
        names = {i: n for n, i in self._joint_index.items()}
        return [m[names[i]] for i in self._movable]

    def _set_shadow(self, q: np.ndarray) -> None:
        import pybullet as p

        for i, v in zip(self._movable, self._full(q)):
            p.resetJointState(self._body, i, v, 0.0, physicsClientId=self._client)

    def ik(self, T_base_target: np.ndarray, link: str = "panda_hand", *, q_seed: Sequence[float] | None = None,
           home: Sequence[float] = HOME_Q) -> np.ndarray:
        """Arm joints (7) putting URDF ``link`` at ``T_base_target``; MotionRefused with the residual if none."""
        import pybullet as p

        T = np.asarray(T_base_target, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise MotionRefused(f"Panda IK: the target must be a finite 4x4 pose, got shape {T.shape}")
        if link not in self._link_index:
            raise MotionRefused(f"Panda IK: unknown link {link!r}; links: {', '.join(self._link_index)}")
        from scipy.spatial.transform import Rotation

        reach, bound = float(np.linalg.norm(T[:3, 3] - SHOULDER)), self.reach_bound(link)
        if reach > bound:
            raise MotionRefused(f"Panda IK: target at ({T[0, 3]:.3f}, {T[1, 3]:.3f}, {T[2, 3]:.3f}) m is "
                                f"{reach:.3f} m from the shoulder, {(reach - bound) * 1000:.0f} mm beyond the "
                                f"farthest {link} can stretch ({bound:.3f} m)")
        pos = T[:3, 3].tolist()
        orn = Rotation.from_matrix(T[:3, :3]).as_quat().tolist()  # x, y, z, w like pybullet
        seeds = [np.asarray(q_seed, float)] if q_seed is not None else []
        seeds.append(np.asarray(home, float))
        seeds += [self._rng.uniform(self.limits[:, 0], self.limits[:, 1]) for _ in range(self.restarts)]
        best, best_err = None, (math.inf, math.inf)
        for seed in seeds:
            seed = np.clip(seed, self.limits[:, 0], self.limits[:, 1])
            with _SHADOW_LOCK:
                self._set_shadow(seed)
                sol = p.calculateInverseKinematics(
                    self._body, self._link_index[link], pos, orn, lowerLimits=self._lower,
                    upperLimits=self._upper, jointRanges=self._ranges, restPoses=self._full(seed),
                    maxNumIterations=100, residualThreshold=1e-6, physicsClientId=self._client)
            for start in (np.array(sol[:7]), seed):  # pybullet's guess first, then the raw seed
                q = self._refine(T, link, start)
                err = pose_error(self.link_pose(q, link), T)
                if err[0] / POS_TOL + err[1] / ROT_TOL_DEG < best_err[0] / POS_TOL + best_err[1] / ROT_TOL_DEG:
                    best, best_err = q, err
                if best_err[0] <= POS_TOL and best_err[1] <= ROT_TOL_DEG:
                    return best
        at_limit = [ARM_JOINTS[i] for i in range(7) if best is not None and
                    min(abs(best[i] - self.limits[i, 0]), abs(best[i] - self.limits[i, 1])) < 1e-3]
        why = f"; joints at their limits in the best attempt: {', '.join(at_limit)}" if at_limit else ""
        raise MotionRefused(f"Panda IK: no solution within the joint limits for {link} at ({pos[0]:.3f}, {pos[1]:.3f}, "
                            f"{pos[2]:.3f}) m: best residual {best_err[0] * 1000:.2f} mm / {best_err[1]:.2f} deg "
                            f"after {len(seeds)} starts (tolerance {POS_TOL * 1000:.0f} mm / {ROT_TOL_DEG} deg){why}")


    def _path(self, link: str) -> SerialPath:
        if link not in self._paths:
            fingers = {f: self.finger_opening for f in FINGER_JOINTS}
            self._paths[link] = SerialPath(self.chain, link, ARM_JOINTS, fingers)
        return self._paths[link]

    def reach_bound(self, link: str) -> float:
        """An upper bound (m) on the distance from the shoulder (joint 2) to ``link``: the sum of the
        link offsets after it (triangle inequality), so a target beyond it is certainly unreachable."""
        steps = [j for j in self.chain.joints if j.name in self.chain.ancestors(link)]
        after = [j for j in steps if j.name not in ("panda_joint1", "panda_joint2")]
        return float(sum(np.linalg.norm(j.origin[:3, 3]) for j in after) + POS_TOL)

    def link_pose(self, q: Sequence[float], link: str = "panda_hand") -> np.ndarray:
        """T_link0_link for one link (faster than ``fk`` when only one is needed)."""
        return self._path(link).fk(np.asarray(q, float))

    def _refine(self, T: np.ndarray, link: str, q0: np.ndarray) -> np.ndarray:
        """Levenberg-Marquardt on the pose residual from q0, projected onto the joint limits."""
        return projected_lm(self._path(link).fk_jacobian, T, q0, self.limits)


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
