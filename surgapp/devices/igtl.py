"""OpenIGTLink (pyigtl 0.3): a tracker reading TRANSFORM messages, a camera reading IMAGE messages, and an
output that streams registry transforms to 3D Slicer.

The backends are clients of an OpenIGTLink server (PLUS Server, 3D Slicer's OpenIGTLinkIF in server mode).
OpenIGTLink carries millimetres; everything inside surgapp is metres, so translations are divided by 1000
on the way in and multiplied on the way out.  pyigtl keeps only the newest message per device name, which
is what a tracker wants.  Stamps are the session clock at receipt: sender clocks are not synchronised.
"""

from __future__ import annotations

import logging
import signal
import socket
import threading
import time
from typing import Any, Iterable, Sequence

import numpy as np

from surgapp.devices.base import Camera, CameraFrame, ToolSample, Tracker, TrackerSample
from surgapp.devices.calibration_io import resolve_calibration
from surgapp.vision.calibration import CameraCalibration
from surgapp.devices.factory import DeviceEnv, check_params, takes
from surgapp.devices.playback import publish_tracker_sample
from surgapp.errors import ConfigError, DeviceError
from surgapp.frames import FrameError

log = logging.getLogger(__name__)

DEFAULT_PORT = 18944
MM_PER_M = 1000.0

TRACKER_PARAMS: dict[str, Any] = {"host": str, "port": int, "tools": object, "frame": str, "units": str,
                                  "visible_timeout": float, "connect_timeout": float}
CAMERA_PARAMS: dict[str, Any] = {"host": str, "port": int, "device_name": str, "frame": str, "calibration": str,
                                 "approximate_intrinsics": bool, "flip_vertical": bool, "connect_timeout": float}


@takes(TRACKER_PARAMS)
def open_igtl_tracker(role: str, params: dict, env: DeviceEnv) -> Tracker:
    """Factory for ``backend = "igtl"`` trackers.

    ``tools`` lists the TRANSFORM device names (e.g. ["StylusToTracker"]), used as the tool names, or is a
    table ``{tool = "DeviceName"}`` to rename them.
    """
    check_params(role, params, TRACKER_PARAMS)
    tools = params.get("tools")
    if isinstance(tools, list) and tools and all(isinstance(t, str) for t in tools):
        mapping = {t: t for t in tools}
    elif isinstance(tools, dict) and tools and all(isinstance(v, str) for v in tools.values()):
        mapping = dict(tools)
    else:
        raise ConfigError(f"devices.{role}.tools: list the TRANSFORM device names to read, e.g. "
                          f"tools = [\"StylusToTracker\"], or a table {{stylus = \"StylusToTracker\"}}")
    units = params.get("units", "mm")
    if units not in ("mm", "m"):
        raise ConfigError(f"devices.{role}.units: {units!r} is not one of 'mm' (OpenIGTLink's), 'm'")
    tracker = IGTLTracker(role, env, mapping, host=params.get("host", "127.0.0.1"),
                          port=params.get("port", DEFAULT_PORT), frame=params.get("frame", role), units=units,
                          visible_timeout=params.get("visible_timeout", 0.5),
                          connect_timeout=params.get("connect_timeout", 5.0))
    return tracker


@takes(CAMERA_PARAMS)
def open_igtl_camera(role: str, params: dict, env: DeviceEnv) -> Camera:
    """Factory for ``backend = "igtl"`` cameras: IMAGE messages named ``device_name`` (default "Image")."""
    check_params(role, params, CAMERA_PARAMS)
    cam = IGTLCamera(role, env, host=params.get("host", "127.0.0.1"), port=params.get("port", DEFAULT_PORT),
                     device_name=params.get("device_name", "Image"), frame=params.get("frame", role),
                     calibration=params.get("calibration"),
                     approximate_intrinsics=params.get("approximate_intrinsics", False),
                     flip_vertical=params.get("flip_vertical", False),
                     connect_timeout=params.get("connect_timeout", 5.0))
    return cam


