"""Motion safety shared by every robot backend, simulated and real.

A :class:`MotionGuard` is consulted before a robot moves.  It refuses (``MotionRefused``, saying
exactly why and how to fix it) when

* the backend drives real hardware and the session did not set ``allow_motion = true``;
* a target joint lies outside its limits (names the joint and by how much);
* the tool would leave the workspace box anywhere along the path (names the distance);
* the motion would take longer than the caller's timeout at the requested speed;
* the poses the target was computed from are older than ``max_age`` (registry edges or a stamp).

Every check runs before the first joint command, so a refused motion never starts: there is no
partial move.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from surgapp.errors import ConfigError, DeviceError, MotionRefused


class StalePoseRefused(MotionRefused):
    """A motion was computed from registry poses (or a stamp) older than the guard's ``max_age``."""


class MotionStopped(DeviceError):
    """``stop()`` interrupted a motion; the robot holds where it stopped (reported, never silent)."""


@dataclass(frozen=True)
class WorkspaceBox:
    """An axis-aligned box (m) in the robot's base frame that the tool must stay inside."""

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]

    def __post_init__(self) -> None:
        if len(self.lower) != 3 or len(self.upper) != 3 or not all(a < b for a, b in zip(self.lower, self.upper)):
            raise ConfigError(f"workspace box: need lower < upper on x, y and z (metres), "
                              f"got {self.lower} .. {self.upper}")

    @classmethod
    def from_param(cls, value: Any, role: str) -> "WorkspaceBox":
        """From a session value ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]`` in metres."""
        try:
            lo, hi = (tuple(float(v) for v in row) for row in value)
        except (TypeError, ValueError):
            raise ConfigError(f"devices.{role}.workspace: expected [[xmin, ymin, zmin], [xmax, ymax, zmax]] "
                              f"in metres, got {value!r}") from None
        return cls(lo, hi)  # type: ignore[arg-type]

    def distance_outside(self, p: np.ndarray) -> float:
        """0 inside, else the Euclidean distance (m) from ``p`` to the box."""
        p = np.asarray(p, dtype=float)
        excess = np.maximum(np.asarray(self.lower) - p, 0.0) + np.maximum(p - np.asarray(self.upper), 0.0)
        return float(np.linalg.norm(excess))

    def describe(self) -> str:
        return ", ".join(f"{ax} [{lo:.3f}, {hi:.3f}]" for ax, lo, hi in zip("xyz", self.lower, self.upper))


def _fmt_joint(value: float, kind: str) -> str:
    return f"{value * 1000:.1f} mm" if kind == "prismatic" else f"{math.degrees(value):.2f} deg"


