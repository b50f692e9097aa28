"""NDI Polaris / Vega / Aurora optical and EM trackers through scikit-surgerynditracker (extra ``ndi``).

Tools are named in the session and configured with NDI ROM files::

    [devices.tracker]
    backend = "ndi"
    tracker_type = "polaris"            # polaris | vega | aurora | dummy (the library's no-hardware stand-in)
    serial_port = "/dev/ttyUSB0"        # polaris/aurora; omitted -> the library probes the ports
    ip_address = "169.254.1.10"         # vega
    tools = {pointer = "roms/8700340.rom", reference = "roms/8700339.rom"}

NDI reports millimetres and an RMS marker fit error (mm) per tool; inside surgapp both are metres.  A tool
the tracker cannot see comes back as NaN and becomes "not visible".
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from surgapp.devices.base import ToolSample, Tracker, TrackerSample
from surgapp.devices.factory import DeviceEnv, check_params, takes
from surgapp.devices.playback import publish_tracker_sample
from surgapp.errors import ConfigError, DeviceError

TRACKER_TYPES = ("polaris", "vega", "aurora", "dummy")
PARAMS: dict[str, Any] = {"tracker_type": str, "tools": dict, "serial_port": str, "ip_address": str, "port": int,
                          "frame": str}
MM_PER_M = 1000.0
INSTALL_HINT = "NDI trackers need scikit-surgerynditracker: pip install surgapp[ndi]"


def _ndi_tracker_class() -> Any:
    try:
        from sksurgerynditracker.nditracker import NDITracker
    except ImportError as exc:
        raise DeviceError(f"{INSTALL_HINT} (import failed: {exc})") from None
    return NDITracker


@takes(PARAMS)
def open_ndi_tracker(role: str, params: dict, env: DeviceEnv) -> Tracker:
    """Factory for ``backend = "ndi"`` (see the module docstring)."""
    check_params(role, params, PARAMS)
    kind = params.get("tracker_type", "polaris")
    if kind not in TRACKER_TYPES:
        raise ConfigError(f"devices.{role}.tracker_type: {kind!r} is not one of {', '.join(TRACKER_TYPES)}")
    tools = params.get("tools", {})
    if kind in ("polaris", "vega") and not tools:
        raise ConfigError(f"devices.{role}.tools: a {kind} needs its tools' ROM files, e.g. "
                          f"tools = {{pointer = \"roms/8700340.rom\"}}")
    for name, rom in tools.items():
        if not isinstance(rom, str) or not Path(rom).expanduser().is_file():
            raise ConfigError(f"devices.{role}.tools.{name}: ROM file {rom!r} does not exist")
    if kind == "vega" and "ip_address" not in params:
        raise ConfigError(f"devices.{role}.ip_address: a vega is reached over the network; set its IP address")
    tracker = NDITrackerDevice(role, env, kind, {k: str(Path(v).expanduser()) for k, v in tools.items()},
                               serial_port=params.get("serial_port"), ip_address=params.get("ip_address"),
                               port=params.get("port"), frame=params.get("frame", role))
    return tracker


class NDITrackerDevice(Tracker):
    """scikit-surgerynditracker's NDITracker behind the Tracker interface."""

    backend = "ndi"

    def __init__(self, role: str, env: DeviceEnv, tracker_type: str, tools: dict[str, str], *,
                 serial_port: str | None = None, ip_address: str | None = None, port: int | None = None,
                 frame: str | None = None) -> None:
        super().__init__(role)
        self.env = env
        self.frame = frame or role
        self.tracker_type = tracker_type
        self._roms = tools
        self.tools: list[str] = list(tools)
        self._settings: dict[str, Any] = {"tracker type": tracker_type, "romfiles": list(tools.values())}
        if serial_port:
            self._settings["serial port"] = serial_port
        if ip_address:
            self._settings["ip address"] = ip_address
        if port:
            self._settings["port"] = port
        self._ndi: Any = None

    def open(self) -> "NDITrackerDevice":
        NDITracker = _ndi_tracker_class()
        try:
            self._ndi = NDITracker(dict(self._settings))
        except (IOError, OSError, KeyError, ValueError) as exc:
            raise DeviceError(f"devices.{self.role}: cannot connect to the NDI {self.tracker_type}: {exc}") from None
        if not self.tools:  # Aurora: wired tools found on the ports
            _, descriptions = self._ndi.get_tool_descriptions()
            self.tools = [f"port_{d}" for d in descriptions]
        if self.tracker_type != "dummy":  # the dummy has no device to start
            try:
                self._ndi.start_tracking()
            except (IOError, OSError, ValueError) as exc:
                raise DeviceError(f"devices.{self.role}: the NDI {self.tracker_type} refused to start: {exc}") from None
        return self

    def close(self) -> None:
        if self._ndi is not None:
            try:
                self._ndi.close()
            finally:
                self._ndi = None

    def read(self, timeout: float = 1.0) -> TrackerSample:
        if self._ndi is None:
            raise DeviceError(f"devices.{self.role}: read() before open()")
        try:
            _, _, _, tracking, quality = self._ndi.get_frame()
        except (IOError, OSError, ValueError) as exc:
            raise DeviceError(f"devices.{self.role}: the NDI {self.tracker_type} stopped delivering: {exc}") from None
        stamp = float(self.env.clock())
        tools = {}
        for name, T, q in zip(self.tools, tracking, quality):
            T = np.array(T, dtype=np.float64).reshape(4, 4)
            q = float(q) / MM_PER_M if np.isfinite(q) else float("nan")
            if np.all(np.isfinite(T)):
                T[:3, 3] /= MM_PER_M
                tools[name] = ToolSample(T, q)
            else:
                tools[name] = ToolSample(None, q)
        sample = TrackerSample(stamp=stamp, tools=tools)
        publish_tracker_sample(self.env.frames, self.frame, sample, source=f"ndi:{self.role}")
        return sample
