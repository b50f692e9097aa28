"""Running a session end to end: a run folder, a recording, the plugin, and an honest run.json.

The run folder holds ``run.json`` (written with status "running" at the start and atomically rewritten
at the end), ``recording.rrd`` (saved as it is logged, so a crash still leaves a readable file),
``results.json`` (when the plugin returned), ``run.log`` and ``artifacts/`` (plots, CSV, report).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import importlib
import importlib.metadata as md
import logging
import os
import platform
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping

import numpy as np

from surgapp.errors import Cancelled, ConfigError
from surgapp.results.fileio import atomic_write_json
from surgapp.session.config import SessionConfig, error_at
from surgapp.session.diskspace import DiskFullError

if TYPE_CHECKING:
    from surgapp.plugin.context import Progress, RunContext
    from surgapp.plugin.discovery import Catalog
    from surgapp.plugin.visuals import VisualSink

COMPLETED, FAILED, CANCELLED, RUNNING = "completed", "failed", "cancelled", "running"
_VERSIONED = ("surgapp", "numpy", "scipy", "opencv-contrib-python-headless", "rerun-sdk", "pybullet", "vtk",
              "scikit-learn", "PySide6-Essentials")
REPO = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class RunOutcome:
    """How a run ended.  ``error_kind`` is "config" when bad input surfaced during the run (CLI exit 2)."""

    status: str
    run_dir: Path
    results: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)
    error: str | None = None
    error_kind: str | None = None


def run_session(cfg: SessionConfig, *, out: Path | None = None, progress: "Progress | None" = None,
                cancel_check: Callable[[], bool] | None = None, visuals: "VisualSink | None" = None,
                catalog: "Catalog | None" = None,
                on_context: Callable[["RunContext"], None] | None = None) -> RunOutcome:
    """Run ``cfg``'s plugin once, recording everything; never raises for what happens inside the run.

    ConfigError is raised only for problems found before the run folder exists (unknown plugin, a
    required device role missing, ``out`` not empty).  ``on_context`` sees the RunContext before the
    plugin runs (the GUI uses it to show the registry and devices live).
    """
    from surgapp.plugin.discovery import discover
    from surgapp.session.heap import hold_mmap_threshold
    from surgapp.session.workers import remove_orphaned_temp_dirs
    remove_orphaned_temp_dirs()  # what an earlier run killed with SIGKILL could not remove itself
    hold_mmap_threshold()  # a long live run's frame buffers go back to the system (no heap creep)
    plugin = (catalog or discover(only=[cfg.plugin])).get(cfg.plugin)()
    _check_roles(cfg, plugin)
    check_out(out)
    setup = _Setup(cfg, plugin)
    try:
        setup.create_devices()
    except ConfigError as exc:
        setup.close()
        where = cfg.path or cfg.name
        raise (exc if str(exc).startswith(f"{where}: ") else error_at(cfg, str(exc))) from None
    except Exception as exc:  # noqa: BLE001 - a backend that cannot even be created: recorded as a failed run
        setup.error = exc
    try:
        run_dir = make_run_dir(cfg, out)
    except BaseException:
        setup.close()
        raise
    try:
        return _Run(cfg, plugin, setup, run_dir, progress, cancel_check, visuals, on_context).execute()
    finally:
        remove_orphaned_temp_dirs()  # the folders of workers a cancelled run terminated


class _Setup:
    """The session clock, registry, device environment and the (not yet opened) devices of one run.

    Built before the run folder exists, so a bad backend parameter or a bad [sim] table is reported as bad
    input without leaving a failed run behind.
    """

    def __init__(self, cfg: SessionConfig, plugin: Any) -> None:
        from surgapp.session.clock import SessionClock, SimClock
        from surgapp.devices.factory import DeviceEnv
        from surgapp.frames import FrameRegistry
        self.cfg, self.plugin = cfg, plugin
        self.clock: Callable[[], float] = SimClock() if cfg.sim is not None else SessionClock()
        self.frames = FrameRegistry(clock=self.clock)
        self.loaded = load_registry_files(cfg, self.frames)
        self.env = DeviceEnv(frames=self.frames, clock=self.clock, seed=cfg.seed, allow_motion=cfg.allow_motion,
                             world_factory=self._make_world if cfg.sim is not None else None,
                             calibrates=frozenset(r.role for r in plugin.devices if not r.needs_calibration))
        self.devices: dict[str, Any] = {}
        self.error: BaseException | None = None

    def _make_world(self) -> Any:
        from surgapp.sim.world import SimWorld
        return SimWorld.from_config(self.cfg.sim, seed=self.cfg.seed, frames=self.frames, clock=self.clock)

    def create_devices(self) -> None:
        from surgapp.devices.factory import open_device
        if self.cfg.sim is not None:
            self.env.world()  # first: a bad [sim] table is reported before any device parameter
        for role in self.plugin.devices:
            if role.role in self.cfg.devices:
                self.devices[role.role] = open_device(role.role, role.kind, self.cfg.devices[role.role], self.env)

    @property
    def world(self) -> Any:
        return self.env._world

    def close(self) -> None:
        """Release the simulation (devices are closed by the run's ExitStack)."""
        world, self.env._world = self.env._world, None
        if world is not None and hasattr(world, "close"):
            world.close()


def load_registry_files(cfg: SessionConfig, frames: Any) -> list[str]:
    """Put the static edges of ``[registry] load`` (calibrations saved with ``registry.save``) into the run's
    registry before any device opens; a device that publishes one of these frames itself (a simulated camera's
    true mount) then leaves the loaded calibration in place.  Returns one line per edge for the log."""
    from surgapp.frames import FrameError
    lines = []
    for path in cfg.registry.get("load", []):
        try:
            infos = frames.load_static(path)
        except FrameError as exc:
            raise error_at(cfg, f"registry.load: {exc}") from None
        lines += [f"registry.load: T_{i.parent}_{i.child} from {path} ({i.source or 'no source'})" for i in infos]
    return lines


def _check_roles(cfg: SessionConfig, plugin: Any) -> None:
    from surgapp.devices.factory import backend_names
    for role in plugin.devices:
        if not role.optional and role.role not in cfg.devices:
            raise ConfigError(f"{cfg.path or cfg.name}: devices.{role.role}: missing; plugin {plugin.name!r} needs a "
                              f"{role.kind}: add a [devices.{role.role}] table with backend = one of "
                              f"{', '.join(backend_names(role.kind))}")


def check_out(out: Path | None) -> None:
    """``--out`` must be a new or an empty folder: a run never overwrites another."""
    if out is None:
        return
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(f"--out {out}: already exists and is not an empty folder; a run never overwrites "
                          f"another, choose a new folder")
    if out.is_dir():
        _check_writable(out, "--out")


def _check_writable(folder: Path, what: str) -> None:
    """Bad input, found before the run: a folder we cannot create files in (permissions, read-only mount).
    Tried for real: mode bits say nothing to root or on read-only filesystems."""
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise ConfigError(f"{what} {folder}: cannot write into this folder ({exc.strerror or exc}); "
                          f"choose a folder you can write") from None


def make_run_dir(cfg: SessionConfig, out: Path | None) -> Path:
    """``out`` (new or empty), else ``sessions/<name>/<UTC timestamp>/``; never reuses a run folder.

    ``sessions/`` is the folder the session file is in when that is a ``sessions`` folder (the repository's,
    or ./sessions), else ./sessions, so ``surgapp runs`` finds every run.
    """
    if out is not None:
        check_out(out)
        out = Path(out)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"--out {out}: cannot create the run folder ({exc.strerror or exc}); "
                              f"choose a folder you can write") from None
        return out
    beside_file = cfg.path is not None and cfg.path.parent.name == "sessions"
    base = (cfg.path.parent if beside_file else Path.cwd() / "sessions") / cfg.name
    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    for n in range(1, 1000):
        candidate = base / (stamp if n == 1 else f"{stamp}-{n}")
        try:
            candidate.mkdir(parents=True, exist_ok=False)
            return candidate
        except FileExistsError:
            continue
        except OSError as exc:
            raise ConfigError(f"{candidate}: cannot create the run folder ({exc.strerror or exc}); "
                              f"pass --out DIR with a folder you can write") from None
    raise ConfigError(f"{base}: cannot find a free run folder name for {stamp}")