@dataclass
class MotionGuard:
    """The checks every motion command passes through (see the module docstring).

    ``kinds`` gives "revolute"/"prismatic" per joint (for messages in deg or mm).  ``requires_permission``
    is True for real hardware: such a guard refuses every motion unless ``allow_motion`` is set.
    ``frames`` and ``clock`` are the session registry and clock (for the age checks).
    """

    role: str
    joint_names: Sequence[str]
    limits: np.ndarray  # (n, 2)
    max_velocity: np.ndarray  # (n,), rad/s or m/s at speed = 1
    kinds: Sequence[str]
    workspace: WorkspaceBox | None = None
    max_age: float | None = 0.5
    allow_motion: bool = False
    requires_permission: bool = True
    frames: Any = None
    clock: Callable[[], float] | None = None
    tolerance: float = 1e-9
    _names: list[str] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.limits = np.asarray(self.limits, dtype=float).reshape(-1, 2)
        self.max_velocity = np.asarray(self.max_velocity, dtype=float).reshape(-1)
        self._names = list(self.joint_names)
        n = len(self._names)
        if self.limits.shape[0] != n or self.max_velocity.size != n or len(self.kinds) != n:
            raise ValueError(f"MotionGuard for {self.role}: joint names, limits, speeds and kinds differ in length")

    # --- individual checks -----------------------------------------------------------------------

    def check_allowed(self) -> None:
        """Refuse every motion of real hardware unless the session allowed it."""
        if self.requires_permission and not self.allow_motion:
            raise MotionRefused(f"robot {self.role!r}: motion is not allowed in this session; the arm is real "
                                f"hardware, so set `allow_motion = true` in [devices.{self.role}] once the "
                                f"workspace is clear")

    def check_joints(self, q: np.ndarray, what: str = "target") -> None:
        """Every joint of ``q`` within its limits; the message names each violation and its size."""
        q = np.asarray(q, dtype=float).reshape(-1)
        if q.size != len(self._names):
            raise MotionRefused(f"robot {self.role!r}: {what} has {q.size} joint values, the arm has "
                                f"{len(self._names)} ({', '.join(self._names)})")
        if not np.all(np.isfinite(q)):
            raise MotionRefused(f"robot {self.role!r}: {what} joint values are not finite: {q.tolist()}")
        problems = []
        for name, kind, (lo, hi), v in zip(self._names, self.kinds, self.limits, q):
            if v < lo - self.tolerance or v > hi + self.tolerance:
                over = lo - v if v < lo else v - hi
                problems.append(f"joint {name} = {_fmt_joint(v, kind)} is {_fmt_joint(over, kind)} beyond its "
                                f"limit [{_fmt_joint(lo, kind)}, {_fmt_joint(hi, kind)}]")
        if problems:
            raise MotionRefused(f"robot {self.role!r}: {what} outside the joint limits: " + "; ".join(problems))

    def check_workspace(self, points: np.ndarray, what: str = "tool") -> None:
        """Every point (N, 3) in the base frame inside the workspace box (no box: no check)."""
        if self.workspace is None:
            return
        points = np.atleast_2d(np.asarray(points, dtype=float))
        dist = np.array([self.workspace.distance_outside(p) for p in points])
        worst = int(np.argmax(dist))
        if dist[worst] > 1e-9:
            p = np.round(points[worst], 4) + 0.0  # no '-0.0000' in messages
            where = "the target" if worst == len(points) - 1 else f"path sample {worst + 1}/{len(points)}"
            raise MotionRefused(f"robot {self.role!r}: the {what} would leave the workspace box at {where}: "
                                f"({p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f}) m is {dist[worst] * 1000:.1f} mm outside "
                                f"{self.workspace.describe()} (base frame); move the target inside or widen "
                                f"[devices.{self.role}].workspace")

    def check_speed(self, speed: float) -> None:
        if not (isinstance(speed, (int, float)) and 0.0 < speed <= 1.0):
            raise MotionRefused(f"robot {self.role!r}: speed must be a fraction in (0, 1] of the joint speed "
                                f"limits, got {speed!r}")

    def motion_time(self, q_from: np.ndarray, q_to: np.ndarray, speed: float) -> float:
        """Seconds a synchronous joint move takes when the slowest joint runs at ``speed`` x its limit."""
        dq = np.abs(np.asarray(q_to, float) - np.asarray(q_from, float))
        return float(np.max(dq / (speed * self.max_velocity))) if dq.size else 0.0

    def check_timeout(self, duration: float, timeout: float) -> None:
        if duration > timeout:
            raise MotionRefused(f"robot {self.role!r}: the motion takes {duration:.2f} s at the requested speed, "
                                f"longer than the timeout of {timeout:.2f} s; raise the speed or the timeout")

    def check_fresh(self, depends_on: Iterable[Any] = (), stamp: float | None = None) -> None:
        """Refuse when the poses a target was computed from are older than ``max_age``.

        ``depends_on`` holds registry lookups ``(target, source)`` (every non-static edge on the path
        must be fresh; the registry's own ``max_age`` check does it) or EdgeInfo-like objects with
        ``stamp``/``static``/``parent``/``child``; ``stamp`` is a single time the inputs were measured.
        """
        if self.max_age is None:
            return
        now = self.clock() if self.clock is not None else None
        if stamp is not None:
            self._check_age(now, float(stamp), "the target's input stamp")
        for dep in depends_on:
            if isinstance(dep, (tuple, list)) and len(dep) == 2:
                self._check_lookup(str(dep[0]), str(dep[1]))
            elif hasattr(dep, "stamp"):
                if not getattr(dep, "static", False):
                    what = f"edge {getattr(dep, 'parent', '?')} -> {getattr(dep, 'child', '?')}"
                    self._check_age(now, float(dep.stamp), what)
            else:
                raise TypeError(f"depends_on entries are (target, source) pairs or registry EdgeInfo, got {dep!r}")

    def _check_age(self, now: float | None, stamp: float, what: str) -> None:
        if now is None:
            raise ConfigError(f"robot {self.role!r}: cannot check pose ages without the session clock")
        age = now - stamp
        if age > self.max_age:  # type: ignore[operator]
            raise StalePoseRefused(f"robot {self.role!r}: refusing to move: {what} is {age:.3f} s old, older than "
                                   f"max_age = {self.max_age:.3f} s; re-measure the target (or raise "
                                   f"[devices.{self.role}].max_age)")

    def _check_lookup(self, target: str, source: str) -> None:
        if self.frames is None:
            raise ConfigError(f"robot {self.role!r}: cannot check the age of {target} <- {source} without a registry")
        from surgapp.frames import FrameError

        try:
            self.frames.lookup(target, source, max_age=self.max_age)
        except FrameError as err:
            kind = type(err).__name__
            cls = StalePoseRefused if "Stale" in kind or "Extrapolation" in kind else MotionRefused
            raise cls(f"robot {self.role!r}: refusing to move: the target depends on {target} <- {source}, "
                      f"which fails the max_age = {self.max_age:.3f} s check ({kind}: {err})") from err

    # --- the whole gate ----------------------------------------------------------------------------

    def check_motion(self, q_from: np.ndarray, q_to: np.ndarray, *, speed: float, timeout: float,
                     path_points: Callable[[np.ndarray], np.ndarray] | None = None,
                     samples: int = 25) -> float:
        """All checks for a joint move from ``q_from`` to ``q_to``; returns the motion time (s).

        ``path_points(Q)`` maps joint samples (k, n) to tool positions (k, 3) in the base frame: the
        straight joint-space path is sampled so the tool cannot cut through a corner of the box.
        """
        self.check_allowed()
        self.check_speed(speed)
        self.check_joints(q_to)
        duration = self.motion_time(q_from, q_to, speed)
        self.check_timeout(duration, timeout)
        if path_points is not None and self.workspace is not None:
            alphas = np.linspace(0.0, 1.0, max(2, samples))[1:]
            q0, q1 = np.asarray(q_from, float), np.asarray(q_to, float)
            Q = q0[None, :] + alphas[:, None] * (q1 - q0)[None, :]
            self.check_workspace(path_points(Q))
        return duration


