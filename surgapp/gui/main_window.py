"""The surgapp main window: AR camera view in the centre, session and parameters on the left, the world
view and frame tree on the right, results / log / recent runs below, run control in the toolbar.

Runs execute on a worker thread (``surgapp.gui.worker``).  The AR view takes the newest VisualSink
snapshot as the plugin publishes it and prepares it on its own thread (``surgapp.gui.ar_view``); a
30 Hz QTimer redraws the 3D world view and the panels when the registry or the scene changed.
"""

from __future__ import annotations

import importlib
import logging
import shutil
import subprocess
import time
import tomllib
from pathlib import Path
from typing import Any

from PySide6.QtCore import QByteArray, QSettings, Qt, QTimer, Signal
from PySide6.QtGui import QAction, QKeySequence
from PySide6.QtWidgets import (QComboBox, QDockWidget, QFileDialog, QGroupBox, QLabel, QListWidget,
                               QListWidgetItem, QMainWindow, QMessageBox, QProgressBar, QScrollArea, QSizePolicy,
                               QToolBar, QVBoxLayout, QWidget)

from surgapp.errors import ConfigError
from surgapp.gui.forms import DevicesForm, ParamsForm
from surgapp.gui.panels import FramesPanel, LogPanel, QueueLogHandler, ResultsPanel, RunsPanel
from surgapp.gui.ar_view import ARView
from surgapp.gui.vtk_views import WorldView, composite_grab
from surgapp.gui.worker import RunWorker
from surgapp.plugin.visuals import Scene, VisualSink
from surgapp.telemetry import rerun_command

log = logging.getLogger("surgapp.gui")

REFRESH_HZ = 30
WORLD_EVERY = 3  # the 3D world view redraws at most at 10 Hz (software GL on a CI machine is slow)
PANELS_EVERY = 6  # frames tree and progress text at 5 Hz
RENDER_DUTY = 0.25  # while a run is going, the world view may take at most this share of the GUI thread
# While camera images stream (one painted this recently, s), the world view redraws right after an AR paint
# and at most STREAM_WORLD_HZ: its redraw blocks the GUI thread (20-40 ms on software GL, textured targets
# half of it), so each one can cost the AR view a camera frame.
STREAMING_S = 0.25
STREAM_WORLD_HZ = 2.0


def session_dirs() -> list[Path]:
    """Where session files are looked for: ./sessions, then the repository's sessions/."""
    from surgapp.session.config import REPO_SESSIONS
    out: list[Path] = []
    for d in (Path.cwd() / "sessions", REPO_SESSIONS):
        if d.resolve() not in [o.resolve() for o in out]:
            out.append(d)
    return out


def list_sessions(dirs: list[Path]) -> list[tuple[Path, str]]:
    """(path, plugin) of every readable session file in ``dirs``; unreadable ones get plugin '?'."""
    out = []
    for d in dirs:
        for f in sorted(d.glob("*.toml")) if d.is_dir() else []:
            try:
                plugin = str(tomllib.loads(f.read_text(encoding="utf-8")).get("plugin", "?"))
            except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
                plugin = "?"
            out.append((f, plugin))
    return out


def launch_detached(cmd: list[str]) -> None:
    """Start a program (the rerun viewer) that outlives this window, with rerun's analytics off unless the
    user opted in (``surgapp.telemetry``)."""
    from surgapp.telemetry import rerun_env
    subprocess.Popen(cmd, env=rerun_env(), start_new_session=True)