class _Run:
    """One run's lifetime; ``execute`` always leaves run.json final and the recording closed."""

    def __init__(self, cfg: SessionConfig, plugin: Any, setup: _Setup, run_dir: Path, progress: Any,
                 cancel_check: Any, visuals: Any, on_context: Any) -> None:
        from surgapp.plugin.context import NullProgress
        from surgapp.plugin.visuals import VisualSink
        from surgapp.session.progress_text import TextProgress
        self.cfg, self.plugin, self.setup, self.run_dir = cfg, plugin, setup, run_dir
        self.cancel_check = cancel_check or (lambda: False)
        self.visuals = visuals if visuals is not None else VisualSink()
        self.on_context = on_context
        self.info: dict = {}
        self.log = logging.getLogger(f"surgapp.run.{cfg.name}")
        # run.log follows the progress whatever shows it, so a long batch run can be watched with tail -f
        self.progress = TextProgress(lambda line: self.log.info("progress: %s", line), progress or NullProgress())

    def execute(self) -> RunOutcome:
        from surgapp.recording import Recorder
        cfg = self.cfg
        (self.run_dir / "artifacts").mkdir(exist_ok=True)
        handler = self._attach_log_file()
        try:
            self._write_start()
            recorder = Recorder(self.run_dir / "recording.rrd", application_id=_app_id(cfg.plugin),
                                recording_id=self.info["run_id"])
        except BaseException:  # e.g. a full disk: nothing ran, release what the setup holds
            self.setup.close()
            self.log.removeHandler(handler)
            handler.close()
            raise
        status, error, kind, tb = FAILED, None, None, None
        results: dict = {}
        metrics: dict = {}
        crash = _CrashLog(self.run_dir / CRASH_LOG)
        try:
            recorder.rec.send_recording_name(f"{cfg.name} {self.info['start']}")
            results, metrics = self._run_plugin(recorder)
            status = COMPLETED
        except (Cancelled, KeyboardInterrupt) as exc:
            status, error = CANCELLED, str(exc) or "run cancelled by the user (Ctrl-C)"
        except ConfigError as exc:
            status, error, kind = FAILED, str(exc), "config"
        except ImportError as exc:  # what run() imports is missing or broken: say so, not just the exception
            status, tb = FAILED, traceback.format_exc()
            error = (f"plugin {cfg.plugin!r} is broken: {type(exc).__name__}: {exc} (`surgapp plugins --check` "
                     f"lists what each plugin needs)")
        except Exception as exc:  # noqa: BLE001 - any plugin fault ends the run as failed, recorded
            status, error, tb = FAILED, _headline(f"{type(exc).__name__}: {exc}"), traceback.format_exc()
        except SystemExit as exc:  # a plugin (or a library it calls) must not end the process mid-run
            status, error, tb = (FAILED, f"plugin {cfg.plugin!r} called sys.exit({exc.code!r}); raise an error "
                                 f"instead", traceback.format_exc())
        finally:
            crash.close()
            status, error = self._finish(recorder, status, error, kind, tb, results, metrics, handler)
        return RunOutcome(status, self.run_dir, results if status == COMPLETED else {}, metrics, error,
                          kind if status == FAILED else None)

    # ---- the run itself --------------------------------------------------------------------------------
    def _run_plugin(self, recorder: Any) -> tuple[dict, dict]:
        from surgapp.plugin.context import RunContext
        cfg, setup = self.cfg, self.setup
        recorder.mirror(setup.frames, "world")
        recorder.mirror_visuals(self.visuals, "world")
        try:
            recorder.send_blueprint(self.plugin.blueprint())
        except Exception as exc:  # noqa: BLE001 - a bad layout must not cost the run; rerun then lays it out
            self.log.warning("plugin %r: its blueprint could not be sent (%s: %s); using rerun's default layout",
                             cfg.plugin, type(exc).__name__, exc)
        recorder.log_text("session", f"run {cfg.name} of plugin {cfg.plugin} started (seed {cfg.seed})")
        for line in cfg.notes:
            self.log.warning("%s", line)
            recorder.log_text("session", line, level="WARN")
        for line in setup.loaded:
            self.log.info("%s", line)
            recorder.log_text("session", line)
        with contextlib.ExitStack() as stack:
            stack.callback(setup.close)
            if setup.error is not None:
                raise setup.error
            ar_writer = self._ar_writer(setup.frames)
            if ar_writer is not None:
                stack.callback(ar_writer.close)
            devices: dict[str, Any] = {}
            if setup.devices:
                self.progress.message("opening devices")
            for role, device in setup.devices.items():
                devices[role] = stack.enter_context(device)
                self.log.debug("opened device %r (%s)", role, cfg.devices[role].get("backend"))
            ctx = RunContext(frames=setup.frames, devices=devices, recorder=recorder,
                             artifacts=self.run_dir / "artifacts", seed=cfg.seed, rng=np.random.default_rng(cfg.seed),
                             log=self.log, progress=self.progress, cancel_check=self.cancel_check,
                             visuals=self.visuals, world=setup.world, session=cfg.to_dict())
            if self.on_context is not None:
                self.on_context(ctx)
            ctx.check_cancelled()
            self.progress.message("running")
            returned = self.plugin.run(ctx, dict(cfg.params))
        return _unpack_results(returned, cfg.plugin)

    def _ar_writer(self, frames: Any) -> Any:
        out = self.cfg.output
        if not out.get("ar_frames"):
            return None
        try:
            module = importlib.import_module("surgapp.render.offscreen")
            cls = module.ARFrameWriter
        except (ImportError, AttributeError) as exc:
            self.log.warning("output.ar_frames is set but the offscreen AR renderer is unavailable (%s); "
                             "no AR frames are written", exc)
            return None
        kwargs = {"every": out["ar_every"]} if "ar_every" in out else {}
        writer = cls(self.run_dir / "artifacts" / "ar_frames", frames, **kwargs)
        writer.attach(self.visuals)
        return writer

    # ---- bookkeeping -------------------------------------------------------------------------------------
    def _attach_log_file(self) -> logging.Handler:
        handler = logging.FileHandler(self.run_dir / "run.log", encoding="utf-8")
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        self.log.addHandler(handler)
        handler.setLevel(logging.DEBUG)
        self.log.setLevel(logging.DEBUG)
        return handler

    def _write_start(self) -> None:
        cfg = self.cfg
        start = _utc_now()
        self.info = {
            "run_id": f"{cfg.name}-{start.replace(':', '').replace('-', '')}",
            "name": cfg.name,
            "plugin": cfg.plugin,
            "plugin_title": getattr(self.plugin, "title", ""),
            "status": RUNNING,
            "seed": cfg.seed,
            "start": start,
            "end": None,
            "duration_s": None,
            "error": None,
            "metrics": {},
            "session_file": str(cfg.path) if cfg.path else None,
            "overrides": list(cfg.overrides),
            "config": _plain(cfg.to_dict()),
            "notes": [*self.cfg.notes, *self.setup.loaded],
            "versions": package_versions(),
            "git_commit": git_commit(),
            "host": {"python": platform.python_version(), "platform": platform.platform(),
                     "node": platform.node(), "pid": os.getpid(), "argv": sys.argv},
        }
        self._t0 = time.monotonic()
        atomic_write_json(self.run_dir / "run.json", self.info)

    def _finish(self, recorder: Any, status: str, error: str | None, kind: str | None, tb: str | None,
                results: dict, metrics: dict, handler: logging.Handler) -> tuple[str, str | None]:
        """Write results, close the recording and rewrite run.json; a failure here turns the run failed."""
        try:
            if status == COMPLETED:
                atomic_write_json(self.run_dir / "results.json",
                                  {"plugin": self.cfg.plugin, "metrics": _jsonable(metrics), "data": results})
        except Exception as exc:  # noqa: BLE001 - e.g. results that are not JSON
            status, error, tb = FAILED, f"cannot write results.json: {type(exc).__name__}: {exc}", traceback.format_exc()
        with contextlib.suppress(Exception):
            recorder.log_text("session", f"run {status}" + (f": {error}" if error else ""),
                              level="INFO" if status == COMPLETED else "ERROR" if status == FAILED else "WARN")
        try:
            recorder.close()
        except Exception as exc:  # noqa: BLE001
            self.log.error("closing the recording failed: %s", exc)
        # INFO: the caller reports the outcome itself; the traceback goes to run.log and run.json only
        self.log.info("run %s%s", status, f": {error}" if error else f": {metrics}")
        if tb:
            self.log.debug("traceback:\n%s", tb)
        self.info.update(status=status, end=_utc_now(), duration_s=round(time.monotonic() - self._t0, 3),
                         error=error, error_kind=kind, metrics=_jsonable(metrics))
        if tb:
            self.info["traceback"] = tb
        try:
            atomic_write_json(self.run_dir / "run.json", self.info, overwrite=True, backup=False)
        except DiskFullError as exc:  # run.json stays "running"; `surgapp runs` says the disk was full
            print(f"surgapp: {exc}", file=sys.stderr)
        self.log.removeHandler(handler)
        handler.close()
        return status, error