class GuardedMotion:
    """Pose-level motions every robot backend shares, on top of its ``ik`` and ``move_joints``.

    Mixed into the sim and real robots; needs ``guard``, ``frames``, ``base_frame``, ``tool_link``,
    ``ik``, ``move_joints``, ``tool_positions``, ``publish`` and ``_require_open``.
    """

    guard: MotionGuard
    frames: Any
    base_frame: str
    tool_link: str

    def move_to_pose(self, T_base_target: np.ndarray, *, link: str | None = None, speed: float = 0.5,
                     timeout: float = 30.0, depends_on: Iterable[Any] = (), stamp: float | None = None) -> np.ndarray:
        """IK then move_joints; the age check runs before IK.  Returns the joints reached."""
        self._require_open()  # type: ignore[attr-defined]
        depends_on = list(depends_on)
        if depends_on:
            self.publish()  # type: ignore[attr-defined]  # our own link poses are known now, never stale
        self.guard.check_fresh(depends_on, stamp)
        q = self.ik(T_base_target, link)
        self.move_joints(q, speed=speed, timeout=timeout, depends_on=depends_on, stamp=stamp)
        return q

    def move_to_frame(self, target_frame: str, *, link: str | None = None, T_target_tool: np.ndarray | None = None,
                      speed: float = 0.5, timeout: float = 30.0) -> np.ndarray:
        """Put ``link`` at a registry frame (times ``T_target_tool``), refusing stale poses of it.

        The arm's own link poses are republished first: a target seen by a camera on the wrist hangs
        under the arm's links, which are known now even when the arm has not moved for a while.
        """
        self._require_open()  # type: ignore[attr-defined]
        self.publish()  # type: ignore[attr-defined]
        self.guard.check_fresh([(self.base_frame, target_frame)])
        T = self.frames.lookup(self.base_frame, target_frame)
        if T_target_tool is not None:
            T = T @ np.asarray(T_target_tool, dtype=float)
        return self.move_to_pose(T, link=link, speed=speed, timeout=timeout,
                                 depends_on=[(self.base_frame, target_frame)])

    def reachable(self, T_base_target: np.ndarray, link: str | None = None) -> bool:
        """IK succeeds within limits and the target lies in the workspace box."""
        try:
            q = self.ik(T_base_target, link)
            self.guard.check_joints(q)
            self.guard.check_workspace(self.tool_positions(q[None, :], link))
            return True
        except MotionRefused:
            return False

