"""``surgapp gui [SESSION] [--run] [--screenshot PATH]``: start the desktop application.

Without a display it says how to get one (exit 2) instead of letting Qt abort.  With ``--run`` the
session starts at once; with ``--screenshot`` the whole window is saved when the run ends and the
application exits with the run's status code (0 completed, 1 failed, 130 cancelled, 2 bad input).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path
from typing import Sequence

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_CANCELLED = 0, 1, 2, 130
STATUS_EXIT = {"completed": EXIT_OK, "failed": EXIT_FAILED, "cancelled": EXIT_CANCELLED}

NO_DISPLAY = """surgapp gui: no display (DISPLAY and WAYLAND_DISPLAY are unset{platform}), so the window cannot open.
  - on a machine without a screen, run it under a virtual X server:
        xvfb-run -a -s "-screen 0 1600x1000x24" surgapp gui {args}
    (Debian/Ubuntu: sudo apt-get install xvfb xauth libxcb-cursor0 libxkbcommon-x11-0 libxcb-icccm4
     libxcb-keysyms1 libxcb-image0 libxcb-render-util0 libxcb-xinerama0 libxcb-shape0)
  - over ssh, forward X: ssh -X host, then surgapp gui {args}
  - for batch work without any window: surgapp run SESSION (AR frames via [output] ar_frames = true)"""


#: Qt platforms that have no OpenGL surface for VTK's views (VTK then fails to create shaders).
NO_GL_PLATFORMS = ("offscreen", "minimal", "vnc")


def has_display() -> bool:
    """A screen Qt + VTK can draw on: X11, Wayland, or an explicitly chosen GL-capable Qt platform."""
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return True
    platform = os.environ.get("QT_QPA_PLATFORM", "").split(":")[0].strip().lower()
    return bool(platform) and platform not in NO_GL_PLATFORMS


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="surgapp gui", description="The surgapp desktop application.")
    p.add_argument("session", nargs="?", help="a session name (sessions/NAME.toml) or a .toml path to open")
    p.add_argument("--run", action="store_true", help="start the session's run at once")
    p.add_argument("--screenshot", type=Path, metavar="PATH",
                   help="with --run: save a PNG of the whole window when the run ends, then exit")
    p.add_argument("--overwrite", action="store_true", help="let --screenshot replace an existing file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a session value (TOML), as for surgapp run")
    p.add_argument("--out", type=Path, metavar="DIR", help="run folder (new or empty)")
    p.add_argument("--size", default="1600x1000", metavar="WxH", help="window size with --screenshot")
    return p.parse_args(list(argv))


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point for ``surgapp gui ...``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
        return int(exc.code or 0)
    problem = _check_args(args)
    if problem:
        print(f"surgapp gui: {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not has_display():
        qpa = os.environ.get("QT_QPA_PLATFORM")
        note = f"; QT_QPA_PLATFORM={qpa} gives VTK no OpenGL surface" if qpa else ""
        print(NO_DISPLAY.format(args=" ".join(argv) or "[SESSION]", platform=note), file=sys.stderr)
        return EXIT_BAD_INPUT
    return _run_app(args)


def _check_args(args: argparse.Namespace) -> str:
    if args.screenshot is not None:
        if not args.run:
            return "--screenshot needs --run (the screenshot is taken when the run ends)"
        if args.session is None:
            return "--run needs a SESSION"
        if args.screenshot.suffix.lower() != ".png":
            return f"--screenshot {args.screenshot}: expected a .png path"
        if args.screenshot.exists() and not args.overwrite:
            return f"--screenshot {args.screenshot}: already exists; pass --overwrite or choose another name"
    if args.run and args.session is None:
        return "--run needs a SESSION"
    try:
        w, h = (int(v) for v in args.size.lower().split("x"))
        if w < 400 or h < 300:
            raise ValueError
    except ValueError:
        return f"--size {args.size!r}: expected WIDTHxHEIGHT of at least 400x300, e.g. 1600x1000"
    return ""


def _run_app(args: argparse.Namespace) -> int:
    from PySide6.QtCore import QTimer
    from PySide6.QtWidgets import QApplication

    from surgapp.gui.main_window import MainWindow
    from surgapp.gui.theme import apply_dark_theme

    app = QApplication.instance() or QApplication(["surgapp"])
    app.setApplicationName("surgapp")
    app.setOrganizationName("surgapp")
    apply_dark_theme(app)
    headless = args.screenshot is not None
    win = MainWindow(run_out=args.out, interactive=not headless)
    if headless:
        w, h = (int(v) for v in args.size.lower().split("x"))
        win.resize(w, h)
    else:
        win.restore_settings()
    if args.session:
        if not win.load_session(args.session, args.overrides):
            print(f"surgapp gui: {win.session_info.text()}".replace("<span style='color:#ff6b6b'>", "")
                  .replace("</span>", ""), file=sys.stderr)
            if args.run:
                win.close()
                return EXIT_BAD_INPUT
    code = {"value": EXIT_OK}

    def finished(outcome: object) -> None:
        if outcome is None:  # the run could not start (a bad [sim] table or device parameter)
            code["value"] = EXIT_BAD_INPUT
            print(f"surgapp gui: run could not start: {win.last_error}", file=sys.stderr)
        else:
            status = getattr(outcome, "status", "failed")
            code["value"] = EXIT_BAD_INPUT if getattr(outcome, "error_kind", None) == "config" else \
                STATUS_EXIT.get(status, EXIT_FAILED)
            print(f"surgapp gui: run {status}" + (f": {outcome.error}" if outcome.error else "")
                  + f" ({outcome.run_dir})", file=sys.stderr if status != "completed" else sys.stdout)
        if headless:
            QTimer.singleShot(300, shoot_and_quit)

    def shoot_and_quit() -> None:
        app.processEvents()
        path = win.screenshot(args.screenshot)
        print(f"screenshot saved: {path}")
        win.close()
        app.quit()

    win.run_finished.connect(finished)

    def interrupted(signum: int, frame: object) -> None:  # Ctrl-C in the terminal: stop the run, close
        code["value"] = EXIT_CANCELLED
        print("surgapp gui: interrupted; stopping the run and closing", file=sys.stderr)
        QTimer.singleShot(0, lambda: (win.close(), app.quit()))

    previous = signal.signal(signal.SIGINT, interrupted)  # Qt's loop would otherwise swallow it in a slot
    win.show()
    if args.run:
        def start() -> None:
            if not win.start_run():
                print(f"surgapp gui: {win.last_error}", file=sys.stderr)
                code["value"] = EXIT_BAD_INPUT
                win.close()
                app.quit()
        QTimer.singleShot(200, start)
    try:
        app.exec()
    finally:
        signal.signal(signal.SIGINT, previous)
    return code["value"]
