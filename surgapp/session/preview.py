"""Live preview from a run's worker processes: a few camera frames a second, with their 2D marks.

A plugin that samples in worker processes (a sweep's process pool, Dask's local workers) renders its
frames where no VisualSink is.  The process that runs the session starts a ``PreviewServer``
(loopback TCP, a random token) and names it in the environment variable ``SURGAPP_PREVIEW``, which
the workers it spawns inherit; a worker calls ``preview.due()`` per frame and, when it is, ``send``s
the frame with its ``Overlay2D`` / ``Text`` items.  ``due`` lets through one frame per
``interval_s`` per worker, so a sweep costs nothing measurable and the view gets a steady few frames a
second (the AR view keeps only the newest anyway).  Without a server (batch runs) ``due`` is False.

The server shows each frame in the run's sink under the camera name ``preview/<frame>`` (its items
keyed ``preview/...``), so 3D items placed by the main process's registry never attach to a worker's
camera.  A frame sent with its camera pose ``T_world_camera`` also adds, in the ``world`` frame, that
camera's frustum and the path of the poses sent so far (the 3D view shows where the workers look).
Messages are a JSON header and the raw BGR bytes (no pickle).
"""

from __future__ import annotations

import dataclasses
import json
import os
import secrets
import socket
import socketserver
import struct
import threading
import time
from typing import Any, Callable, Sequence

import numpy as np

ENV = "SURGAPP_PREVIEW"
PREFIX = "preview/"
MAX_HEADER = 1 << 20
MAX_IMAGE = 64 << 20


class PreviewServer:
    """Receives worker frames and shows them in ``sink``; a context manager that sets ``SURGAPP_PREVIEW``."""

    def __init__(self, sink: Any, *, clock: Callable[[], float] = time.monotonic, interval_s: float = 0.2) -> None:
        self.sink = sink
        self.clock = clock
        self.interval_s = float(interval_s)
        self.token = secrets.token_hex(16)
        self.received = 0
        self._keys: set[str] = set()
        self._path: list[tuple[float, float, float]] = []
        self._lock = threading.Lock()
        self._server: socketserver.ThreadingTCPServer | None = None
        self._previous_env: str | None = None

    def __enter__(self) -> "PreviewServer":
        owner = self

        class Handler(socketserver.BaseRequestHandler):
            def handle(self) -> None:
                owner._serve(self.request)

        server = socketserver.ThreadingTCPServer(("127.0.0.1", 0), Handler)
        server.daemon_threads = True
        self._server = server
        threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2}, name="surgapp-preview",
                         daemon=True).start()
        host, port = server.server_address[:2]
        self._previous_env = os.environ.get(ENV)
        os.environ[ENV] = f"{host}:{port}:{self.token}:{self.interval_s}"
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._previous_env is None:
            os.environ.pop(ENV, None)
        else:
            os.environ[ENV] = self._previous_env
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None

    def _serve(self, sock: socket.socket) -> None:
        while True:
            try:
                message = _read_message(sock)
            except (OSError, ValueError):
                return
            if message is None:
                return
            head, image = message
            if head.get("token") != self.token:
                return  # not one of our workers
            self._show(head, image)

    def _show(self, head: dict, image: np.ndarray) -> None:
        from surgapp.devices.base import CameraFrame
        camera = PREFIX + str(head.get("frame", "camera"))
        frame = CameraFrame(image=image, stamp=float(self.clock()), K=np.asarray(head["K"], float).reshape(3, 3),
                            dist=np.asarray(head.get("dist", []), float), frame=camera, index=int(head.get("index", 0)))
        items = [_item(d, camera) for d in head.get("items", [])]
        if head.get("T_world_camera") is not None:
            items += self._camera_items(np.asarray(head["T_world_camera"], float).reshape(4, 4), frame)
        with self._lock:
            self.received += 1
            keys = {it.key for it in items}
            for gone in self._keys - keys:
                self.sink.remove(gone)
            self._keys = keys
            if items:
                self.sink.put(*items)
            self.sink.show_frame(frame)


    def _camera_items(self, T: np.ndarray, frame: Any) -> list:
        """The sending camera's frustum and the path of the poses sent so far, in the world frame."""
        from surgapp.plugin.visuals import Polyline
        h, w = frame.image.shape[:2]
        K, depth = frame.K, 0.06
        c = [T[:3, :3] @ np.array([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth])
             + T[:3, 3] for u, v in ((0, 0), (w, 0), (w, h), (0, h))]
        o = T[:3, 3]
        pts = (o, c[0], c[1], o, c[2], c[3], o, c[0], c[3], c[2], c[1])
        with self._lock:
            self._path = (self._path + [tuple(map(float, o))])[-2000:]
            path = tuple(self._path)
        out = [Polyline(PREFIX + "frustum", "world", tuple(tuple(map(float, p)) for p in pts), color=(1.0, 0.78, 0.25),
                        width=1.5)]
        if len(path) >= 2:
            out.append(Polyline(PREFIX + "path", "world", path, color=(0.3, 0.8, 1.0), width=1.5))
        return out


