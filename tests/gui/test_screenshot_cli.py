"""``surgapp gui SESSION --run --screenshot PATH`` end to end on the simulated markers session."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import cv2
import pytest

pytestmark = pytest.mark.gui


def test_gui_run_screenshot_exits_with_the_run_status(tmp_path) -> None:
    shot, run = tmp_path / "shot.png", tmp_path / "run"
    cmd = [sys.executable, "-m", "surgapp.cli", "gui", "markers-sim", "--run", "--set", "params.max_frames=4",
           "--screenshot", str(shot), "--out", str(run), "--size", "1280x800"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=dict(os.environ))
    assert out.returncode == 0, out.stderr[-3000:]
    info = json.loads((run / "run.json").read_text())
    assert info["status"] == "completed" and info["overrides"] == ["params.max_frames=4"]
    img = cv2.imread(str(shot))
    assert img.shape[:2] == (800, 1280)
    assert img.std() > 20 and len({tuple(p) for p in img[::16, ::16].reshape(-1, 3)}) > 50  # a real picture
    # an existing screenshot is not replaced without --overwrite
    again = subprocess.run(cmd[:-6] + ["--screenshot", str(shot), "--out", str(tmp_path / "run2")],
                           capture_output=True, text=True, timeout=120)
    assert again.returncode == 2 and "already exists" in again.stderr


def test_gui_bad_session_is_bad_input(tmp_path) -> None:
    out = subprocess.run([sys.executable, "-m", "surgapp.cli", "gui", "no-such-session", "--run", "--screenshot",
                          str(tmp_path / "s.png")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "no session named 'no-such-session'" in out.stderr
    assert "Traceback" not in out.stderr and not (tmp_path / "s.png").exists()


def test_gui_run_that_cannot_start_says_why_and_is_bad_input(tmp_path) -> None:
    session = tmp_path / "bad-sim.toml"
    session.write_text('name = "bad-sim"\nplugin = "markers"\nseed = 1\n[devices.camera]\nbackend = "sim"\n'
                       '[[sim.bodies]]\nname = "t"\nkind = "targett"\n')
    out = subprocess.run([sys.executable, "-m", "surgapp.cli", "gui", str(session), "--run", "--screenshot",
                          str(tmp_path / "s.png"), "--out", str(tmp_path / "run")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr[-3000:]
    assert "run could not start" in out.stderr and "sim.bodies[0].kind: unknown body kind 'targett'" in out.stderr
    assert "Traceback" not in out.stderr and not (tmp_path / "run").exists()


def test_ctrl_c_in_the_terminal_stops_the_run_and_closes(tmp_path) -> None:
    import signal
    import time
    run = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "surgapp.cli", "gui", "markers-sim", "--run", "--set",
                          "params.max_frames=100000", "--out", str(run)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        end = time.monotonic() + 90
        while not (run / "recording.rrd").exists() and time.monotonic() < end and p.poll() is None:
            time.sleep(0.2)
        time.sleep(1.0)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err[-3000:]
    assert "interrupted; stopping the run" in err and "Traceback" not in err
    assert json.loads((run / "run.json").read_text())["status"] == "cancelled"