CRASH_LOG = "crash.log"


class _CrashLog:
    """Python's fault handler writes a crashing run's traceback (SIGSEGV, SIGABRT in native code) into the run
    folder, where ``surgapp runs`` finds it and marks the run crashed; removed again when the run ends."""

    def __init__(self, path: Path) -> None:
        import faulthandler
        self.path = path
        self._was_enabled = faulthandler.is_enabled()
        try:
            self._file: Any = open(path, "w", encoding="utf-8")
            faulthandler.enable(self._file)
        except OSError:
            self._file = None

    def close(self) -> None:
        import faulthandler
        if self._file is None:
            return
        if self._was_enabled:
            faulthandler.enable(sys.__stderr__)
        else:
            faulthandler.disable()
        self._file.close()
        self._file = None
        with contextlib.suppress(OSError):
            if self.path.stat().st_size == 0:
                self.path.unlink()


def _headline(message: str) -> str:
    """The error message without a traceback some exceptions carry inside it (a worker's, say);
    the full text stays in run.json's ``traceback``."""
    head = message.split("Traceback (most recent call last)", 1)[0].strip()
    return head or message.strip()


def _unpack_results(returned: Any, plugin: str) -> tuple[dict, dict]:
    from surgapp.plugin import Results
    if isinstance(returned, Results):
        if not isinstance(returned.metrics, Mapping) or not isinstance(returned.data, Mapping):
            raise TypeError(f"plugin {plugin!r} returned Results with metrics of type "
                            f"{type(returned.metrics).__name__} and data of type {type(returned.data).__name__}; "
                            f"both must be dicts")
        return dict(returned.data), dict(returned.metrics)
    if isinstance(returned, dict):
        return dict(returned), {}
    raise TypeError(f"plugin {plugin!r} returned {type(returned).__name__}; run() must return surgapp.plugin.Results")


