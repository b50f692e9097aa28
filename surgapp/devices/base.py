"""The three device interfaces every backend implements, simulated or real.

Plugins see only these.  Poses follow the registry convention (``T_a_b`` maps frame b into a),
in metres and radians; stamps are seconds on the session clock.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Mapping, Sequence

import numpy as np

if TYPE_CHECKING:
    from surgapp.vision.calibration import CameraCalibration


class Device(ABC):
    """Common lifecycle: a context manager; ``open`` acquires, ``close`` releases (idempotent)."""

    kind: str = ""
    backend: str = ""

    def __init__(self, role: str) -> None:
        self.role = role

    def open(self) -> "Device":
        return self

    def close(self) -> None:
        pass

    def __enter__(self) -> "Device":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(frozen=True)
class CameraFrame:
    """One image: BGR uint8 (H, W, 3), its stamp, the intrinsics it was taken with, the camera frame name."""

    image: np.ndarray
    stamp: float
    K: np.ndarray
    dist: np.ndarray
    frame: str
    index: int = 0


class Camera(Device):
    """A calibrated camera.  Its pose, when known (robot-mounted, simulated), is in the registry under ``frame``.

    ``calibration`` is what the pipeline should use (a measured calibration, or the simulation's simulated
    one, never its truth unless the session asks); ``K``, ``dist`` and ``size`` are its values.  Real
    backends set it when they open (they learn the image size then).
    """

    kind = "camera"

    frame: str
    calibration: "CameraCalibration"
    K: np.ndarray  # 3x3, pixels: calibration.K
    dist: np.ndarray  # OpenCV order (k1, k2, p1, p2[, k3...]); calibration.dist
    size: tuple[int, int]  # (width, height)
    #: frames arrive at the device's own pace whether or not anyone grabs (a webcam, a stream, a playback in
    #: real time): a reader thread may grab continuously and a slow consumer take the newest frame
    #: (surgapp.devices.live).  False for sources that make a frame when asked (simulation, batch playback).
    live: bool = False

    @abstractmethod
    def grab(self, timeout: float = 5.0) -> CameraFrame:
        """The next (or newest) frame; DeviceError when the device stops delivering."""


@dataclass(frozen=True)
class ToolSample:
    """One tool in one tracker sample: ``T_tracker_tool`` (4x4) or None when not visible."""

    T_tracker_tool: np.ndarray | None
    quality: float = 0.0  # RMS registration error of the tool's markers (m); lower is better

    @property
    def visible(self) -> bool:
        return self.T_tracker_tool is not None


@dataclass(frozen=True)
class TrackerSample:
    stamp: float
    tools: Mapping[str, ToolSample] = field(default_factory=dict)


class Tracker(Device):
    """An optical/EM tracker (NDI Polaris style).  Publishes ``T_<frame>_<tool>`` into the registry."""

    kind = "tracker"

    frame: str
    tools: Sequence[str]

    @abstractmethod
    def read(self, timeout: float = 1.0) -> TrackerSample:
        """The next sample (blocking up to ``timeout``); DeviceError when none arrives."""


class Robot(Device):
    """A serial arm.  ``fk`` returns T_base_link for every link and publishes them under ``base_frame``."""

    kind = "robot"

    base_frame: str
    joint_names: Sequence[str]
    joint_limits: np.ndarray  # (n, 2) lower, upper (rad or m)
    tool_link: str  # the link ``move_to_pose`` positions by default

    @abstractmethod
    def joint_positions(self) -> np.ndarray: ...

    @abstractmethod
    def fk(self, q: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """T_base_link for each link at ``q`` (current joints when None)."""

    @abstractmethod
    def ik(self, T_base_target: np.ndarray, link: str | None = None) -> np.ndarray:
        """Joints that put ``link`` at the target; MotionRefused saying why when unreachable."""

    @abstractmethod
    def move_joints(self, q: np.ndarray, *, speed: float = 0.5, timeout: float = 30.0) -> None:
        """Move and block until there; MotionRefused for limits / workspace / not allowed."""

    def move_to_pose(self, T_base_target: np.ndarray, *, link: str | None = None,
                     speed: float = 0.5, timeout: float = 30.0) -> np.ndarray:
        """IK then move_joints; returns the joints reached.  Never a silent partial move."""
        q = self.ik(T_base_target, link)
        self.move_joints(q, speed=speed, timeout=timeout)
        return q

    def reachable(self, T_base_target: np.ndarray, link: str | None = None) -> bool:
        from surgapp.errors import MotionRefused
        try:
            self.ik(T_base_target, link)
            return True
        except MotionRefused:
            return False

    @abstractmethod
    def home(self) -> None: ...

    @abstractmethod
    def stop(self) -> None: ...