def _connect(role: str, host: str, port: int, timeout: float) -> Any:
    from surgapp.devices.igtl_guard import guarded_client
    client = guarded_client(host, port)
    deadline = time.monotonic() + timeout
    while not client.is_connected():
        if time.monotonic() > deadline:
            client.stop()
            raise DeviceError(f"devices.{role}: cannot connect to an OpenIGTLink server at {host}:{port} within "
                              f"{timeout:g} s; start PLUS Server or 3D Slicer's OpenIGTLinkIF (server mode) on "
                              f"that port, or fix host/port")
        time.sleep(0.005)
    return client


def _garbage(role: str, host: str, port: int, client: Any) -> str:
    """'' or the sentence a device error ends with when the peer sent data that is not OpenIGTLink."""
    n = getattr(client, "malformed", 0)
    if not n:
        return ""
    return (f"; the peer sent invalid data: {n} malformed message{'s' if n != 1 else ''} from {host}:{port} "
            f"(first: {client.first_problem}); is that port an OpenIGTLink server?")


def _close_client(role: str, host: str, port: int, client: Any) -> None:
    """Stop the client; say once how many malformed messages it refused."""
    client.stop()
    n = getattr(client, "malformed", 0)
    if n:
        log.warning("devices.%s: %d malformed message%s from %s:%d (first: %s)", role, n, "s" if n != 1 else "",
                    host, port, client.first_problem)


def _peer_closed(client: Any) -> bool:
    """True when the server closed the client's socket.

    pyigtl 0.3's client never notices (its reader treats an empty recv as "no message"), so peek at
    the socket without consuming anything its reader thread would read.
    """
    sock = getattr(client, "socket", None)
    if sock is None:
        return not client.is_connected()
    try:
        return sock.recv(1, socket.MSG_PEEK | getattr(socket, "MSG_DONTWAIT", 0)) == b""
    except (BlockingIOError, InterruptedError, socket.timeout):
        return False  # open, nothing pending
    except OSError:
        return True


class IGTLTracker(Tracker):
    """TRANSFORM messages as tracker samples; a tool is visible while its messages keep arriving.

    ``read`` returns when a message arrives; when every tool has gone out of view (the server stops
    sending them) it returns a sample with all of them "not visible" after ``visible_timeout``.  It
    raises DeviceError when none of the named tools has ever arrived or the server closed the connection.
    """

    backend = "igtl"

    def __init__(self, role: str, env: DeviceEnv, tools: dict[str, str], *, host: str = "127.0.0.1",
                 port: int = DEFAULT_PORT, frame: str | None = None, units: str = "mm",
                 visible_timeout: float = 0.5, connect_timeout: float = 5.0) -> None:
        super().__init__(role)
        self.env = env
        self.frame = frame or role
        self.tools = list(tools)
        self._device_to_tool = {device: tool for tool, device in tools.items()}
        self._host, self._port = host, port
        self._scale = 1.0 / MM_PER_M if units == "mm" else 1.0
        self._visible_timeout = visible_timeout
        self._connect_timeout = connect_timeout
        self._client: Any = None
        self._latest: dict[str, tuple[np.ndarray, float]] = {}

    def open(self) -> "IGTLTracker":
        self._client = _connect(self.role, self._host, self._port, self._connect_timeout)
        return self

    def close(self) -> None:
        if self._client is not None:
            _close_client(self.role, self._host, self._port, self._client)
            self._client = None

    def read(self, timeout: float = 1.0) -> TrackerSample:
        if self._client is None:
            raise DeviceError(f"devices.{self.role}: read() before open()")
        start = time.monotonic()
        deadline, hidden_after = start + timeout, start + min(timeout, self._visible_timeout)
        while True:
            if self._take_messages():
                break
            now = time.monotonic()
            if now > hidden_after and _peer_closed(self._client):
                raise DeviceError(f"devices.{self.role}: the OpenIGTLink server at {self._host}:{self._port} "
                                  f"closed the connection (PLUS Server / 3D Slicer stopped?)"
                                  f"{_garbage(self.role, self._host, self._port, self._client)}")
            if self._latest and now > hidden_after:
                break  # tools seen before, none in view now (PLUS stops sending them): "not visible"
            if now > deadline:
                state = "connected" if self._client.is_connected() else "disconnected"
                raise DeviceError(f"devices.{self.role}: no TRANSFORM message for "
                                  f"{', '.join(self._device_to_tool)} from {self._host}:{self._port} within "
                                  f"{timeout:g} s ({state}){_garbage(self.role, self._host, self._port, self._client)}"
                                  f"; check the device names the server sends")
            time.sleep(0.002)
        now = float(self.env.clock())
        tools = {}
        for name in self.tools:
            latest = self._latest.get(name)
            fresh = latest is not None and now - latest[1] <= self._visible_timeout
            tools[name] = ToolSample(latest[0].copy() if fresh else None)
        sample = TrackerSample(stamp=now, tools=tools)
        publish_tracker_sample(self.env.frames, self.frame, sample, source=f"igtl:{self.role}")
        return sample

    def _take_messages(self) -> bool:
        got = False
        for msg in self._client.get_latest_messages():
            tool = self._device_to_tool.get(msg.device_name)
            if tool is None or msg.message_type != "TRANSFORM":
                continue
            T = np.array(msg.matrix, dtype=np.float64)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                log.warning("devices.%s: ignoring a malformed TRANSFORM from %s", self.role, msg.device_name)
                continue
            T[:3, 3] *= self._scale
            self._latest[tool] = (T, float(self.env.clock()))
            got = True
        return got


