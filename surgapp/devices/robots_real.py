"""Real robot adapters behind the Robot interface (optional extras; nothing here is needed for sim).

* ``open_dvrk_psm`` (backend ``dvrk``): a da Vinci PSM through the dVRK's CRTK Python client over
  ROS 2 (``crtk`` + ``dvrk`` from the dVRK ROS 2 workspace; they are not on PyPI — the PyPI package
  named ``crtk`` is an unrelated tool and is detected as such).
* ``open_franka`` (backend ``franka``): a Franka Panda / FR3 through franky (PyPI ``franky-control``,
  imported as ``franky``; maintained, wraps libfranka).

Both use our own kinematics for what the safety gate needs (the dVRK PSM DH table, the Panda URDF),
so every command passes the same :class:`MotionGuard` as the simulation — plus the real-hardware
rule: no motion unless the session allows it (``allow_motion = true`` in ``[devices.<role>]`` or at
the session's top level).  A missing stack is a DeviceError naming what to install.
"""

from __future__ import annotations

import importlib
import logging
import threading
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from surgapp.devices.arm_settings import arm_settings
from surgapp.devices.base import Robot
from surgapp.devices.factory import DeviceEnv, check_params, takes
from surgapp.devices.safety import GuardedMotion, MotionGuard, MotionStopped, WorkspaceBox
from surgapp.errors import ConfigError, DeviceError, MotionRefused

log = logging.getLogger(__name__)

#: How close (rad or m) the arm must end to the commanded joints for a move to count as done.
ARRIVAL_TOL = 2e-3


