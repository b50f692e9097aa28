"""Hybrid tracking (paper 003, "Hybrid tracking", Fig. 9): the tracked endoscope's pose and the camera-to-
marker (hand-eye) transform put the needle, estimated in the camera frame, into world coordinates.

In the registry: the tracker publishes ``T_<tracker>_<tool>``; this module adds the static hand-eye edge
``T_<tool>_<camera>_tracked`` and, per frame, ``T_<camera>_tracked_<needle>`` at the image's stamp, so
``lookup("world", needle)`` composes world <- tracker <- tool <- camera <- needle from measurements only.
When the tool's newest sample is older than ``max_age_s`` (a dropout, the line of sight blocked) the world
pose is *stale*: reported as such with its age, never silently old; the camera-frame pose stays valid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surgapp.errors import ConfigError
from surgapp.frames import FrameError


@dataclass(frozen=True)
class WorldPose:
    """The needle in the world (None when the chain is unknown), whether it is stale, and the tool's age (s)."""

    T_world_needle: np.ndarray | None
    stale: bool
    age_s: float


class HybridTracking:
    """Publishes the needle under the tracked camera and reads it back in the world frame."""

    def __init__(self, frames, *, tracker_frame: str, tool: str, camera_frame: str, T_tool_camera: np.ndarray,
                 needle_frame: str = "needle_hybrid", max_age_s: float = 0.1) -> None:
        self.frames, self.tracker_frame, self.tool = frames, tracker_frame, tool
        self.camera = f"{camera_frame}_tracked"
        self.needle_frame, self.max_age_s = needle_frame, float(max_age_s)
        frames.set(tool, self.camera, np.asarray(T_tool_camera, dtype=float), static=True,
                   source="needle_ar hand-eye")

    def update(self, stamp: float, T_cam_needle: np.ndarray | None, meta: dict | None = None) -> WorldPose:
        """Publish this frame's camera-frame pose (when there is one, with ``meta``: its kind, e.g. "band", and
        sigma, so a reader of the registry can tell a band pose from a measured one) and return the world pose at
        ``stamp``: interpolated between the tool's samples around it, or -- after a dropout -- from the newest
        sample, marked stale."""
        if T_cam_needle is not None:
            self.frames.set(self.camera, self.needle_frame, T_cam_needle, stamp=stamp, source="needle_ar",
                            meta=meta)
        age = self.tool_age(stamp)
        if T_cam_needle is None:
            return WorldPose(None, age > self.max_age_s, age)
        T_world_cam, stale = self.camera_pose(stamp)
        if T_world_cam is None:
            return WorldPose(None, True, age)
        return WorldPose(T_world_cam @ np.asarray(T_cam_needle, dtype=float), stale, age)

    def camera_pose(self, stamp: float) -> tuple[np.ndarray | None, bool]:
        """``T_world_<camera>_tracked`` at ``stamp`` and whether it is stale (the tool's newest sample at or
        before ``stamp`` older than ``max_age_s``; then it is the newest sample's pose)."""
        age = self.tool_age(stamp)
        try:
            if age <= self.max_age_s:
                return self.frames.lookup("world", self.camera, stamp=stamp), False
        except FrameError:
            pass
        try:
            return self.frames.lookup("world", self.camera), True
        except FrameError:
            return None, True

    def tool_age(self, stamp: float) -> float:
        """Seconds from the tool's newest sample at or before ``stamp`` to ``stamp`` (inf before the first)."""
        try:
            stamps, _ = self.frames.history_of(self.tracker_frame, self.tool)
        except FrameError:
            return float("inf")
        before = stamps[stamps <= stamp + 1e-9]
        return float(stamp - before[-1]) if len(before) else float("inf")


def hand_eye(frames, *, tool: str, camera_frame: str, observed: str | None, path: str = "") -> tuple[np.ndarray, str]:
    """The camera-to-marker transform ``T_<tool>_<camera>``: from a saved frames file (``camera_calib``'s
    hand-eye mode writes one) holding an edge between the tool and the camera, or -- in a simulation -- the
    camera's mount on the tracked body (exact).  Returns it and where it came from."""
    if path:
        from pathlib import Path

        from surgapp.frames import FrameRegistry
        if not Path(path).is_file():
            raise ConfigError(f"params.hand_eye: {path!r} not found (run camera_calib's hand-eye mode and save "
                              f"its frames file)")
        try:
            saved = FrameRegistry.load(path)
            return saved.lookup(tool, camera_frame), f"file {path}"
        except FrameError as e:
            raise ConfigError(f"params.hand_eye: {path!r} has no transform between {tool!r} and "
                              f"{camera_frame!r} ({e})") from None
    if observed is not None and frames.can_lookup(observed, camera_frame):
        return frames.lookup(observed, camera_frame), f"simulation: the camera's mount on {observed!r} (exact)"
    raise ConfigError(f"params.hand_eye: give the camera-to-marker calibration of tool {tool!r} (a frames file "
                      f"from camera_calib's hand-eye mode), or run in simulation with the camera mounted on the "
                      f"tracked body")
