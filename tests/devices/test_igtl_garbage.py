"""A peer that sends garbage over OpenIGTLink: one clear device error, no traceback flood, no huge allocation.

The garbage servers listen on 127.0.0.1 only and stop by themselves after a few seconds."""

from __future__ import annotations

import resource
import socket
import struct
import threading
import time

import numpy as np
import pytest

pytest.importorskip("pyigtl")

from surgapp.devices.factory import DeviceEnv, open_device  # noqa: E402
from surgapp.errors import DeviceError  # noqa: E402
from surgapp.frames import FrameRegistry  # noqa: E402


def _serve(payload, seconds: float = 4.0) -> int:
    """A loopback TCP server that sends ``payload(conn_index)`` to every client that connects, for ``seconds``."""
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    srv.settimeout(0.1)
    port = srv.getsockname()[1]

    def loop() -> None:
        end, n = time.monotonic() + seconds, 0
        while time.monotonic() < end:
            try:
                conn, _ = srv.accept()
            except socket.timeout:
                continue
            try:
                conn.sendall(payload(n))
                time.sleep(0.05)
            except OSError:
                pass
            finally:
                conn.close()
                n += 1
        srv.close()

    threading.Thread(target=loop, daemon=True).start()
    return port


def _env() -> DeviceEnv:
    return DeviceEnv(frames=FrameRegistry(), clock=time.monotonic, seed=0)


def _huge_header(n: int) -> bytes:
    return struct.pack("> H 12s 20s II Q Q", 1, b"IMAGE", b"Video", 0, 0, 4 << 30, 0)


def test_random_bytes_give_one_error_naming_the_peer(capfd):
    rng = np.random.default_rng(5)
    port = _serve(lambda n: rng.integers(0, 256, 64 * 1024, dtype=np.uint8).tobytes())
    t = open_device("t", "tracker", {"backend": "igtl", "port": port, "tools": ["ToolToTracker"]}, _env()).open()
    try:
        with pytest.raises(DeviceError, match=rf"malformed messages? from 127\.0\.0\.1:{port}") as err:
            t.read(timeout=1.5)
        assert "invalid data" in str(err.value)
    finally:
        t.close()
    out, errout = capfd.readouterr()
    assert "Traceback" not in out + errout
    assert (out + errout).count("\n") <= 3  # a warning line at most, never thousands


def test_a_header_claiming_4_gib_is_refused_without_allocating_it():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    port = _serve(_huge_header)
    cam = open_device("cam", "camera", {"backend": "igtl", "port": port, "device_name": "Video",
                                        "approximate_intrinsics": True}, _env())
    try:
        with pytest.raises(DeviceError, match=r"claims a 4096 MiB body"):
            cam.open()
            cam.grab(timeout=1.5)
    finally:
        cam.close()
    grown_mib = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mib < 200, f"peak memory grew by {grown_mib:.0f} MiB"