def _require(module: str, install: str) -> Any:
    """Import an optional client library or raise a DeviceError saying how to get it."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise DeviceError(f"this robot backend needs the Python module {module!r}, which is not installed "
                          f"({err}); {install}") from None


class RealRobot(GuardedMotion, Robot):
    """Shared logic of the hardware adapters: the guard gate, blocking with a timeout, publishing.

    Subclasses implement ``_read_joints()``, ``_command(q, speed)`` (blocking until the arm is there)
    and ``_halt()``, and give ``fk``/``ik`` from our kinematic models.
    """

    def __init__(self, role: str, *, frames: Any, clock: Callable[[], float], guard: MotionGuard,
                 home_q: Sequence[float], T_world_base: np.ndarray | None) -> None:
        super().__init__(role)
        self.frames, self.clock, self.guard = frames, clock, guard
        self.home_q = np.asarray(home_q, dtype=float)
        self.T_world_base = None if T_world_base is None else np.asarray(T_world_base, float)
        self._opened = False
        self._stopped = threading.Event()

    # --- subclass hooks
    def _connect(self) -> None:
        raise NotImplementedError

    def _read_joints(self) -> np.ndarray:
        raise NotImplementedError

    def _command(self, q: np.ndarray, speed: float) -> None:
        raise NotImplementedError

    def _halt(self) -> None:
        raise NotImplementedError

    def _published_poses(self, q: np.ndarray) -> Mapping[str, np.ndarray]:
        poses = dict(self.fk(q))
        poses.pop(self.base_frame, None)
        return poses

    def tool_positions(self, Q: np.ndarray, link: str | None = None) -> np.ndarray:
        name = link or self.tool_link
        return np.array([self.fk(q)[name][:3, 3] for q in np.atleast_2d(Q)])

    # --- lifecycle
    def open(self) -> "RealRobot":
        if not self._opened:
            self._connect()
            self._opened = True
            if self.T_world_base is not None:
                self.frames.set("world", self.base_frame, self.T_world_base, static=True, source=self.role)
            self.publish()
        return self

    def _require_open(self) -> None:
        if not self._opened:
            raise DeviceError(f"robot {self.role!r} is not open; use it as a context manager or call open() first")

    def joint_positions(self) -> np.ndarray:
        self._require_open()
        return np.asarray(self._read_joints(), dtype=float)

    def publish(self) -> float:
        """Read the joints and publish every link pose under the base frame, stamped now."""
        return self._publish_joints(self.joint_positions())

    def _publish_joints(self, q: np.ndarray) -> float:
        stamp = float(self.clock())
        self.frames.set_many([(self.base_frame, c, T) for c, T in self._published_poses(q).items()],
                             stamp=stamp, source=self.role)
        return stamp

    # --- motion
    def move_joints(self, q: np.ndarray, *, speed: float = 0.5, timeout: float = 30.0,
                    depends_on: Iterable[Any] = (), stamp: float | None = None) -> None:
        """All checks first; then the command runs in a worker and we block up to ``timeout``."""
        self._require_open()
        q = np.asarray(q, dtype=float).reshape(-1)
        self.guard.check_fresh(depends_on, stamp)
        q0 = self.joint_positions()
        self.guard.check_motion(q0, q, speed=speed, timeout=timeout, path_points=self.tool_positions)
        self._stopped.clear()
        failure: list[BaseException] = []

        def run() -> None:
            try:
                self._command(q, speed)
            except BaseException as err:  # reported below, in the caller's thread
                failure.append(err)

        worker = threading.Thread(target=run, name=f"{self.role}-move", daemon=True)
        worker.start()
        worker.join(timeout)
        if worker.is_alive():
            self._halt()
            self.publish()
            raise DeviceError(f"robot {self.role!r}: the motion did not finish within {timeout:.1f} s; the arm was "
                              f"told to stop at {self.joint_positions().round(4).tolist()}")
        self.publish()
        if self._stopped.is_set():
            raise MotionStopped(f"robot {self.role!r}: stopped at {self.joint_positions().round(4).tolist()}")
        if failure:
            raise DeviceError(f"robot {self.role!r}: the controller rejected the motion: {failure[0]}") from failure[0]
        reached = self.joint_positions()
        miss = np.abs(reached - q)
        if np.max(miss) > ARRIVAL_TOL:
            worst = int(np.argmax(miss))
            raise DeviceError(f"robot {self.role!r}: the arm stopped {miss[worst]:.4f} from the target on joint "
                              f"{self.joint_names[worst]} (reached {reached.round(4).tolist()})")

    def home(self, *, speed: float = 0.2, timeout: float = 60.0) -> None:
        self.move_joints(self.home_q, speed=speed, timeout=timeout)

    def stop(self) -> None:
        self._stopped.set()
        if self._opened:
            self._halt()


def _settings(role: str, params: dict, env: DeviceEnv, default_workspace: WorkspaceBox) -> Any:
    """The parameters every robot backend shares (surgapp.devices.arm_settings), motion permission
    from the table or the session."""
    return arm_settings(role, params, default_workspace=default_workspace, n_home=7, env_allow_motion=env.allow_motion)


# --- dVRK PSM over CRTK / ROS 2 ----------------------------------------------------------------------

class DvrkPsm(RealRobot):
    """A dVRK PSM: joints via ``measured_jp``/``move_jp``, jaw via ``jaw``; our DH model for fk/ik/safety.

    ``speed`` is not passed on: CRTK's ``move_jp`` runs the dVRK's own joint trajectory limits.  The guard
    still refuses a move whose time at ``speed`` exceeds the timeout, and a move that has not finished
    within the timeout is halted and reported.
    """

    backend = "dvrk"

    def __init__(self, role: str, *, arm: str, frames: Any, clock: Callable[[], float], allow_motion: bool,
                 workspace: WorkspaceBox | None, max_age: float | None, prefix: str = "psm_",
                 T_world_base: np.ndarray | None = None, node: str = "surgapp", connect_timeout: float = 5.0) -> None:
        from surgapp.kinematics.dh import JAW_MAX_VELOCITY, PSM_JAW_LIMITS
        from surgapp.kinematics.psm import PsmKinematics

        self.kin = PsmKinematics()
        self.model = self.kin.nominal
        self.arm_name, self.node, self.connect_timeout = arm, node, float(connect_timeout)
        self.prefix = prefix
        self.base_frame = f"{prefix}base"
        self.tool_link = f"{prefix}tool_tip"
        self.joint_names = [f"{prefix}{n}" for n in self.kin.dh_names] + [f"{prefix}jaw"]
        self.joint_limits = np.vstack([self.kin.nominal.limits, [PSM_JAW_LIMITS]])
        vmax = np.array([j.max_velocity for j in self.kin.nominal.joints] + [JAW_MAX_VELOCITY])
        kinds = [j.kind for j in self.kin.nominal.joints] + ["revolute"]
        guard = MotionGuard(role, self.joint_names, self.joint_limits, vmax, kinds, workspace=workspace,
                            max_age=max_age, allow_motion=allow_motion, requires_permission=True,
                            frames=frames, clock=clock)
        super().__init__(role, frames=frames, clock=clock, guard=guard, home_q=[0.0] * 7, T_world_base=T_world_base)
        self._ral = self._arm = None

    def _connect(self) -> None:
        install = ("build the dVRK ROS 2 workspace (jhu-dvrk: crtk_python_client and dvrk_python) and source its "
                   "setup script before starting surgapp")
        crtk = _require("crtk", install)
        if not hasattr(crtk, "ral"):
            raise DeviceError(f"the 'crtk' module at {getattr(crtk, '__file__', '?')} is not the CRTK ROS client "
                              f"(it has no crtk.ral; the PyPI package 'crtk' is unrelated): {install}")
        dvrk = _require("dvrk", install)
        try:
            self._ral = crtk.ral(self.node)
            self._arm = dvrk.psm(self._ral, self.arm_name)
            self._ral.check_connections(self.connect_timeout)
            self._ral.spin()
        except Exception as err:
            raise DeviceError(f"robot {self.role!r}: cannot reach dVRK arm {self.arm_name!r} over ROS 2 ({err}); "
                              f"is the dVRK console running with that arm?") from err

    def _read_joints(self) -> np.ndarray:
        q = np.asarray(self._arm.measured_jp(), dtype=float).reshape(-1)[:6]
        jaw = np.asarray(self._arm.jaw.measured_jp(), dtype=float).reshape(-1)[:1]
        return np.concatenate([q, jaw if jaw.size else [0.0]])

    def _command(self, q: np.ndarray, speed: float) -> None:
        handle = self._arm.move_jp(np.asarray(q[:6], float))
        jaw = self._arm.jaw.move_jp(np.asarray(q[6:7], float))
        for h in (handle, jaw):
            if h is not None and hasattr(h, "wait"):
                h.wait()

    def _halt(self) -> None:
        hold = getattr(self._arm, "hold", None)
        if callable(hold):
            hold()
        else:  # hold where it is now
            self._arm.move_jp(np.asarray(self._arm.measured_jp(), float))

    def set_model(self, model: Any) -> None:
        """Use an identified DHTable (dvrk_calib) for fk/ik and the reported frames."""
        self.model = self.kin.table(model)
        if self._opened:
            self.publish()

    def fk(self, q: np.ndarray | None = None) -> dict[str, np.ndarray]:
        if q is None:  # the current joints, published with the current stamp
            q = self.joint_positions()
            self._publish_joints(q)
        q = np.asarray(q, float)
        return {f"{self.prefix}{k}": T for k, T in self.kin.frames(q, self.model).items()}

    def ik(self, T_base_target: np.ndarray, link: str | None = None) -> np.ndarray:
        if link not in (None, self.tool_link):
            raise MotionRefused(f"PSM IK positions the tool tip only ({self.tool_link}), not {link!r}")
        q_now = self.joint_positions()
        return np.concatenate([self.kin.ik(T_base_target, self.model, q_seed=q_now), q_now[6:]])

    def close(self) -> None:
        if self._ral is not None and hasattr(self._ral, "shutdown"):
            try:
                self._ral.shutdown()
            except Exception as err:  # closing must not raise over the error that ended the session
                log.warning("robot %r: ROS 2 shutdown failed: %s", self.role, err)
        self._opened = False


DVRK_PARAMS: dict[str, type] = {"arm": str, "allow_motion": bool, "workspace": list, "max_age": float,
                                "prefix": str, "base_pose": list, "node": str, "connect_timeout": float}


@takes(DVRK_PARAMS)
def open_dvrk_psm(role: str, params: dict, env: DeviceEnv) -> DvrkPsm:
    """Factory for ``backend = "dvrk"``: ``arm`` (ROS namespace, default "PSM1"), ``allow_motion``,
    ``workspace``, ``max_age``, ``prefix``, ``base_pose``, ``node``, ``connect_timeout`` (s)."""
    check_params(role, params, DVRK_PARAMS)
    # default: the simulated PSM's box around the RCM
    arm = _settings(role, params, env, WorkspaceBox((-0.25, -0.25, -0.30), (0.25, 0.25, 0.05)))
    return DvrkPsm(role, arm=params.get("arm", "PSM1"), frames=env.frames, clock=env.clock,
                   prefix=params.get("prefix", "psm_"), node=params.get("node", "surgapp"),
                   connect_timeout=params.get("connect_timeout", 5.0), allow_motion=arm.allow_motion,
                   workspace=arm.workspace, max_age=arm.max_age, T_world_base=arm.T_world_base)


# --- Franka through franky -------------------------------------------------------------------------

class Franka(RealRobot):
    """A Franka arm through franky: ``JointMotion`` moves at ``relative_dynamics_factor = speed``."""

    backend = "franka"

    def __init__(self, role: str, *, host: str, frames: Any, clock: Callable[[], float], allow_motion: bool,
                 workspace: WorkspaceBox | None, max_age: float | None, prefix: str = "panda_",
                 T_world_base: np.ndarray | None = None, tool_link: str = "hand",
                 home_q: Sequence[float] | None = None) -> None:
        from surgapp.kinematics.panda import ARM_JOINTS, HOME_Q, PandaKinematics

        self.kin = PandaKinematics()
        self.host, self.prefix = host, prefix
        self._frame_of = {ln: prefix + ln[len("panda_"):] for ln in self.kin.links}
        self._link_of = {v: k for k, v in self._frame_of.items()}
        self.base_frame = self._frame_of[self.kin.chain.root]
        self.joint_names = [prefix + n[len("panda_"):] for n in ARM_JOINTS]
        self.joint_limits = self.kin.limits.copy()
        self.tool_link = prefix + tool_link if prefix + tool_link in self._link_of else tool_link
        if self.tool_link not in self._link_of:
            raise ConfigError(f"devices.{role}.tool_link: unknown link {tool_link!r}; "
                              f"links: {', '.join(self._link_of)}")
        guard = MotionGuard(role, self.joint_names, self.kin.limits, self.kin.max_velocity, ["revolute"] * 7,
                            workspace=workspace, max_age=max_age, allow_motion=allow_motion,
                            requires_permission=True, frames=frames, clock=clock)
        super().__init__(role, frames=frames, clock=clock, guard=guard,
                         home_q=HOME_Q if home_q is None else home_q, T_world_base=T_world_base)
        self._franky = self._robot = None

    def _connect(self) -> None:
        self._franky = _require("franky", "pip install franky-control (it wraps libfranka; match the robot's "
                                          "firmware version, see franky's README)")
        try:
            self._robot = self._franky.Robot(self.host)
            if hasattr(self._robot, "recover_from_errors"):
                self._robot.recover_from_errors()
        except Exception as err:
            raise DeviceError(f"robot {self.role!r}: cannot connect to the Franka at {self.host!r} ({err}); "
                              f"check the FCI address and that FCI is enabled in Desk") from err

    def _read_joints(self) -> np.ndarray:
        state = getattr(self._robot, "current_joint_state", None)
        q = state.position if state is not None else self._robot.current_joint_positions
        return np.asarray(q, dtype=float).reshape(-1)[:7]

    def _command(self, q: np.ndarray, speed: float) -> None:
        self._robot.relative_dynamics_factor = float(speed)
        self._robot.move(self._franky.JointMotion([float(v) for v in q]))

    def _halt(self) -> None:
        stop = getattr(self._robot, "stop", None)
        if callable(stop):
            stop()

    def fk(self, q: np.ndarray | None = None) -> dict[str, np.ndarray]:
        if q is None:  # the current joints, published with the current stamp
            q = self.joint_positions()
            self._publish_joints(q)
        q = np.asarray(q, float)
        return {self._frame_of[k]: T for k, T in self.kin.fk(q).items()}

    def ik(self, T_base_target: np.ndarray, link: str | None = None) -> np.ndarray:
        name = link or self.tool_link
        if name not in self._link_of:
            raise MotionRefused(f"Franka IK: unknown link {name!r}; links: {', '.join(self._link_of)}")
        return self.kin.ik(T_base_target, self._link_of[name], q_seed=self.joint_positions(), home=self.home_q)

    def close(self) -> None:
        self._opened = False
        self.kin.close()


FRANKA_PARAMS: dict[str, type] = {"host": str, "allow_motion": bool, "workspace": list, "max_age": float,
                                  "prefix": str, "base_pose": list, "tool_link": str, "home": list}


@takes(FRANKA_PARAMS)
def open_franka(role: str, params: dict, env: DeviceEnv) -> Franka:
    """Factory for ``backend = "franka"``: ``host`` (FCI address, required), ``allow_motion``, ``workspace``,
    ``max_age``, ``prefix``, ``base_pose``, ``tool_link``, ``home`` (7 joints)."""
    check_params(role, params, FRANKA_PARAMS)
    if "host" not in params:
        raise ConfigError(f"devices.{role}.host: the Franka's FCI address is required, e.g. host = \"172.16.0.2\"")
    # default: the simulated Panda's box
    arm = _settings(role, params, env, WorkspaceBox((-0.9, -0.9, -0.05), (0.9, 0.9, 1.25)))
    return Franka(role, host=params["host"], frames=env.frames, clock=env.clock, prefix=params.get("prefix", "panda_"),
                  tool_link=params.get("tool_link", "hand"), home_q=arm.home, allow_motion=arm.allow_motion,
                  workspace=arm.workspace, max_age=arm.max_age, T_world_base=arm.T_world_base)