class IGTLCamera(Camera):
    """IMAGE messages (one 2D slice, grey or RGB) as camera frames; intrinsics from a calibration file."""

    backend = "igtl"

    def __init__(self, role: str, env: DeviceEnv, *, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 device_name: str = "Image", frame: str | None = None, calibration: str | None = None,
                 approximate_intrinsics: bool = False, flip_vertical: bool = False,
                 connect_timeout: float = 5.0) -> None:
        super().__init__(role)
        self.env = env
        self.frame = frame or role
        self.device_name = device_name
        self._host, self._port = host, port
        self._calibration_path = calibration
        self._approximate = approximate_intrinsics
        self._flip = flip_vertical
        self._connect_timeout = connect_timeout
        self._client: Any = None
        self._pending: np.ndarray | None = None
        self._index = 0
        self.calibration: CameraCalibration | None = None

    def open(self) -> "IGTLCamera":
        self._client = _connect(self.role, self._host, self._port, self._connect_timeout)
        try:
            first = self._next_image(self._connect_timeout)
            h, w = first.shape[:2]
            self.size = (w, h)
            self.calibration = resolve_calibration(self.role, self._calibration_path, self._approximate, self.size)
        except Exception:
            self.close()
            raise
        self.K, self.dist = self.calibration.K, self.calibration.dist
        self._pending = first
        return self

    def close(self) -> None:
        if self._client is not None:
            _close_client(self.role, self._host, self._port, self._client)
            self._client = None

    def grab(self, timeout: float = 5.0) -> CameraFrame:
        if self._client is None:
            raise DeviceError(f"devices.{self.role}: grab() before open()")
        if self._pending is not None:
            image, self._pending = self._pending, None
        else:
            image = self._next_image(timeout)
        if image.shape[:2] != (self.size[1], self.size[0]):
            raise DeviceError(f"devices.{self.role}: IMAGE {self.device_name!r} changed size to "
                              f"{image.shape[1]}x{image.shape[0]} (was {self.size[0]}x{self.size[1]})")
        frame = CameraFrame(image=image, stamp=float(self.env.clock()), K=self.K, dist=self.dist, frame=self.frame,
                            index=self._index)
        self._index += 1
        return frame

    def _next_image(self, timeout: float) -> np.ndarray:
        msg = self._client.wait_for_message(self.device_name, timeout=timeout)
        if msg is None:
            raise DeviceError(f"devices.{self.role}: no IMAGE message {self.device_name!r} from "
                              f"{self._host}:{self._port} within {timeout:g} s"
                              f"{_garbage(self.role, self._host, self._port, self._client)}")
        if msg.message_type != "IMAGE":
            raise DeviceError(f"devices.{self.role}: {self.device_name!r} is a {msg.message_type} message, "
                              f"not an IMAGE")
        return self._to_bgr(np.asarray(msg.image))

    def _to_bgr(self, voxels: np.ndarray) -> np.ndarray:
        import cv2
        if voxels.ndim not in (3, 4) or voxels.shape[0] != 1:
            raise DeviceError(f"devices.{self.role}: IMAGE {self.device_name!r} is not a single 2D slice "
                              f"(shape {voxels.shape})")
        image = voxels[0]
        if image.dtype != np.uint8:
            image = cv2.normalize(image.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        if image.ndim == 2 or image.shape[2] == 1:
            image = cv2.cvtColor(image.reshape(image.shape[:2]), cv2.COLOR_GRAY2BGR)
        elif image.shape[2] == 3:
            image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)  # OpenIGTLink vector images are RGB
        elif image.shape[2] == 4:
            image = cv2.cvtColor(image, cv2.COLOR_RGBA2BGR)
        else:
            raise DeviceError(f"devices.{self.role}: IMAGE with {image.shape[2]} components is not a camera image")
        image = np.ascontiguousarray(image[::-1] if self._flip else image)
        return image