def _plain(obj: Any) -> Any:
    """JSON-ready copy: TOML dates and other non-JSON values become strings."""
    import json

    from surgapp.results.fileio import json_default

    def default(o: Any) -> Any:
        try:
            return json_default(o)
        except TypeError:
            return str(o)
    return json.loads(json.dumps(obj, default=default))


def _jsonable(metrics: dict) -> dict:
    """Headline metrics as scalars (anything else as its text); the JSON writer turns NaN and inf into null."""
    out = {}
    for k, v in metrics.items():
        if isinstance(v, np.generic):
            v = v.item()
        out[str(k)] = v if isinstance(v, (int, float, str, bool, type(None))) else str(v)
    return out


def _utc_now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def package_versions() -> dict[str, str | None]:
    """Installed versions of the packages a result depends on (None when not installed)."""
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in _VERSIONED:
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = None
    return out


def git_commit(repo: Path = REPO) -> dict | None:
    """The repository's commit and whether the tree had changes, or None outside a git checkout."""
    if not (repo / ".git").exists():
        return None
    try:
        head = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip() != ""
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": head, "dirty": dirty}


def _app_id(plugin: str) -> str:
    """rerun's application id for a plugin's runs (rerun accepts letters, digits, '_' and '-')."""
    import re
    return "surgapp-" + re.sub(r"[^A-Za-z0-9_-]", "_", plugin)
