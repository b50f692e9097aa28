"""``surgapp gui`` argument handling and the no-display message (no display needed for these)."""

from __future__ import annotations

import os
import subprocess
import sys

from surgapp.gui.app import main

NO_DISPLAY_ENV = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "QT_QPA_PLATFORM")}


def test_without_a_display_it_says_how_to_get_one() -> None:
    out = subprocess.run([sys.executable, "-c", "import sys; from surgapp.gui.app import main; sys.exit(main(['x']))"],
                         env=NO_DISPLAY_ENV, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "no display" in out.stderr and "xvfb-run -a" in out.stderr and "surgapp gui x" in out.stderr
    assert "Traceback" not in out.stderr


def test_the_cli_routes_gui_to_this_main() -> None:
    out = subprocess.run([sys.executable, "-m", "surgapp.cli", "gui", "sess"], env=NO_DISPLAY_ENV,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "xvfb-run" in out.stderr


def test_screenshot_argument_problems_are_bad_input(tmp_path, capsys) -> None:
    assert main(["s", "--screenshot", str(tmp_path / "a.png")]) == 2
    assert "--screenshot needs --run" in capsys.readouterr().err
    assert main(["s", "--run", "--screenshot", str(tmp_path / "a.jpg")]) == 2
    assert "expected a .png" in capsys.readouterr().err
    existing = tmp_path / "b.png"
    existing.write_bytes(b"x")
    assert main(["s", "--run", "--screenshot", str(existing)]) == 2
    assert "already exists; pass --overwrite" in capsys.readouterr().err
    assert existing.read_bytes() == b"x"
    assert main(["--run"]) == 2
    assert "--run needs a SESSION" in capsys.readouterr().err
    assert main(["s", "--size", "10x10"]) == 2
    assert "--size '10x10': expected WIDTHxHEIGHT of at least 400x300" in capsys.readouterr().err


def test_qt_offscreen_platform_is_not_a_display_for_vtk() -> None:
    env = dict(NO_DISPLAY_ENV, QT_QPA_PLATFORM="offscreen")
    out = subprocess.run([sys.executable, "-c", "import sys; from surgapp.gui.app import main; sys.exit(main([]))"],
                         env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "QT_QPA_PLATFORM=offscreen" in out.stderr and "xvfb-run" in out.stderr
