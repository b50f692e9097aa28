"""`surgapp review RUN --web` as a person uses it: the printed URL, opened in headless Chromium, shows the
recording (its camera image in the viewer), the bare viewer page does not, and nothing goes to rerun's
analytics server."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

FIXTURES = Path(__file__).parent / "fixtures"
sys.path.insert(0, str(FIXTURES))

from surgapp_testplugin.browser import BrowserUnavailable, Chromium  # noqa: E402

from surgapp.recording import Recorder  # noqa: E402
from surgapp.review import web_viewer_url  # noqa: E402

pytestmark = pytest.mark.slow

MAGENTA_BGR = (255, 0, 255)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _magenta_share(png: bytes) -> float:
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    m = (img[:, :, 0] > 200) & (img[:, :, 1] < 60) & (img[:, :, 2] > 200)
    return float(m.mean())


def _recording(path: Path) -> Path:
    """A run-like recording whose camera image is a flat magenta no viewer chrome has."""
    image = np.zeros((240, 320, 3), np.uint8)
    image[:] = MAGENTA_BGR
    with Recorder(path) as rec:
        for i in range(3):
            rec.set_frame(i)
            rec.log_image("camera/image", image, K=np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]]))
            rec.log_scalar("stats/value", float(i))
    return path


def _first_line(proc: subprocess.Popen, timeout: float) -> str:
    line: list[str] = []
    reader = threading.Thread(target=lambda: line.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout)
    return line[0].strip() if line else ""


def test_the_printed_url_loads_the_recording_in_a_browser(tmp_path):
    rrd = _recording(tmp_path / "recording.rrd")
    web, grpc = _free_port(), _free_port()
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp_path / "config"))
    env.pop("SURGAPP_RERUN_ANALYTICS", None)
    review = subprocess.Popen([sys.executable, "-m", "surgapp.cli", "review", str(rrd), "--web", "--port", str(web),
                               "--grpc-port", str(grpc)], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.DEVNULL, text=True)
    browser = None
    try:
        url = _first_line(review, 90)
        assert url == f"http://127.0.0.1:{web}?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
        assert url == web_viewer_url(web, grpc)
        try:
            browser = Chromium(tmp_path / "profile", net_log=tmp_path / "net.json")
        except BrowserUnavailable as exc:
            pytest.skip(str(exc))
        shot, seconds = browser.shoot_until(url, lambda png: _magenta_share(png) > 0.02, timeout=300)
        (tmp_path / "recording.png").write_bytes(shot)
        assert seconds is not None, f"the recording's image never appeared (last screenshot {tmp_path / 'recording.png'})"
        # the bare page is rerun's welcome screen: no recording, so none of its image
        welcome, _ = browser.shoot_until(f"http://127.0.0.1:{web}", lambda png: False, timeout=max(20.0, seconds))
        assert _magenta_share(welcome) < 0.001
        browser.close()
        net_log = (tmp_path / "net.json").read_text(errors="replace")
        # the page's policy keeps the browser on this machine: no usage report, no web fonts
        assert "127.0.0.1" in net_log
        assert "tel.rerun.io" not in net_log
        assert "fonts.googleapis.com" not in net_log and "fonts.gstatic.com" not in net_log
    finally:
        if browser is not None:
            browser.close()
        review.send_signal(signal.SIGTERM)  # stops the review and, through it, rerun's servers
        assert review.wait(30) == 0
    # nothing listens on either port any more: rerun's web server is gone with the review, and so is the viewer
    # binary the `rerun` wrapper started (it used to be left running, reparented to init).  SO_REUSEADDR lets
    # the probe bind past the browser's connections in TIME_WAIT, never past a listening socket.
    deadline = time.monotonic() + 10
    while True:
        try:
            for port in (web, grpc):
                with socket.socket() as s:
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                    s.bind(("127.0.0.1", port))
            break
        except OSError:
            assert time.monotonic() < deadline, f"port {port} is still served after the review ended"
            time.sleep(0.2)
