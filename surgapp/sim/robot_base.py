"""What the simulated robots share: the kinematic motion loop, the safety gate, publishing.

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
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from surgapp.devices.base import Robot
from surgapp.devices.safety import GuardedMotion, MotionGuard, MotionStopped
from surgapp.errors import DeviceError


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