# ------------------------------------------------------------------------------------------ worker side

_state: dict[str, Any] = {"sock": None, "last": 0.0, "broken": False, "sent": 0}


def _config() -> tuple[str, int, str, float] | None:
    raw = os.environ.get(ENV)
    if not raw:
        return None
    try:
        host, port, token, interval = raw.split(":")
        return host, int(port), token, float(interval)
    except ValueError:
        return None


def due() -> bool:
    """True when a preview server listens and this process's last frame was sent long enough ago."""
    cfg = _config()
    if cfg is None or _state["broken"]:
        return False
    return time.monotonic() - _state["last"] >= cfg[3]


def send(image: np.ndarray, K: np.ndarray, dist: np.ndarray | None, frame: str, items: Sequence[Any] = (),
         index: int | None = None, T_world_camera: np.ndarray | None = None) -> bool:
    """Send one frame (BGR uint8) with its Overlay2D / Text items; False when not sent.

    ``index`` defaults to the number of frames this process sent before.  Never raises: a preview that
    cannot be delivered (the run's window closed) turns itself off."""
    cfg = _config()
    if cfg is None or _state["broken"]:
        return False
    host, port, token, _ = cfg
    _state["last"] = time.monotonic()
    img = np.ascontiguousarray(image, dtype=np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    head = {"token": token, "frame": frame, "index": int(_state["sent"] if index is None else index),
            "shape": list(img.shape),
            "K": np.asarray(K, float).reshape(-1).tolist(),
            "dist": [] if dist is None else np.asarray(dist, float).reshape(-1).tolist(),
            "items": [_item_dict(it) for it in items],
            "T_world_camera": None if T_world_camera is None else np.asarray(T_world_camera, float).reshape(-1).tolist()}
    data = json.dumps(head).encode("utf-8")
    try:
        if _state["sock"] is None:
            _state["sock"] = socket.create_connection((host, port), timeout=2.0)
        _state["sock"].sendall(struct.pack("!II", len(data), img.nbytes) + data + img.tobytes())
    except OSError:
        _state["broken"] = True
        return False
    _state["sent"] += 1
    return True


# ------------------------------------------------------------------------------------------ wire format

def _item_dict(item: Any) -> dict:
    from surgapp.plugin.visuals import Overlay2D, Text
    if not isinstance(item, (Overlay2D, Text)):
        raise TypeError(f"a worker preview carries Overlay2D and Text items only, not {type(item).__name__}")
    return {"type": type(item).__name__, **dataclasses.asdict(item)}


def _item(d: dict, camera: str) -> Any:
    from surgapp.plugin.visuals import Overlay2D, Text
    kind = d.pop("type", None)
    key = PREFIX + str(d.pop("key", "item"))
    if kind == "Overlay2D":
        d.pop("camera", None)
        return Overlay2D(key=key, camera=camera, points=tuple(tuple(p) for p in d.get("points", ())),
                         lines=tuple(tuple(tuple(p) for p in line) for line in d.get("lines", ())),
                         color=tuple(d.get("color", (0, 255, 0))), label=str(d.get("label", "")))
    if kind == "Text":
        return Text(key=key, text=str(d.get("text", "")), position=tuple(d.get("position", (10, 10))),
                    color=tuple(d.get("color", (1.0, 1.0, 1.0))), size=int(d.get("size", 18)))
    raise ValueError(f"unknown preview item type {kind!r}")


def _read_exact(sock: socket.socket, n: int) -> bytes | None:
    chunks, got = [], 0
    while got < n:
        chunk = sock.recv(min(n - got, 1 << 20))
        if not chunk:
            return None
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def _read_message(sock: socket.socket) -> tuple[dict, np.ndarray] | None:
    sizes = _read_exact(sock, 8)
    if sizes is None:
        return None
    n_head, n_img = struct.unpack("!II", sizes)
    if n_head > MAX_HEADER or n_img > MAX_IMAGE:
        raise ValueError("preview message too large")
    raw = _read_exact(sock, n_head)
    data = _read_exact(sock, n_img)
    if raw is None or data is None:
        return None
    head = json.loads(raw)
    shape = tuple(int(v) for v in head["shape"])
    if int(np.prod(shape)) != n_img:
        raise ValueError("preview image size does not match its shape")
    return head, np.frombuffer(data, np.uint8).reshape(shape)
