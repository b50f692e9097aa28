"""Franka Panda kinematics in its base frame (``panda_link0``) from pybullet_data's ``panda.urdf``, used alike
by the simulated arm (``sim-panda``) and the real Franka adapter.

Forward kinematics from the URDF in numpy (:class:`surgapp.kinematics.fk.UrdfChain`); IK by pybullet's
``calculateInverseKinematics`` with the joint limits (null-space form), run from several seeds (current
joints, home, seeded random restarts) on a private DIRECT client so IK never disturbs a shared world,
each refined by projected Levenberg-Marquardt and verified by FK: a residual above 1 mm / 0.5 deg is a
MotionRefused with the numbers.
"""

from __future__ import annotations

import math
import threading
from pathlib import Path
from typing import Sequence

import numpy as np

from surgapp.errors import DeviceError, MotionRefused
from surgapp.kinematics.fk import SerialPath, UrdfChain, body_indices
from surgapp.kinematics.ik import POS_TOL, ROT_TOL_DEG, pose_error, projected_lm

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
