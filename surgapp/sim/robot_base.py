"""What the simulated robots share: URDF forward kinematics, the kinematic motion loop, publishing.

A simulated robot is *kinematic*: a motion is a straight joint-space interpolation at the speed
limit; every control tick advances the world clock (``world.step``), sets the joint states in the
shared pybullet world and publishes the link poses in the registry with the current stamp.  All
safety checks (joint limits, workspace box along the whole path, timeout, pose age) run first, in
:class:`surgapp.devices.safety.MotionGuard`, so a refused motion never starts.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from surgapp.devices.base import Robot
from surgapp.devices.safety import GuardedMotion, MotionGuard, MotionStopped, WorkspaceBox
from surgapp.errors import DeviceError
from surgapp.geometry import rotation_error_deg, translation_error


# --- small rigid-transform helpers (kept local: used in tight IK loops) -------------------------

def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF rpy: fixed-axis X (roll), then Y (pitch), then Z (yaw): R = Rz Ry Rx."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix about a unit axis (Rodrigues)."""
    x, y, z = axis
    c, s = math.cos(angle), math.sin(angle)
    C = 1.0 - c
    return np.array([[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                     [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                     [z * x * C - y * s, z * y * C + x * s, c + z * z * C]])


def pose_error(T: np.ndarray, T_target: np.ndarray) -> tuple[float, float]:
    """(position error in m, rotation error in deg) between two poses (a target that is not a rigid
    transform is a FrameError naming it)."""
    return translation_error(T, T_target), rotation_error_deg(T, T_target)


#: IK acceptance: the verified residual must be within these (spec: 1 mm / 0.5 deg).
POS_TOL, ROT_TOL_DEG = 1e-3, 0.5
#: Residual weight of rotation (m per rad) so 1 mm and 0.5 deg count the same.
ROT_WEIGHT = POS_TOL / math.radians(ROT_TOL_DEG)


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vector of R (axis * angle, rad)."""
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.acos(cos)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-8:
        return w / 2.0
    if math.pi - angle < 1e-6:  # near pi the antisymmetric part vanishes: use scipy's robust path
        from scipy.spatial.transform import Rotation
        return Rotation.from_matrix(R).as_rotvec()
    return w * (angle / (2.0 * math.sin(angle)))


def projected_lm(fk_jacobian: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], T: np.ndarray,
                 q0: np.ndarray, limits: np.ndarray, *, iterations: int = 100) -> np.ndarray:
    """Damped least squares on [position error (m), ROT_WEIGHT x rotation vector] with clipping to limits.

    ``fk_jacobian(q)`` returns (T_base_link, 6 x n geometric Jacobian [linear; angular]).  For the
    Panda, pybullet's null-space IK alone met 1 mm / 0.5 deg on under 15 % of random targets here, so
    it is only the first guess and this does the work.  Hand-written because scipy's bounded
    ``least_squares`` spent ~0.6 ms of wrapper overhead per Jacobian call here, 10x the kinematics.
    """
    lo, hi = limits[:, 0], limits[:, 1]
    R_t_T = T[:3, :3].T

    def evaluate(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        F, J = fk_jacobian(q)
        r = np.concatenate([F[:3, 3] - T[:3, 3], ROT_WEIGHT * log_so3(R_t_T @ F[:3, :3])])
        return r, np.vstack([J[:3], ROT_WEIGHT * (R_t_T @ J[3:])])

    q = np.clip(np.asarray(q0, float), lo, hi)
    r, J = evaluate(q)
    cost, lam = float(r @ r), 1e-4
    eye = np.eye(q.size)
    stalled = 0
    for _ in range(iterations):
        if cost < (0.01 * POS_TOL) ** 2 or stalled >= 4:  # converged, or stuck in a local minimum
            break
        A = J.T @ J
        step = -np.linalg.solve(A + lam * (np.diag(np.diag(A)) + 1e-9 * eye), J.T @ r)
        q_new = np.clip(q + step, lo, hi)
        r_new, J_new = evaluate(q_new)
        cost_new = float(r_new @ r_new)
        if cost_new < cost:
            stalled = stalled + 1 if cost - cost_new < 1e-3 * cost else 0
            q, r, J, cost, lam = q_new, r_new, J_new, cost_new, max(lam / 3.0, 1e-9)
        else:
            lam *= 5.0
            if lam > 1e6:
                break
    return q


def T_from_param(value: Any, what: str) -> np.ndarray:
    """A 4x4 from a session value: a 4x4 nested list, or [x, y, z] / [x, y, z, rx, ry, rz] (m, rotation vector rad)."""
    from scipy.spatial.transform import Rotation

    from surgapp.errors import ConfigError

    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{what}: every value must be a finite number, got {value!r}")
    if arr.shape == (4, 4):
        R = arr[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0 or np.any(arr[3] != [0, 0, 0, 1]):
            raise ConfigError(f"{what}: a 4x4 pose needs a rotation matrix in its upper-left 3x3 and a last row "
                              f"of [0, 0, 0, 1], got {value!r}")
        return arr.copy()
    if arr.shape in ((3,), (6,)):
        T = np.eye(4)
        T[:3, 3] = arr[:3]
        if arr.size == 6:
            T[:3, :3] = Rotation.from_rotvec(arr[3:]).as_matrix()
        return T
    raise ConfigError(f"{what}: expected a 4x4 matrix, [x, y, z] or [x, y, z, rx, ry, rz] (metres, rotation vector "
                      f"in radians), got {value!r}")


@dataclass(frozen=True)
class ArmSettings:
    """What every robot backend (simulated or real) reads from its ``[devices.<role>]`` table alike."""

    workspace: WorkspaceBox
    max_age: float
    allow_motion: bool  # the table's ``allow_motion`` or the session's top-level switch
    T_world_base: np.ndarray | None  # ``base_pose``; None when not given
    home: tuple[float, ...] | None  # ``home``; None when not given
    realtime: float  # sim pacing: 0 = as fast as possible, r > 0 = r x real time


def arm_settings(role: str, params: Mapping[str, Any], *, default_workspace: WorkspaceBox, n_home: int,
                 env_allow_motion: bool = False) -> ArmSettings:
    """The shared robot parameters checked once: ``workspace``, ``max_age``, ``allow_motion``, ``base_pose``,
    ``home`` (``n_home`` values) and ``realtime``; ConfigError naming the parameter and the fix."""
    from surgapp.errors import ConfigError

    home = params.get("home")
    if home is not None and (len(home) != n_home or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in home)):
        raise ConfigError(f"devices.{role}.home: expected {n_home} joint values (rad, or m for a prismatic "
                          f"joint), got {home!r}")
    max_age = float(params.get("max_age", 0.5))
    if not max_age > 0:
        raise ConfigError(f"devices.{role}.max_age: the oldest pose (s) a motion may be computed from must be "
                          f"positive, got {max_age}")
    realtime = float(params.get("realtime", 0.0))
    if realtime < 0:
        raise ConfigError(f"devices.{role}.realtime: 0 (as fast as possible) or a positive speed-up factor "
                          f"(1.0 = real time), got {realtime}")
    return ArmSettings(
        workspace=WorkspaceBox.from_param(params["workspace"], role) if "workspace" in params else default_workspace,
        max_age=max_age, allow_motion=bool(params.get("allow_motion", False) or env_allow_motion),
        T_world_base=T_from_param(params["base_pose"], f"devices.{role}.base_pose") if "base_pose" in params else None,
        home=None if home is None else tuple(float(v) for v in home), realtime=realtime)


def time_ik(limits: np.ndarray, fk: Callable[[np.ndarray], np.ndarray], ik: Callable[[np.ndarray], np.ndarray],
            n: int = 50, seed: int = 0) -> dict[str, float]:
    """Time ``ik`` on ``n`` reachable targets (``fk`` of seeded random joints within ``limits``): for bench/.

    Returns mean and median ms per solve, the success rate and the worst verified residual (mm, deg).
    """
    from surgapp.errors import MotionRefused

    rng = np.random.default_rng(seed)
    times, worst_mm, worst_deg, ok = [], 0.0, 0.0, 0
    for _ in range(n):
        T = fk(rng.uniform(limits[:, 0], limits[:, 1]))
        t0 = time.perf_counter()
        try:
            q = ik(T)
            ok += 1
            mm, deg = pose_error(fk(q), T)
            worst_mm, worst_deg = max(worst_mm, mm * 1000), max(worst_deg, deg)
        except MotionRefused:
            pass
        times.append(time.perf_counter() - t0)
    return {"mean_ms": 1000 * float(np.mean(times)), "median_ms": 1000 * float(np.median(times)),
            "success": ok / max(n, 1), "worst_mm": worst_mm, "worst_deg": worst_deg, "n": n}


# --- URDF chain forward kinematics ----------------------------------------------------------------

@dataclass(frozen=True)
class UrdfJoint:
    name: str
    kind: str  # revolute | continuous | prismatic | fixed
    parent: str
    child: str
    origin: np.ndarray  # 4x4 T_parent_jointframe
    axis: np.ndarray  # unit, in the joint frame
    lower: float
    upper: float
    velocity: float


class UrdfChain:
    """Forward kinematics of a URDF tree in numpy: T_root_link for every link.

    Hand-written (about 50 lines) because pytransform3d's UrdfTransformManager took ~1.2 ms per
    lookup here and IK verification needs FK in microseconds; pybullet is the independent check.
    """

    def __init__(self, urdf_text: str) -> None:
        root = ET.fromstring(urdf_text)
        links = [ln.get("name") for ln in root.findall("link")]
        self.joints: list[UrdfJoint] = []
        for j in root.findall("joint"):
            o = j.find("origin")
            xyz = [float(v) for v in (o.get("xyz", "0 0 0") if o is not None else "0 0 0").split()]
            rpy = [float(v) for v in (o.get("rpy", "0 0 0") if o is not None else "0 0 0").split()]
            T = np.eye(4)
            T[:3, :3] = rpy_matrix(*rpy)
            T[:3, 3] = xyz
            ax = j.find("axis")
            axis = np.array([float(v) for v in (ax.get("xyz") if ax is not None else "1 0 0").split()])
            if np.linalg.norm(axis) > 0:
                axis = axis / np.linalg.norm(axis)
            lim = j.find("limit")
            get = (lambda k, d: float(lim.get(k, d))) if lim is not None else (lambda k, d: float(d))
            self.joints.append(UrdfJoint(j.get("name"), j.get("type"), j.find("parent").get("link"),
                                         j.find("child").get("link"), T, axis,
                                         get("lower", "0"), get("upper", "0"), get("velocity", "0")))
        children = {j.child for j in self.joints}
        roots = [ln for ln in links if ln not in children]
        if len(roots) != 1:
            raise DeviceError(f"URDF must have exactly one root link, found {roots}")
        self.root = roots[0]
        self._order = self._topological(self.root)
        self.movable = [j.name for j in self._order if j.kind != "fixed"]
        self.link_names = [self.root] + [j.child for j in self._order]
        self._by_name = {j.name: j for j in self.joints}

    def _topological(self, root: str) -> list[UrdfJoint]:
        by_parent: dict[str, list[UrdfJoint]] = {}
        for j in self.joints:
            by_parent.setdefault(j.parent, []).append(j)
        order, stack = [], [root]
        while stack:
            link = stack.pop()
            for j in by_parent.get(link, []):
                order.append(j)
                stack.append(j.child)
        return order

    def joint(self, name: str) -> UrdfJoint:
        return self._by_name[name]

    def ancestors(self, link: str) -> set[str]:
        """Names of the joints between the root and ``link``."""
        parent_joint = {j.child: j for j in self.joints}
        out = set()
        while link in parent_joint:
            out.add(parent_joint[link].name)
            link = parent_joint[link].parent
        return out

    def fk(self, q: Mapping[str, float]) -> dict[str, np.ndarray]:
        """T_root_link for every link; joints missing from ``q`` are at 0."""
        return self.fk_axes(q)[0]

    def fk_axes(self, q: Mapping[str, float]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """FK plus, per movable joint, its frame T_root_jointframe (the axis before the joint's motion)."""
        out = {self.root: np.eye(4)}
        frames: dict[str, np.ndarray] = {}
        for j in self._order:
            T = out[j.parent] @ j.origin
            frames[j.name] = T
            v = float(q.get(j.name, 0.0))
            if j.kind in ("revolute", "continuous") and v != 0.0:
                M = np.eye(4)
                M[:3, :3] = axis_angle(j.axis, v)
                T = T @ M
            elif j.kind == "prismatic" and v != 0.0:
                M = np.eye(4)
                M[:3, 3] = j.axis * v
                T = T @ M
            out[j.child] = T
        return out, frames

    def jacobian(self, q: Mapping[str, float], link: str, joints: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """(T_root_link, 6 x len(joints) geometric Jacobian [linear; angular] in the root frame)."""
        poses, frames = self.fk_axes(q)
        T = poses[link]
        J = np.zeros((6, len(joints)))
        upstream = self.ancestors(link)
        for c, name in enumerate(joints):
            j = self.joint(name)
            if name not in upstream:
                continue
            F = frames[name]
            axis = F[:3, :3] @ j.axis
            if j.kind == "prismatic":
                J[:3, c] = axis
            elif j.kind in ("revolute", "continuous"):
                J[:3, c] = np.cross(axis, T[:3, 3] - F[:3, 3])
                J[3:, c] = axis
        return T, J


class SerialPath:
    """The joints from the root to one link, compiled for fast FK and Jacobians of that link only.

    ``variables`` names the joints that are unknowns (their column order in q); other movable joints
    on the path are held at the values in ``fixed``.
    """

    def __init__(self, chain: UrdfChain, link: str, variables: Sequence[str], fixed: Mapping[str, float] | None = None):
        parent_joint = {j.child: j for j in chain.joints}
        steps, cur = [], link
        while cur in parent_joint:
            steps.append(parent_joint[cur])
            cur = parent_joint[cur].parent
        steps.reverse()
        index = {n: i for i, n in enumerate(variables)}
        fixed = dict(fixed or {})
        self.n = len(variables)
        # Each step: (origin, axis, kind, column or -1, fixed value)
        self._steps = [(j.origin, j.axis, j.kind, index.get(j.name, -1), float(fixed.get(j.name, 0.0)))
                       for j in steps]

    def _motion(self, axis: np.ndarray, kind: str, v: float) -> np.ndarray | None:
        if v == 0.0 or kind == "fixed":
            return None
        M = np.eye(4)
        if kind == "prismatic":
            M[:3, 3] = axis * v
        else:
            M[:3, :3] = axis_angle(axis, v)
        return M

    def fk(self, q: Sequence[float]) -> np.ndarray:
        T = np.eye(4)
        for origin, axis, kind, col, value in self._steps:
            T = T @ origin
            M = self._motion(axis, kind, q[col] if col >= 0 else value)
            if M is not None:
                T = T @ M
        return T

    def fk_jacobian(self, q: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """(T_root_link, 6 x n geometric Jacobian [linear; angular] in the root frame)."""
        T = np.eye(4)
        axes = []
        for origin, axis, kind, col, value in self._steps:
            T = T @ origin
            if col >= 0:
                axes.append((col, kind, T[:3, :3] @ axis, T[:3, 3].copy()))
            M = self._motion(axis, kind, q[col] if col >= 0 else value)
            if M is not None:
                T = T @ M
        J = np.zeros((6, self.n))
        if axes:
            cols = np.array([c for c, _, _, _ in axes])
            A = np.array([a for _, _, a, _ in axes])
            O = np.array([o for _, _, _, o in axes])
            revolute = np.array([k != "prismatic" for _, k, _, _ in axes])
            lever = T[:3, 3] - O
            linear = np.where(revolute[:, None], np.cross(A, lever), A)  # one vectorised cross product
            J[:3, cols] = linear.T
            J[3:, cols] = (A * revolute[:, None]).T
        return T, J


# --- the shared device logic --------------------------------------------------------------------

def body_indices(client: int, body: int) -> tuple[dict[str, int], dict[str, int]]:
    """pybullet's (joint name -> joint index, child link name -> link index) for a body."""
    import pybullet as p

    joints, links = {}, {}
    for i in range(p.getNumJoints(body, physicsClientId=client)):
        info = p.getJointInfo(body, i, physicsClientId=client)
        joints[info[1].decode()] = i
        links[info[12].decode()] = i
    return joints, links


class SimRobot(GuardedMotion, Robot):
    """Base of the simulated arms: the kinematic motion loop, safety gate and registry publishing.

    Subclasses set ``joint_names``, ``joint_limits``, ``tool_link``, ``base_frame`` and implement
    :meth:`_world_joint_targets` (pybullet joint index -> value for joints q), :meth:`fk` and
    :meth:`_published_poses` (frame -> T_base_frame to publish at q).
    """

    def __init__(self, role: str, *, world: Any, frames: Any, clock: Callable[[], float], guard: MotionGuard,
                 home_q: Sequence[float], T_world_base: np.ndarray, control_dt: float = 0.02) -> None:
        super().__init__(role)
        self.world = world
        self.frames = frames
        self.clock = clock
        self.guard = guard
        self.home_q = np.asarray(home_q, dtype=float)
        self.T_world_base = np.asarray(T_world_base, dtype=float)
        self.control_dt = float(control_dt)
        #: 0: motions run as fast as the host can (sim time still advances by the motion time);
        #: r > 0: each control tick also sleeps dt / r of wall time (1.0 = watch it move at real speed).
        self.realtime = 0.0
        self._q = self.home_q.copy()
        self._stop = threading.Event()
        self._lock = threading.RLock()
        self.body: int | None = None
        self._opened = False

    # --- subclass hooks -------------------------------------------------------------------------
    def _load(self) -> int:
        raise NotImplementedError

    def _world_joint_targets(self, q: np.ndarray) -> Mapping[int, float]:
        raise NotImplementedError

    def _published_poses(self, q: np.ndarray) -> Mapping[str, np.ndarray]:
        raise NotImplementedError

    def _static_mounts(self) -> Iterable[tuple[str, str, np.ndarray]]:
        """(parent, child, T_parent_child) mount frames published once, static."""
        return ()

    def tool_positions(self, Q: np.ndarray, link: str | None = None) -> np.ndarray:
        """Tool (or ``link``) origins in the base frame for joint samples Q (k, n) — for the workspace check."""
        name = link or self.tool_link
        return np.array([self.fk(q)[name][:3, 3] for q in np.atleast_2d(Q)])

    # --- lifecycle ----------------------------------------------------------------------------------
    def open(self) -> "SimRobot":
        with self._lock:
            if not self._opened:
                if self.body is None:  # the world keeps the body across close/open
                    self.body = self._load()
                    self._publish_base()
                self._opened = True
                for parent, child, T in self._static_mounts():
                    self.frames.set(parent, child, T, static=True, source=self.role)
                self._apply(self._q)
                self._publish(self._q)
        return self

    def _publish_base(self) -> None:
        """Hang the base frame under the world body's frame (static), so ``T_world_<base>`` follows the
        body and the registry path from any link to ``world`` passes through the body (the tracker's
        occlusion test uses that to ignore a tool's own robot).  Without a body frame: under ``world``.
        """
        name = self.world.body_name(self.body) if hasattr(self.world, "body_name") else None
        if name and hasattr(self.world, "body_pose"):
            # the world body's frame is the URDF root-link origin, loaded at T_world_base: the base itself
            self.frames.set(name, self.base_frame, np.eye(4), static=True, source=self.role)
            if hasattr(self.world, "publish"):
                self.world.publish()
        else:
            self.frames.set("world", self.base_frame, self.T_world_base, static=True, source=self.role)

    def close(self) -> None:
        self._opened = False

    def _require_open(self) -> None:
        if not self._opened:
            raise DeviceError(f"robot {self.role!r} is not open; use it as a context manager or call open() first")

    # --- state ------------------------------------------------------------------------------------
    def joint_positions(self) -> np.ndarray:
        return self._q.copy()  # lock-free: _q is replaced whole, never mutated in place

    def _apply(self, q: np.ndarray) -> None:
        """Set the joints in the shared world and hold them there against gravity."""
        import pybullet as p

        client = self.world.client
        targets = self._world_joint_targets(q)
        # pybullet clients are not thread-safe: share the world's lock when it has one
        with getattr(self.world, "_lock", None) or contextlib.nullcontext():
            for index, value in targets.items():
                p.resetJointState(self.body, index, float(value), 0.0, physicsClientId=client)
            p.setJointMotorControlArray(self.body, list(targets), p.POSITION_CONTROL,
                                        targetPositions=[float(v) for v in targets.values()],
                                        forces=[1e4] * len(targets), physicsClientId=client)

    def _publish(self, q: np.ndarray) -> float:
        stamp = float(self.clock())
        edges = [(self.base_frame, child, T) for child, T in self._published_poses(q).items()]
        self.frames.set_many(edges, stamp=stamp, source=self.role)  # readers see one consistent arm state
        return stamp

    def publish(self) -> float:
        """Publish the current link poses again with the current stamp (e.g. after the clock moved)."""
        self._require_open()
        with self._lock:
            return self._publish(self._q)

    # --- motion -------------------------------------------------------------------------------------
    def move_joints(self, q: np.ndarray, *, speed: float = 0.5, timeout: float = 30.0,
                    depends_on: Iterable[Any] = (), stamp: float | None = None) -> None:
        """Move to ``q`` (all joints), blocking; every check runs before the first step.

        ``depends_on``/``stamp``: the registry lookups or measurement time the target was computed
        from; refused (StalePoseRefused) when older than the guard's ``max_age``.
        """
        self._require_open()
        q = np.asarray(q, dtype=float).reshape(-1)
        with self._lock:
            self.guard.check_fresh(depends_on, stamp)
            q0 = self._q.copy()
            duration = self.guard.check_motion(q0, q, speed=speed, timeout=timeout,
                                               path_points=lambda Q: self.tool_positions(Q))
            self._stop.clear()
            steps = max(1, int(math.ceil(duration / self.control_dt)))
            for k in range(1, steps + 1):
                if self._stop.is_set():
                    raise MotionStopped(f"robot {self.role!r}: stopped at {self._q.round(4).tolist()} after "
                                        f"{k - 1}/{steps} steps on the way to {q.round(4).tolist()}")
                qk = q if k == steps else q0 + (k / steps) * (q - q0)
                if duration > 0:
                    self.world.step(duration / steps)
                    if self.realtime > 0:
                        time.sleep(duration / steps / self.realtime)
                self._q = qk.copy()
                self._apply(qk)
                self._publish(qk)

    def home(self, *, speed: float = 0.5, timeout: float = 30.0) -> None:
        self.move_joints(self.home_q, speed=speed, timeout=timeout)

    def stop(self) -> None:
        """Interrupt a motion in progress (from another thread or a callback); it raises MotionStopped."""
        self._stop.set()