class MainWindow(QMainWindow):
    """The application window.  ``catalog`` and ``settings`` are injectable for tests."""

    run_finished = Signal(object)  # RunOutcome, after the results are shown

    def __init__(self, *, catalog: Any = None, settings: QSettings | None = None,
                 session_dirs_: list[Path] | None = None, run_out: Path | None = None,
                 interactive: bool = True) -> None:
        super().__init__()
        from surgapp.plugin.discovery import discover
        self.catalog = catalog if catalog is not None else discover()
        self.settings = settings if settings is not None else QSettings("surgapp", "surgapp")
        self.session_dirs = session_dirs_ if session_dirs_ is not None else session_dirs()
        self.run_out = run_out
        self.interactive = interactive
        self.setWindowTitle("surgapp")
        self.setObjectName("surgappMain")
        self.setDockOptions(QMainWindow.DockOption.AnimatedDocks | QMainWindow.DockOption.AllowTabbedDocks)

        self.log_handler = QueueLogHandler()
        logging.getLogger().addHandler(self.log_handler)
        logging.getLogger("surgapp").setLevel(logging.INFO)

        self.sink = VisualSink()
        self.frames: Any = None
        self.worker: RunWorker | None = None
        self.cfg: Any = None
        self.session_path: Path | None = None
        self.extra_overrides: list[str] = []
        self.last_outcome: Any = None
        self.last_error: str | None = None
        self.error_dialog: QMessageBox | None = None
        self.plugin_panel: Any = None
        self._plugin_dock: QDockWidget | None = None
        self._dirty = True
        self._closed = False
        self._next_render = 0.0
        self.renders = 0  # world view redraws since the window opened
        self._tick_errors: set[str] = set()
        self._tick = 0
        self._texture_dir: Path | None = None  # the world view's target textures as PNG files
        self._build_views()
        self._unsubs: list[Any] = self._subscribe_views()
        self._build_actions()
        self._build_docks()
        self._build_status()
        self._populate_plugins()
        self._populate_sessions()
        self.timer = QTimer(self)
        self.timer.setInterval(int(1000 / REFRESH_HZ))
        self.timer.timeout.connect(self._on_tick)
        self.timer.start()
        self.resize(1600, 1000)
        self._update_run_enabled()

    # ------------------------------------------------------------------------------------------ layout
    def _build_views(self) -> None:
        centre = QWidget()
        lay = QVBoxLayout(centre)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.setSpacing(0)
        self.ar_title = QLabel("AR camera — no camera")
        self.ar_title.setObjectName("viewTitle")
        self.ar_view = ARView(centre)
        self.ar_view.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Expanding)
        self.ar_view.paint_listeners.append(
            lambda _: QTimer.singleShot(0, lambda: self._refresh_views(after_paint=True)))
        lay.addWidget(self.ar_title)
        lay.addWidget(self.ar_view, 1)
        self.setCentralWidget(centre)
        self.world_view = WorldView()

    def _dock(self, title: str, widget: QWidget, area: Qt.DockWidgetArea, name: str) -> QDockWidget:
        d = QDockWidget(title, self)
        d.setObjectName(name)
        d.setWidget(widget)
        f = QDockWidget.DockWidgetFeature
        d.setFeatures(f.DockWidgetMovable | f.DockWidgetFloatable | f.DockWidgetClosable)
        self.addDockWidget(area, d)
        return d

    def _build_docks(self) -> None:
        # left: plugins, session, parameters, devices
        left = QWidget()
        ll = QVBoxLayout(left)
        ll.setContentsMargins(6, 6, 6, 6)
        self.plugin_list = QListWidget()
        self.plugin_list.setObjectName("pluginList")
        self.plugin_list.setMaximumHeight(130)
        self.plugin_list.currentItemChanged.connect(self._on_plugin_selected)
        gp = QGroupBox("Plugins")
        QVBoxLayout(gp).addWidget(self.plugin_list)
        self.session_combo = QComboBox()
        self.session_combo.setObjectName("sessionCombo")
        self.session_combo.activated.connect(self._on_session_chosen)
        self.session_info = QLabel("")
        self.session_info.setObjectName("sessionInfo")
        self.session_info.setWordWrap(True)
        gs = QGroupBox("Session")
        sl = QVBoxLayout(gs)
        sl.addWidget(self.session_combo)
        sl.addWidget(self.session_info)
        self.params_box = QGroupBox("Parameters")
        QVBoxLayout(self.params_box).setContentsMargins(2, 8, 2, 2)
        self.params_scroll = QScrollArea()
        self.params_scroll.setWidgetResizable(True)
        self.params_scroll.setHorizontalScrollBarPolicy(Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        self.params_box.layout().addWidget(self.params_scroll)
        self.devices_box = QGroupBox("Devices")
        QVBoxLayout(self.devices_box).setContentsMargins(2, 8, 2, 2)
        self.params_form: ParamsForm | None = None
        self.devices_form: DevicesForm | None = None
        ll.addWidget(gp)
        ll.addWidget(gs)
        ll.addWidget(self.params_box, 1)
        ll.addWidget(self.devices_box)
        left.setMinimumWidth(340)
        self.dock_session = self._dock("Session", left, Qt.DockWidgetArea.LeftDockWidgetArea, "dockSession")

        # right: world view above the frame tree
        self.frames_panel = FramesPanel()
        self.dock_world = self._dock("3D world", self.world_view, Qt.DockWidgetArea.RightDockWidgetArea, "dockWorld")
        self.dock_frames = self._dock("Frames", self.frames_panel, Qt.DockWidgetArea.RightDockWidgetArea, "dockFrames")
        self.world_view.setMinimumSize(360, 280)

        # bottom: results, log, recent runs (tabbed)
        self.results_panel = ResultsPanel()
        self.log_panel = LogPanel(self.log_handler)
        self.runs_panel = RunsPanel()
        self.runs_panel.run_activated.connect(self._show_past_run)
        self.dock_results = self._dock("Results", self.results_panel, Qt.DockWidgetArea.BottomDockWidgetArea,
                                       "dockResults")
        self.dock_log = self._dock("Log", self.log_panel, Qt.DockWidgetArea.BottomDockWidgetArea, "dockLog")
        self.dock_runs = self._dock("Recent runs", self.runs_panel, Qt.DockWidgetArea.BottomDockWidgetArea, "dockRuns")
        self.splitDockWidget(self.dock_results, self.dock_log, Qt.Orientation.Horizontal)
        self.tabifyDockWidget(self.dock_log, self.dock_runs)
        self.dock_log.raise_()
        self.resizeDocks([self.dock_session, self.dock_world], [360, 440], Qt.Orientation.Horizontal)
        self.resizeDocks([self.dock_world, self.dock_frames], [430, 330], Qt.Orientation.Vertical)
        self.resizeDocks([self.dock_results], [260], Qt.Orientation.Vertical)
        self.resizeDocks([self.dock_results, self.dock_log], [900, 700], Qt.Orientation.Horizontal)
        self.runs_panel.refresh(self.session_dirs)

    def _build_actions(self) -> None:
        tb = QToolBar("Run")
        tb.setObjectName("toolbarRun")
        tb.setMovable(False)
        self.addToolBar(tb)
        self.act_open = QAction("Open session…", self)
        self.act_open.setShortcut(QKeySequence.StandardKey.Open)
        self.act_open.triggered.connect(self._open_session_file)
        self.act_run = QAction("▶  Run", self)
        self.act_run.setShortcut(QKeySequence("Ctrl+R"))
        self.act_run.setToolTip("Run the session (Ctrl+R)")
        self.act_run.triggered.connect(self.start_run)
        self.act_stop = QAction("■  Stop", self)
        self.act_stop.setShortcuts([QKeySequence("Esc"), QKeySequence("Ctrl+.")])
        self.act_stop.setToolTip("Stop the run (Esc, Ctrl+.)")
        self.act_stop.triggered.connect(self.stop_run)
        self.act_stop.setEnabled(False)
        self.act_rerun = QAction("Open in rerun", self)
        self.act_rerun.setToolTip("Open the current (or selected past) run's recording in the rerun viewer")
        self.act_rerun.triggered.connect(self.open_in_rerun)
        self.act_reset_view = QAction("Reset 3D view", self)
        self.act_reset_view.triggered.connect(self.world_view.reset_camera)
        self.act_reset_params = QAction("Session values", self)
        self.act_reset_params.setToolTip("Reset the parameter form and devices to the session file's values")
        self.act_reset_params.triggered.connect(lambda: self.session_path and self.load_session(self.session_path))
        self.act_shot = QAction("Screenshot…", self)
        self.act_shot.setShortcut(QKeySequence("Ctrl+Shift+S"))
        self.act_shot.triggered.connect(self._save_screenshot_dialog)
        for a in (self.act_open, self.act_run, self.act_stop, self.act_rerun, self.act_reset_params,
                  self.act_reset_view, self.act_shot):
            tb.addAction(a)
            self.addAction(a)
        tb.widgetForAction(self.act_run).setObjectName("runButton")
        tb.widgetForAction(self.act_stop).setObjectName("stopButton")
        title = QLabel("  surgapp · vision-guided surgical robotics  ")
        title.setStyleSheet("color:#5c6773; font-weight:bold;")
        spacer = QWidget()
        spacer.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Preferred)
        tb.addWidget(spacer)
        tb.addWidget(title)

    def _build_status(self) -> None:
        sb = self.statusBar()
        self.status_label = QLabel("ready")
        self.progress_bar = QProgressBar()
        self.progress_bar.setFixedWidth(260)
        self.progress_bar.setRange(0, 1)
        self.progress_bar.setValue(0)
        self.fps_label = QLabel("")
        self.fps_label.setMinimumWidth(150)
        self.fps_label.setToolTip("camera images the AR view showed in the last second, and how old they were "
                                  "when painted (camera stamp to paint, median)")
        sb.addWidget(self.status_label, 1)
        sb.addPermanentWidget(self.fps_label)
        sb.addPermanentWidget(self.progress_bar)

    # ---------------------------------------------------------------------------------- plugins/sessions
    def _populate_plugins(self) -> None:
        self.plugin_list.clear()
        broken = getattr(self.catalog, "broken", {})
        for name, cls in sorted(self.catalog.plugins.items()):
            item = QListWidgetItem(f"{cls.title or name}  ·  {name}" + ("  (broken)" if name in broken else ""))
            item.setData(Qt.ItemDataRole.UserRole, name)
            item.setToolTip(f"broken: {broken[name]}" if name in broken else (cls.description or "").strip())
            self.plugin_list.addItem(item)
        for name, reason in sorted(self.catalog.errors.items()):
            item = QListWidgetItem(f"{name}  (failed to load)")
            item.setData(Qt.ItemDataRole.UserRole, None)
            item.setToolTip(reason)
            item.setFlags(Qt.ItemFlag.NoItemFlags)
            self.plugin_list.addItem(item)

    def plugin_names(self) -> list[str]:
        return [self.plugin_list.item(i).data(Qt.ItemDataRole.UserRole) for i in range(self.plugin_list.count())
                if self.plugin_list.item(i).data(Qt.ItemDataRole.UserRole)]

    def _populate_sessions(self) -> None:
        self.session_combo.blockSignals(True)
        self.session_combo.clear()
        self.session_combo.addItem("— choose a session —", None)
        for path, plugin in list_sessions(self.session_dirs):
            self.session_combo.addItem(f"{path.stem}  ({plugin})", str(path))
        self.session_combo.blockSignals(False)

    def _on_session_chosen(self, index: int) -> None:
        data = self.session_combo.itemData(index)
        if data:
            self.load_session(Path(data))

    def _open_session_file(self) -> None:
        start = str(self.session_dirs[0]) if self.session_dirs else ""
        path, _ = QFileDialog.getOpenFileName(self, "Open a session file", start, "Session files (*.toml)")
        if path:
            self.load_session(Path(path))

    def _on_plugin_selected(self, item: QListWidgetItem | None, _prev: Any = None) -> None:
        if item is None:
            return
        name = item.data(Qt.ItemDataRole.UserRole)
        if not name or (self.cfg is not None and self.cfg.plugin == name):
            return
        # a plugin without the loaded session: show its schema with defaults; pick its first session if any
        for i in range(self.session_combo.count()):
            data = self.session_combo.itemData(i)
            if data and self.session_combo.itemText(i).endswith(f"({name})"):
                self.session_combo.setCurrentIndex(i)
                self.load_session(Path(data))
                return
        cls = self.catalog.plugins[name]
        self.cfg, self.session_path = None, None
        self._build_forms(cls, cls().defaults(), {})
        self.session_info.setText(f"no session file for <b>{name}</b>: open one (Ctrl+O) to run it")
        self._update_run_enabled()

    def load_session(self, path: Path | str, overrides: list[str] | tuple[str, ...] = ()) -> bool:
        """Load and validate a session file (with ``--set`` overrides); fills the forms.

        False, with the reason shown under the session picker, when the file or an override is invalid.
        """
        from surgapp.session.config import find_session, load_session
        try:
            path = find_session(path, search=self.session_dirs)
            cfg = load_session(path, overrides, catalog=self.catalog, search=self.session_dirs)
        except ConfigError as exc:
            self.session_info.setText(f"<span style='color:#ff6b6b'>{exc}</span>")
            log.error("%s", exc)
            self._update_run_enabled()
            return False
        self.cfg, self.session_path = cfg, Path(path)
        self.extra_overrides = list(overrides)
        idx = self.session_combo.findData(str(path))
        if idx < 0:
            self.session_combo.addItem(f"{Path(path).stem}  ({cfg.plugin})", str(path))
            idx = self.session_combo.count() - 1
        self.session_combo.setCurrentIndex(idx)
        cls = self.catalog.get(cfg.plugin)
        for i in range(self.plugin_list.count()):
            if self.plugin_list.item(i).data(Qt.ItemDataRole.UserRole) == cfg.plugin:
                self.plugin_list.blockSignals(True)
                self.plugin_list.setCurrentRow(i)
                self.plugin_list.blockSignals(False)
        try:
            self._build_forms(cls, cfg.params, cfg.devices)
        except Exception as exc:  # noqa: BLE001 - an unexpected parameter shape must not close the window
            log.exception("cannot build the parameter form of %s", cfg.plugin)
            self.session_info.setText(f"<span style='color:#ff6b6b'>cannot show the parameters of {cfg.plugin}: "
                                      f"{type(exc).__name__}: {exc}</span>")
            return False
        desc = cfg.description or cls.description or ""
        self.session_info.setText(f"<b>{cfg.name}</b> · plugin <b>{cfg.plugin}</b> · seed {cfg.seed}"
                                  + (f"<br>{desc.strip()}" if desc else ""))
        self.setWindowTitle(f"surgapp — {cfg.name}")
        self._load_plugin_panel(cls)
        self._update_run_enabled()
        return True

    def _build_forms(self, cls: Any, params: dict, devices: dict) -> None:
        self.params_form = ParamsForm(tuple(cls.params), params)
        self.params_form.changed.connect(self._update_run_enabled)
        self.params_scroll.setWidget(self.params_form)
        lay = self.devices_box.layout()
        if self.devices_form is not None:
            lay.removeWidget(self.devices_form)
            self.devices_form.deleteLater()
        self.devices_form = DevicesForm(tuple(cls.devices), devices)
        lay.addWidget(self.devices_form)

    def _load_plugin_panel(self, cls: Any) -> None:
        """Import the plugin's Qt panel (``Plugin.panel = "module:factory"``) into a dock; errors to the log."""
        if self._plugin_dock is not None:
            self.removeDockWidget(self._plugin_dock)
            self._plugin_dock.deleteLater()
            self._plugin_dock, self.plugin_panel = None, None
        target = getattr(cls, "panel", None)
        if not target:
            return
        try:
            module, _, attr = target.partition(":")
            factory = getattr(importlib.import_module(module), attr)
            widget = factory(self)
        except Exception as exc:  # noqa: BLE001 - a broken panel must not take the window down
            log.exception("plugin panel %s could not be created", target)
            widget = QLabel(f"panel {target} failed: {type(exc).__name__}: {exc}")
            widget.setWordWrap(True)
        else:
            self.plugin_panel = widget
        self._plugin_dock = self._dock(cls.title or cls.name, widget, Qt.DockWidgetArea.RightDockWidgetArea,
                                       "dockPlugin")
        self.tabifyDockWidget(self.dock_frames, self._plugin_dock)

    # --------------------------------------------------------------------------------------------- run
    def _update_run_enabled(self) -> None:
        running = self.worker is not None
        invalid = bool(self.params_form and self.params_form.errors())
        self.act_run.setEnabled(not running and self.session_path is not None and not invalid)
        self.act_stop.setEnabled(running)
        if invalid and not running:
            self.status_label.setText("fix the highlighted parameters to run")

    def current_overrides(self) -> list[str]:
        """The command line's ``--set`` items, then a ``--set`` for every form field changed from the session."""
        out = list(self.extra_overrides)
        if self.params_form is not None and self.cfg is not None:
            out += self.params_form.overrides(self.cfg.params)
        if self.devices_form is not None:
            out += self.devices_form.overrides()
        return out

    def start_run(self) -> bool:
        """Validate the form against the session and start the run on a worker thread."""
        if self.worker is not None or self.session_path is None:
            return False
        if self.params_form is not None and self.params_form.errors():
            name, msg = next(iter(self.params_form.errors().items()))
            self.show_error("Invalid parameter", f"params.{name}: {msg}")
            return False
        from surgapp.session.config import load_session
        try:
            cfg = load_session(self.session_path, self.current_overrides(), catalog=self.catalog,
                               search=self.session_dirs)
        except ConfigError as exc:
            self.show_error("Invalid session", str(exc))
            return False
        self._reset_views()
        self.worker = RunWorker(cfg, catalog=self.catalog, visuals=self.sink, out=self.run_out)
        self.worker.context_ready.connect(self._on_context, Qt.ConnectionType.QueuedConnection)
        self.worker.finished.connect(self._on_finished, Qt.ConnectionType.QueuedConnection)
        self.worker.crashed.connect(self._on_crashed, Qt.ConnectionType.QueuedConnection)
        self._run_started = time.monotonic()
        self.status_label.setText(f"running {cfg.name} …")
        self.progress_bar.setRange(0, 0)
        log.info("run %s started%s", cfg.name,
                 f" with {', '.join(cfg.overrides)}" if cfg.overrides else "")
        self.worker.start()
        self._update_run_enabled()
        return True

    def stop_run(self) -> None:
        if self.worker is not None:
            self.worker.cancel()
            self.status_label.setText("stopping …")
            log.warning("stop requested")

    def _reset_views(self) -> None:
        for u in self._unsubs:
            u()
        self.sink = VisualSink()  # a fresh scene for each run
        self.world_view.show_world([])
        self._unsubs = self._subscribe_views()
        self.frames = None
        self.results_panel.clear()
        self.results_panel.summary.setText("running …")
        self._dirty = True

    def _subscribe_views(self) -> list[Any]:
        """The AR view follows the sink as the plugin publishes (on the plugin's thread: it only takes the
        newest scene); everything else redraws from the timer when marked dirty."""
        self.ar_view.offer(self.sink.snapshot(), self.frames)
        return [self.sink.subscribe(self._mark_dirty), self.sink.subscribe(self._offer_ar)]

    def _offer_ar(self, scene: Scene) -> None:
        worker = self.worker
        frames = worker.frames if worker is not None and worker.frames is not None else self.frames
        self.ar_view.offer(scene, frames)

    def _on_context(self, ctx: Any) -> None:
        self.frames = ctx.frames
        self._show_world(ctx)
        self._unsubs.append(ctx.frames.subscribe(lambda *_: self._mark_dirty()))
        self._dirty = True

    def _show_world(self, ctx: Any) -> None:
        """The run's robots (URDF link meshes), targets (textured), primitives and camera frusta in the 3D view."""
        import tempfile
        from surgapp.render.world_items import world_items
        if self._texture_dir is None:
            self._texture_dir = Path(tempfile.mkdtemp(prefix="surgapp-gui-textures-"))
        self.world_view.show_world(world_items(ctx.world, dict(ctx.devices), self._texture_dir))

    def _mark_dirty(self, *_: Any) -> None:
        self._dirty = True

    def _on_finished(self, outcome: Any) -> None:
        if self._closed:
            return
        worker, self.worker = self.worker, None
        if worker is not None:
            worker.join(5.0)
        self.last_outcome = outcome
        self._refresh_views(force=True)
        self.log_panel.pull()
        elapsed = time.monotonic() - getattr(self, "_run_started", time.monotonic())
        self.progress_bar.setRange(0, 1)
        self.progress_bar.setValue(1 if outcome.status == "completed" else 0)
        self.status_label.setText(f"{outcome.status} in {elapsed:.1f} s — {outcome.run_dir}")
        self.results_panel.show_outcome(outcome)
        if self.plugin_panel is not None and hasattr(self.plugin_panel, "update_results"):
            try:
                self.plugin_panel.update_results(outcome.results)
            except Exception:  # noqa: BLE001
                log.exception("plugin panel update_results failed")
        self.dock_results.raise_()
        self.runs_panel.refresh(self.session_dirs + ([Path(outcome.run_dir)] if self.run_out else []))
        if outcome.status == "failed":
            self.show_error("Run failed", outcome.error or "the run failed (see the log)")
        self._update_run_enabled()
        self.run_finished.emit(outcome)

    def _on_crashed(self, message: str, tb: str) -> None:
        if self._closed:
            return
        self.worker = None
        if tb:
            log.error("run could not start: %s\n%s", message, tb)
        self.progress_bar.setRange(0, 1)
        self.status_label.setText("run could not start")
        self.results_panel.summary.setText("run could not start")
        self.show_error("Run could not start", message)
        self._update_run_enabled()
        self.run_finished.emit(None)

    def show_error(self, title: str, message: str) -> None:
        """A dialog with the clear message (never a traceback); non-blocking so runs and tests continue."""
        self.last_error = message
        log.error("%s: %s", title, message)
        box = QMessageBox(QMessageBox.Icon.Critical, title, message, QMessageBox.StandardButton.Ok, self)
        box.setModal(False)
        box.show()
        self.error_dialog = box

    # ---------------------------------------------------------------------------------------- refresh
    def _on_tick(self) -> None:
        try:
            self._tick_once()
        except Exception as exc:  # noqa: BLE001 - a drawing fault is logged once per kind, the window goes on
            key = f"{type(exc).__name__}: {exc}"
            if key not in self._tick_errors:
                self._tick_errors.add(key)
                log.exception("view refresh failed")

    def _tick_once(self) -> None:
        self._tick += 1
        self._refresh_views()
        if self._tick % PANELS_EVERY == 0:
            self.log_panel.pull()
            if self.frames is not None:
                self.frames_panel.refresh(self.frames)
            if self.worker is not None:
                total, done, msg = self.worker.progress.state()
                if total > 0:
                    self.progress_bar.setRange(0, total)
                    self.progress_bar.setValue(min(done, total))
                if msg:
                    self.status_label.setText(msg)

    def _refresh_views(self, force: bool = False, after_paint: bool = False) -> None:
        if (self._tick % PANELS_EVERY == 0 and not after_paint) or force:
            self._note_frame(self.sink.snapshot())
        if self._closed or not (self._dirty or force):
            return
        t0 = time.perf_counter()
        streaming = bool(self.ar_view.painted) and time.monotonic() - self.ar_view.painted[-1].at < STREAMING_S
        if not force and (t0 < self._next_render or (streaming and not after_paint) or
                          (not streaming and self._tick % WORLD_EVERY)):
            return  # software GL is slow: back off so the AR view and the run keep their pace
        self._dirty = False
        scene = self.sink.snapshot()
        if force:
            self._offer_ar(scene)
        if self.world_view.isVisible():
            small = self.ar_view.picture_small
            self.world_view.refresh(scene, self.frames, small[0] if small is not None else None)
            self.renders += 1
        if force and self.frames is not None:
            self.frames_panel.refresh(self.frames)
        dt = time.perf_counter() - t0
        if self.worker is not None:
            self._next_render = t0 + max(dt / RENDER_DUTY, 1.0 / STREAM_WORLD_HZ if streaming and not force
                                         else WORLD_EVERY / REFRESH_HZ)
        if self.plugin_panel is not None and hasattr(self.plugin_panel, "update_scene"):
            try:
                self.plugin_panel.update_scene(scene)
            except Exception:  # noqa: BLE001
                log.exception("plugin panel update_scene failed")

    def _note_frame(self, scene: Scene) -> None:
        """The AR title (camera, size, intrinsics, frame) and the status bar's view rate and latency."""
        bg = scene.background
        if bg is not None:
            h, w = bg.image.shape[:2]
            K = bg.K
            self.ar_title.setText(f"AR camera — {scene.camera_frame or bg.frame} · {w}×{h} · "
                                  f"fx {K[0][0]:.1f} fy {K[1][1]:.1f} cx {K[0][2]:.1f} cy {K[1][2]:.1f} · "
                                  f"frame {bg.index}")
        painted = [p for p in self.ar_view.painted if time.monotonic() - p.at <= 1.0]
        ages = sorted(p.latency_s for p in painted if p.latency_s is not None)
        text = f"view {len(painted)} Hz" + (f" · {ages[len(ages) // 2] * 1000:.0f} ms behind" if ages else "")
        # a live camera's pictures come faster than the plugin's overlays: say how often and how old those are
        overlaid = [p for p in painted if p.overlay_index is not None and p.overlay_index != p.index]
        if overlaid:
            old = sorted(p.overlay_age_s for p in overlaid if p.overlay_age_s is not None)
            text += f" · overlays {len({p.overlay_index for p in painted})} Hz" + \
                (f", {old[len(old) // 2] * 1000:.0f} ms old" if old else "")
        self.fps_label.setText(text)

    # ------------------------------------------------------------------------------------------ rerun
    def open_in_rerun(self) -> None:
        run = self.runs_panel.selected_run() if self.runs_panel.hasFocus() else None
        run_dir = Path(run.path) if run is not None else \
            (Path(self.last_outcome.run_dir) if self.last_outcome else None)
        if run_dir is None:
            run = self.runs_panel.selected_run()
            run_dir = Path(run.path) if run is not None else None
        if run_dir is None:
            self.show_error("No run", "run a session or select a past run in Recent runs first")
            return
        rrd = run_dir / "recording.rrd"
        if not rrd.is_file():
            self.show_error("No recording", f"{rrd} does not exist")
            return
        try:
            launch_detached(rerun_command() + [str(rrd)])
        except OSError as exc:
            self.show_error("Cannot start rerun", f"{exc}; install rerun-sdk 0.41 (pip install 'rerun-sdk==0.41.*')")
            return
        log.info("opened %s in the rerun viewer", rrd)

    def _show_past_run(self, run: Any) -> None:
        from surgapp.session.runner import RunOutcome
        import json
        results = {}
        try:
            results = json.loads((Path(run.path) / "results.json").read_text(encoding="utf-8")).get("data", {})
        except (OSError, ValueError):
            pass
        self.results_panel.show_outcome(RunOutcome(run.status, Path(run.path), results, run.metrics, run.error))
        self.dock_results.raise_()

    # ------------------------------------------------------------------------------- settings/closing
    def restore_settings(self) -> None:
        geo = self.settings.value("geometry")
        state = self.settings.value("windowState")
        if isinstance(geo, QByteArray):
            self.restoreGeometry(geo)
        if isinstance(state, QByteArray):
            self.restoreState(state)
        last = self.settings.value("lastSession")
        if last and Path(str(last)).is_file():
            self.load_session(Path(str(last)))

    def save_settings(self) -> None:
        self.settings.setValue("geometry", self.saveGeometry())
        self.settings.setValue("windowState", self.saveState())
        if self.session_path is not None:
            self.settings.setValue("lastSession", str(self.session_path))
        self.settings.sync()

    def screenshot(self, path: Path) -> Path:
        """Save the whole window (VTK views included) as a PNG."""
        from surgapp.results.fileio import atomic_write_bytes
        from PySide6.QtCore import QBuffer, QIODevice
        self._refresh_views(force=True)
        self.ar_view.wait_idle(5.0)
        from PySide6.QtWidgets import QApplication
        QApplication.processEvents()
        pix = composite_grab(self, [self.world_view])
        buf = QBuffer()
        buf.open(QIODevice.OpenModeFlag.WriteOnly)
        pix.save(buf, "PNG")
        return atomic_write_bytes(path, bytes(buf.data()), overwrite=True, backup=False)

    def _save_screenshot_dialog(self) -> None:
        path, _ = QFileDialog.getSaveFileName(self, "Save a screenshot", str(Path.cwd() / "surgapp.png"),
                                              "PNG images (*.png)")  # the dialog confirms replacing a file
        if path:
            saved = self.screenshot(Path(path))  # PNG whatever the name: the dialog confirmed this exact path
            self.status_label.setText(f"screenshot saved: {saved}")

    def closeEvent(self, event: Any) -> None:
        if self._closed:
            return super().closeEvent(event)
        self._closed = True
        if self.worker is not None:
            self.worker.cancel()
            self.worker.join(10.0)
        if self.interactive:
            self.save_settings()
        self.timer.stop()
        for u in self._unsubs:
            u()
        logging.getLogger().removeHandler(self.log_handler)
        self.ar_view.shutdown()
        self.world_view.GetRenderWindow().Finalize()
        if self._texture_dir is not None:
            shutil.rmtree(self._texture_dir, ignore_errors=True)
        super().closeEvent(event)
