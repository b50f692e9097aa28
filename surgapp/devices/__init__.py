"""Device interfaces (camera, tracker, robot) and the backend factory that opens them from a session."""

from surgapp.devices.base import Camera, CameraFrame, Robot, ToolSample, Tracker, TrackerSample
from surgapp.devices.factory import BACKENDS, DeviceEnv, open_device

__all__ = ["Camera", "CameraFrame", "Robot", "ToolSample", "Tracker", "TrackerSample",
           "BACKENDS", "DeviceEnv", "open_device"]
