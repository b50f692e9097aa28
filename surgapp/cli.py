"""The ``surgapp`` command: run sessions, list runs and plugins, review recordings, start the GUI.

Exit codes: 0 completed, 1 failed, 2 bad input (one line on stderr, no traceback), 130 cancelled.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import logging
import os
import signal
import sys
from pathlib import Path
from typing import Any, Sequence

from surgapp import __version__
from surgapp.errors import Cancelled, ConfigError, SurgappError

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_CANCELLED = 0, 1, 2, 130
_STATUS_EXIT = {"completed": EXIT_OK, "failed": EXIT_FAILED, "cancelled": EXIT_CANCELLED}


class _Parser(argparse.ArgumentParser):
    """argparse that exits 2 with a one-line message (its default is 2 too, but with the usage block)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_BAD_INPUT, f"surgapp: {message} (see `{self.prog} --help`)\n")


def _build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="surgapp", description="Vision-guided surgical robotics research platform.")
    p.add_argument("--version", action=_VersionAction)
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    r = sub.add_parser("run", help="run a session (sessions/NAME.toml or a path) and record it")
    r.add_argument("session", metavar="NAME|PATH")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a session value with a TOML value: seed=7, params.detector='\"kaze\"'")
    r.add_argument("--out", type=Path, default=None, metavar="DIR", help="run folder (new or empty)")
    r.add_argument("--quiet", "-q", action="store_true", help="no progress bar, only the final line")
    r.add_argument("--check", action="store_true", help="validate the session and print it resolved; do not run")

    ls = sub.add_parser("runs", help="list recorded runs (name, time, status, headline metrics)")
    ls.add_argument("dir", nargs="?", type=Path, default=None, metavar="DIR")

    rv = sub.add_parser("review", help="open a run's recording in the rerun viewer")
    rv.add_argument("run", metavar="RUN", help="a run folder, a recording.rrd, or a session name (its newest run)")
    rv.add_argument("--web", action="store_true", help="serve rerun's web viewer on 127.0.0.1 instead")
    rv.add_argument("--port", type=int, default=9090, help="web viewer port (with --web)")
    rv.add_argument("--grpc-port", type=int, default=9876, help="port serving the recording to the page (with --web)")

    pl = sub.add_parser("plugins", help="list installed plugins, their device roles, and load errors")
    pl.add_argument("--check", action="store_true",
                    help="also import what each plugin's run() needs (slower), to find broken installs")

    g = sub.add_parser("gui", help="start the desktop application", add_help=False)
    g.add_argument("rest", nargs=argparse.REMAINDER)

    t = sub.add_parser("target", help="write a printable calibration target at exact scale (PDF, PNG, SVG)",
                       add_help=False)
    t.add_argument("rest", nargs=argparse.REMAINDER)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    argv_from_process = argv is None
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["gui"]:  # everything after `gui` is the GUI's own command line, --help included
        return cmd_gui(argv[1:])
    if argv[:1] == ["target"]:  # the kinds and their options are the target registry's (surgapp.vision.targets)
        from surgapp.vision.targets import target_command
        try:
            return target_command(argv[1:])
        except ConfigError as exc:
            print(f"surgapp: error: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
    try:
        args = _build_parser().parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a usage error (already printed)
        return exc.code if isinstance(exc.code, int) else EXIT_OK
    try:
        if args.command == "run":
            try:
                return cmd_run(args)
            finally:
                if argv_from_process:
                    _quiet_native_exit()
        if args.command == "runs":
            return cmd_runs(args)
        if args.command == "review":
            return cmd_review(args)
        if args.command == "plugins":
            return cmd_plugins(check=args.check)
        if args.command == "gui":
            return cmd_gui(args.rest)
        _build_parser().print_help()
        return EXIT_BAD_INPUT
    except ConfigError as exc:
        print(f"surgapp: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (KeyboardInterrupt, Cancelled):
        print("surgapp: cancelled", file=sys.stderr)
        return EXIT_CANCELLED
    except SurgappError as exc:  # a device or plugin failure outside a run (e.g. opening the viewer)
        print(f"surgapp: error: {exc}", file=sys.stderr)
        return EXIT_FAILED


# ---- run ------------------------------------------------------------------------------------------
def cmd_run(args: argparse.Namespace) -> int:
    from surgapp.plugin.discovery import discover
    from surgapp.session import load_session, run_session
    cfg = load_session(args.session, args.overrides)
    catalog = discover(only=[cfg.plugin])
    if args.check:
        import tomli_w
        sys.stdout.write(tomli_w.dumps(cfg.to_dict()))
        return EXIT_OK
    _console_logging()
    if not _has_display():
        logging.getLogger("surgapp").info("no display: rendering offscreen")
    # Ctrl-C / SIGINT cancels even when the shell started us with SIGINT ignored (`surgapp run ... &`)
    handlers = _install_signals()
    try:
        with _NativeStdout() as native:
            if not args.quiet and sys.stderr.isatty():
                from surgapp.session.progress import RichProgress
                with RichProgress(cfg.name) as bar:
                    outcome = run_session(cfg, out=args.out, progress=bar, catalog=catalog)
            elif not args.quiet:  # no terminal (nohup, CI): progress as plain lines, at most one a minute
                from surgapp.session.progress_text import TextProgress
                lines = TextProgress(lambda line: print(f"surgapp: {line}", file=sys.stderr, flush=True))
                outcome = run_session(cfg, out=args.out, progress=lines, catalog=catalog)
            else:
                outcome = run_session(cfg, out=args.out, catalog=catalog)
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    native.save(outcome.run_dir / "console.log")
    _print_outcome(outcome, quiet=args.quiet)
    if outcome.status == "failed" and outcome.error_kind == "config":
        return EXIT_BAD_INPUT
    return _STATUS_EXIT.get(outcome.status, EXIT_FAILED)


class _NativeStdout:
    """Keeps what C libraries print during a run (pybullet's and EGL's banners, on file descriptors 1 and 2)
    off the terminal; ``save`` puts it in the run folder's console.log.  Python's ``sys.stderr`` (the progress
    bar, warnings, errors) is pointed at a copy of the terminal's stderr meanwhile, so it still shows.
    A no-op when stdout/stderr are not file descriptors 1 and 2."""

    def __init__(self) -> None:
        self._saved: dict[int, int] = {}
        self._tmp: Any = None
        self._stderr: Any = None
        self._py_stderr: Any = None
        self._handlers: list[logging.StreamHandler] = []

    def __enter__(self) -> "_NativeStdout":
        try:
            if sys.stdout.fileno() != 1 or sys.stderr.fileno() != 2:
                return self
        except (AttributeError, OSError, ValueError):
            return self
        import tempfile
        sys.stdout.flush()
        sys.stderr.flush()
        self._tmp = tempfile.TemporaryFile()
        self._saved = {fd: os.dup(fd) for fd in (1, 2)}
        self._py_stderr = sys.stderr
        self._stderr = open(os.dup(self._saved[2]), "w", buffering=1, encoding=sys.stderr.encoding,
                            errors="backslashreplace")
        sys.stderr = self._stderr
        for h in logging.getLogger().handlers:  # e.g. the console handler made on the old sys.stderr
            if isinstance(h, logging.StreamHandler) and h.stream is self._py_stderr:
                h.setStream(self._stderr)
                self._handlers.append(h)
        for fd in (1, 2):
            os.dup2(self._tmp.fileno(), fd)
        return self

    def __exit__(self, *exc: Any) -> None:
        if not self._saved:
            return
        sys.stdout.flush()
        try:
            import ctypes
            ctypes.CDLL(None).fflush(None)  # C stdio buffers still hold what pybullet printed
        except (OSError, AttributeError):
            pass
        for fd, saved in self._saved.items():
            os.dup2(saved, fd)
            os.close(saved)
        self._saved = {}
        for h in self._handlers:
            h.setStream(self._py_stderr)
        self._handlers = []
        sys.stderr = self._py_stderr
        self._stderr.close()

    def save(self, path: Path) -> None:
        if self._tmp is None:
            return
        self._tmp.seek(0)
        data = self._tmp.read()
        self._tmp.close()
        self._tmp = None
        if data and path.parent.is_dir():
            from surgapp.results.fileio import FileExistsRefused, atomic_write_bytes
            with contextlib.suppress(OSError, FileExistsRefused):  # a plugin's own console.log is kept
                atomic_write_bytes(path, data)


def _quiet_native_exit() -> None:
    """Send file descriptor 1 to /dev/null once the run's last line is out: pybullet's EGL client prints
    "Destroy EGL OpenGL window." when the interpreter exits, after everything surgapp has to say."""
    with contextlib.suppress(OSError, ValueError, AttributeError):
        sys.stdout.flush()
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)
        os.close(devnull)


def _install_signals() -> dict:
    """SIGINT raises KeyboardInterrupt and SIGTERM StopSignal, itself a KeyboardInterrupt (both end the run as
    cancelled); returns the previous handlers.  Signals can only be set from the main thread: elsewhere nothing changes."""
    import threading
    if threading.current_thread() is not threading.main_thread():
        return {}
    return {signal.SIGINT: signal.signal(signal.SIGINT, signal.default_int_handler),
            signal.SIGTERM: signal.signal(signal.SIGTERM, _raise_cancelled)}


def _console_logging() -> None:
    """Plugin warnings and errors on stderr; INFO/DEBUG go only to the run's run.log."""
    root = logging.getLogger()
    if any(getattr(h, "_surgapp_console", False) for h in root.handlers):
        return
    handler = logging.StreamHandler()
    handler._surgapp_console = True  # type: ignore[attr-defined]
    handler.setLevel(logging.WARNING)
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root.addHandler(handler)


def _raise_cancelled(signum: int, frame: object) -> None:
    from surgapp.errors import StopSignal
    raise StopSignal(f"run stopped by signal {signal.Signals(signum).name}")


def _print_outcome(outcome: object, *, quiet: bool) -> None:
    status, run_dir, error = outcome.status, outcome.run_dir, outcome.error  # type: ignore[attr-defined]
    metrics = outcome.metrics  # type: ignore[attr-defined]
    if status == "completed":
        print(f"completed: {run_dir}" + (f"  {_format_metrics(metrics)}" if metrics else ""))
    else:
        print(f"surgapp: {status}: {error or ''} (run folder: {run_dir})".replace(":  (", ": ("), file=sys.stderr)


def _format_metrics(metrics: dict, limit: int = 6) -> str:
    items = []
    for k, v in list(metrics.items())[:limit]:
        items.append(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}")
    more = len(metrics) - limit
    return " ".join(items) + (f" (+{more} more)" if more > 0 else "")


# ---- runs -----------------------------------------------------------------------------------------
def _default_roots() -> list[Path]:
    from surgapp.session.config import REPO_SESSIONS
    roots: list[Path] = []
    for d in (Path.cwd() / "sessions", REPO_SESSIONS):
        if d.is_dir() and d.resolve() not in [r.resolve() for r in roots]:
            roots.append(d)
    return roots


def cmd_runs(args: argparse.Namespace) -> int:
    from surgapp.session.runs import find_runs
    if args.dir is not None and not args.dir.is_dir():
        raise ConfigError(f"{args.dir}: " + ("is a file; give the folder that holds runs" if args.dir.exists()
                                             else "no such folder"))
    roots = [args.dir] if args.dir is not None else _default_roots()
    runs = [r for root in roots for r in find_runs(root)]
    if not runs:
        print(f"no runs in {', '.join(map(str, roots)) or 'sessions/'}; start one with `surgapp run NAME`")
        return EXIT_OK
    rows = [(r.name, r.start.replace("T", " ")[:19], r.status, _format_metrics(r.metrics, 4)
             if r.status == "completed" else (r.error or "")[:60], str(r.path)) for r in runs]
    header = ("NAME", "TIME (UTC)", "STATUS", "METRICS / ERROR", "FOLDER")
    widths = [max(len(str(row[i])) for row in rows + [header]) for i in range(4)]
    for row in [header] + rows:
        print("  ".join(str(c).ljust(w) for c, w in zip(row[:4], widths)) + "  " + row[4])
    return EXIT_OK


# ---- review ---------------------------------------------------------------------------------------
def _has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def cmd_review(args: argparse.Namespace) -> int:
    from surgapp.session.runs import recording_finished, resolve_run
    rrd = resolve_run(args.run, _default_roots()).resolve()
    if not recording_finished(rrd):
        print(f"note: {rrd} was not closed by its run (the run is still going, or its process was killed); it "
              f"holds what was logged until then", file=sys.stderr)
    from surgapp import review
    if args.web:
        return review.serve_web(rrd, web_port=args.port, grpc_port=args.grpc_port)
    if not _has_display():
        print(f"surgapp: no display here (DISPLAY and WAYLAND_DISPLAY are unset), so the rerun viewer cannot open.\n"
              f"  recording: {rrd}\n"
              f"  - copy it to a machine with a screen and rerun-sdk 0.41, then run: rerun {rrd.name}\n"
              f"  - or serve the web viewer here: surgapp review {args.run} --web  (then open the URL it prints, "
              f"{review.web_viewer_url()}; from another machine first: ssh -L 9090:127.0.0.1:9090 "
              f"-L 9876:127.0.0.1:9876 this-host)", file=sys.stderr)
        return EXIT_FAILED
    review.open_viewer(rrd)
    print(f"opening {rrd} in the rerun viewer")
    return EXIT_OK


# ---- plugins --------------------------------------------------------------------------------------
def cmd_plugins(*, check: bool = False) -> int:
    from surgapp.plugin.discovery import SLOW_IMPORT_S, discover
    catalog = discover(check="import" if check else "spec")
    if not catalog.plugins and not catalog.errors:
        print("no plugins installed (entry-point group surgapp.plugins)")
    for name, cls in sorted(catalog.plugins.items()):
        roles = ", ".join(f"{r.role} ({r.kind}{', optional' if r.optional else ''})" for r in cls.devices) or "none"
        print(f"{name}: {cls.title or cls.__name__}" + ("  [BROKEN]" if name in catalog.broken else ""))
        if cls.description:
            print(f"    {cls.description.strip().splitlines()[0]}")
        print(f"    devices: {roles}; params: {', '.join(p.name for p in cls.params) or 'none'}")
        if name in catalog.broken:
            print(f"    broken: {catalog.broken[name]}")
    if catalog.errors:
        print("failed to load:")
        for name, reason in sorted(catalog.errors.items()):
            print(f"  {name}: {reason}")
    slow = {n: t for n, t in catalog.load_s.items() if t > SLOW_IMPORT_S and n in catalog.plugins}
    for name, seconds in sorted(slow.items()):
        print(f"note: {name}'s plugin module took {seconds:.1f} s to import; import its algorithm inside run() "
              f"so listing plugins stays fast", file=sys.stderr)
    return EXIT_OK


# ---- gui ------------------------------------------------------------------------------------------
def cmd_gui(rest: list[str]) -> int:
    if importlib.util.find_spec("PySide6") is None:  # only surgapp.gui imports Qt
        print("surgapp: the GUI needs PySide6: pip install PySide6-Essentials", file=sys.stderr)
        return EXIT_FAILED
    try:
        app = importlib.import_module("surgapp.gui.app")
    except ImportError as exc:
        print(f"surgapp: the GUI is not available in this installation ({exc})", file=sys.stderr)
        return EXIT_FAILED
    return int(app.main(list(rest)) or 0)


class _VersionAction(argparse.Action):
    """--version, with the versions looked up only when asked (reading package metadata is slow)."""

    def __init__(self, option_strings: Sequence[str], dest: str, **kw: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, help="show the versions and exit")

    def __call__(self, parser: argparse.ArgumentParser, *args: Any) -> None:
        print(_version_text())
        parser.exit(0)


def _version_text() -> str:
    import importlib.metadata as md
    try:
        rerun = md.version("rerun-sdk")
    except md.PackageNotFoundError:
        rerun = "not installed"
    return f"surgapp {__version__} (rerun-sdk {rerun}, Python {sys.version.split()[0]})"


if __name__ == "__main__":
    sys.exit(main())