class IGTLStreamer:
    """Streams chosen registry transforms to OpenIGTLink clients (3D Slicer's OpenIGTLinkIF in client mode).

    ``transforms`` lists ``(target, source, device_name)``: each ``send`` looks up ``T_target_source`` and sends
    it as a TRANSFORM named ``device_name``, translation in mm.  Transforms that cannot be looked up yet are
    skipped.  The pyigtl server installs signal handlers, so create this on the main thread; ``close`` puts
    the previous handlers back.
    """

    def __init__(self, frames: Any, transforms: Iterable[Sequence[str]], port: int = DEFAULT_PORT, *,
                 local_only: bool = True, max_age: float | None = None) -> None:
        import pyigtl
        self.frames = frames
        self.transforms = [tuple(t) for t in transforms]
        for t in self.transforms:
            if len(t) != 3 or not all(isinstance(v, str) and v for v in t):
                raise ConfigError(f"IGTLStreamer: each transform is (target, source, device_name), got {t!r}")
        self.max_age = max_age
        if threading.current_thread() is not threading.main_thread():
            raise DeviceError("IGTLStreamer must be created on the main thread (pyigtl installs signal handlers)")
        try:
            self._server = pyigtl.OpenIGTLinkServer(port=port, local_server=local_only)
        except OSError as exc:
            raise DeviceError(f"IGTLStreamer: cannot listen on port {port}: {exc}") from None
        self.port = self._server.server_address[1]
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.sent = 0

    def connected(self) -> bool:
        return bool(self._server.is_connected())

    def send(self, stamp: float | None = None) -> int:
        """Send every transform that can be looked up now; returns how many were queued (0 with no client)."""
        import pyigtl
        if not self._server.is_connected():
            return 0
        n = 0
        for target, source, device in self.transforms:
            try:
                T = np.array(self.frames.lookup(target, source, stamp=stamp, max_age=self.max_age), dtype=float)
            except FrameError as exc:  # not in the registry yet, or stale: skipped, never sent old
                log.debug("IGTLStreamer: %s <- %s not sent: %s", target, source, exc)
                continue
            T[:3, 3] *= MM_PER_M
            self._server.send_message(pyigtl.TransformMessage(T, device_name=device), wait=False)
            n += 1
        self.sent += n
        return n

    def start(self, rate_hz: float = 30.0) -> None:
        """Send in a background thread at ``rate_hz`` until ``close``."""
        if self._thread is not None:
            return
        period = 1.0 / rate_hz

        def loop() -> None:
            while not self._stop.wait(period):
                self.send()

        self._thread = threading.Thread(target=loop, name="igtl-streamer", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._server is not None:
            self._server.stop()
            for signum, handler in getattr(self._server, "_previous_signal_handlers", {}).items():
                if handler is not None and threading.current_thread() is threading.main_thread():
                    signal.signal(signum, handler)
            self._server = None

    def __enter__(self) -> "IGTLStreamer":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
