"""The main window: plugins listed, field errors, a run to completion, Stop, errors as dialogs, settings."""

from __future__ import annotations

import json
import sys
import textwrap

import cv2
import numpy as np
import pytest
from PySide6.QtCore import Qt

pytestmark = pytest.mark.gui


def test_window_lists_plugins_and_sessions(window) -> None:
    assert window.plugin_names() == ["tiny"]
    sessions = [window.session_combo.itemText(i) for i in range(window.session_combo.count())]
    assert "tiny-sim  (tiny)" in sessions and "tiny-long  (tiny)" in sessions
    assert not window.act_run.isEnabled()  # nothing loaded yet


def test_bad_parameter_shows_its_error_at_the_field(window, qtbot) -> None:
    assert window.load_session("tiny-sim")
    assert window.act_run.isEnabled()
    field = window.params_form.fields["frames"]
    assert field.editor.text() == "12"  # the session's value, not the default
    field.editor.setText("abc")
    assert field.error.isVisible() and "expected an integer" in field.error.text()
    assert not window.act_run.isEnabled()
    field.editor.setText("0")
    assert field.error.isVisible() and "below the minimum 1" in field.error.text()
    delay = window.params_form.fields["delay"]
    qtbot.keyClicks(delay.editor, "9")  # 0.01 -> 0.019 is fine, then make it too large
    assert not delay.error.isVisible()
    delay.editor.setText("7.5")
    assert "above the maximum 5.0" in delay.error.text()
    field.editor.setText("3")
    delay.editor.setText("0")
    assert not field.error.isVisible() and not delay.error.isVisible()
    assert window.act_run.isEnabled()
    assert window.current_overrides() == ["params.frames=3", "params.delay=0.0"]


def test_short_run_completes_and_screenshot_is_not_blank(window, qtbot, tmp_path) -> None:
    assert window.load_session("tiny-sim")
    with qtbot.waitSignal(window.run_finished, timeout=120_000) as sig:
        assert window.start_run()
        assert window.worker is not None and not window.act_run.isEnabled() and window.act_stop.isEnabled()
    outcome = sig.args[0]
    assert outcome.status == "completed", outcome.error
    info = json.loads((outcome.run_dir / "run.json").read_text())
    assert info["status"] == "completed" and info["metrics"]["frames"] == 12
    assert window.results_panel.metrics.rowCount() == 2
    tabs = [window.results_panel.tabs.tabText(i) for i in range(window.results_panel.tabs.count())]
    assert "trajectory" in tabs and "series" in tabs  # the artifact PNG and the x series, in matplotlib
    assert {"world", "camera", "table", "tool"} <= set(window.frames_panel._items)
    assert window.runs_panel.count() >= 1
    assert window.act_run.isEnabled() and not window.act_stop.isEnabled()

    shot = window.screenshot(tmp_path / "shot.png")
    img = cv2.imread(str(shot))
    assert img.shape[:2] == (window.height(), window.width())
    assert img.std() > 20  # not a blank window
    # the AR view shows the camera image (the plugin's 60 / 150 grey checkerboard), not GL black
    view = window.ar_view
    tl = view.mapTo(window, view.rect().topLeft())
    ar = img[tl.y(): tl.y() + view.height(), tl.x(): tl.x() + view.width()]
    grey = ar[(np.abs(ar.astype(int) - ar[..., :1]).max(axis=2) < 3)][:, 0]
    assert np.mean(np.abs(grey - 60) < 4) > 0.05 and np.mean(np.abs(grey - 150) < 4) > 0.05
    # and the world view is drawn (gradient background, not black)
    wv = window.world_view
    tl = wv.mapTo(window, wv.rect().topLeft())
    assert img[tl.y() + 5: tl.y() + wv.height() - 5, tl.x() + 5: tl.x() + wv.width() - 5].mean() > 15


def test_ar_frames_are_written_offscreen_during_a_gui_run(window, qtbot) -> None:
    """output.ar_frames renders on the writer's thread (EGL) while the window renders on the GUI thread."""
    assert window.load_session("tiny-ar")
    with qtbot.waitSignal(window.run_finished, timeout=120_000) as sig:
        window.start_run()
    outcome = sig.args[0]
    assert outcome.status == "completed", outcome.error
    pngs = sorted(p.name for p in (outcome.run_dir / "artifacts" / "ar_frames").glob("*.png"))
    assert pngs == ["ar_000000.png", "ar_000004.png", "ar_000008.png"]
    img = cv2.imread(str(outcome.run_dir / "artifacts" / "ar_frames" / "ar_000004.png"))
    assert img.shape == (480, 640, 3) and img.std() > 20


def test_stop_cancels_and_the_run_is_recorded_cancelled(window, qtbot) -> None:
    assert window.load_session("tiny-long")
    window.activateWindow()
    qtbot.waitUntil(window.isActiveWindow, timeout=5000)
    with qtbot.waitSignal(window.run_finished, timeout=60_000) as sig:
        window.start_run()
        qtbot.waitUntil(lambda: window.worker is not None and window.worker.progress.state()[1] >= 3, timeout=60_000)
        qtbot.keyClick(window, Qt.Key.Key_Escape)  # the Stop shortcut
    outcome = sig.args[0]
    assert outcome.status == "cancelled"
    assert json.loads((outcome.run_dir / "run.json").read_text())["status"] == "cancelled"
    assert window.error_dialog is None  # cancelling is not an error


def test_failure_is_a_dialog_with_the_message_and_the_traceback_goes_to_the_log(window, qtbot) -> None:
    assert window.load_session("tiny-sim")
    window.params_form.fields["fail"].editor.setChecked(True)
    with qtbot.waitSignal(window.run_finished, timeout=120_000) as sig:
        window.start_run()
    assert sig.args[0].status == "failed"
    dialog = window.error_dialog
    assert dialog is not None and dialog.isVisible()
    assert "failed on purpose" in dialog.text() and "Traceback" not in dialog.text()
    window.log_panel.pull()
    assert "Traceback" in window.log_panel.text()


def test_settings_remember_the_last_session(qtbot, catalog, session_dir, settings) -> None:
    from surgapp.gui.main_window import MainWindow
    a = MainWindow(catalog=catalog, settings=settings, session_dirs_=[session_dir])
    qtbot.addWidget(a)
    a.load_session("tiny-long")
    a.save_settings()
    b = MainWindow(catalog=catalog, settings=settings, session_dirs_=[session_dir])
    qtbot.addWidget(b)
    b.restore_settings()
    assert b.cfg is not None and b.cfg.name == "tiny-long"


def test_plugin_panel_is_docked_and_gets_results(qtbot, tmp_path, monkeypatch, session_dir, settings) -> None:
    (tmp_path / "tiny_panel.py").write_text(textwrap.dedent("""
        from PySide6.QtWidgets import QLabel
        class Panel(QLabel):
            def __init__(self, parent):
                super().__init__("tiny panel", parent)
                self.results = None
                self.scenes = 0
            def update_results(self, results):
                self.results = results
            def update_scene(self, scene):
                self.scenes += 1
        def make(parent):
            return Panel(parent)
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    from surgapp.plugin.discovery import Catalog
    from surgapp.gui.main_window import MainWindow
    base = _catalog_plugin()

    class Paneled(base):
        panel = "tiny_panel:make"

    win = MainWindow(catalog=Catalog.of(Paneled), settings=settings, session_dirs_=[session_dir])
    qtbot.addWidget(win)
    win.show()
    assert win.load_session("tiny-sim")
    assert win.plugin_panel is not None and win.plugin_panel.text() == "tiny panel"
    with qtbot.waitSignal(win.run_finished, timeout=120_000):
        win.start_run()
    assert win.plugin_panel.results["x"] and win.plugin_panel.scenes > 0


def _catalog_plugin():
    for name, mod in list(sys.modules.items()):
        if hasattr(mod, "TinyPlugin") and hasattr(mod, "SESSION"):
            return mod.TinyPlugin
    raise RuntimeError("the tests/gui conftest is not loaded")


def test_frames_panel_shows_source_and_age_and_marks_stale_edges(qtbot) -> None:
    from surgapp.frames import FrameRegistry
    from surgapp.gui.panels import FramesPanel
    now = {"t": 10.0}
    reg = FrameRegistry(clock=lambda: now["t"])
    reg.set("world", "camera", np.eye(4), static=True, source="calibration")
    reg.set("world", "tracker", np.eye(4), source="ndi", stamp=9.9)
    reg.set("tracker", "tool", np.eye(4), source="ndi", stamp=7.0)
    panel = FramesPanel(stale_after=1.0)
    qtbot.addWidget(panel)
    panel.refresh(reg)
    items = panel._items
    assert items["tool"].parent() is items["tracker"] and items["tracker"].parent() is items["world"]
    assert items["tool"].text(1) == "ndi" and items["tool"].text(2) == "3.0 s"
    assert items["tracker"].text(2) == "100 ms" and items["camera"].text(2) == "static"
    assert panel.stale == {"tool"}
    now["t"] = 12.0
    panel.refresh(reg)
    assert panel.stale == {"tool", "tracker"}


def test_open_in_rerun_launches_the_viewer_on_the_run_recording(window, qtbot, monkeypatch) -> None:
    import surgapp.gui.main_window as mw
    launched = []
    monkeypatch.setattr(mw, "launch_detached", launched.append)
    window.open_in_rerun()
    assert not launched and "run a session" in window.last_error  # nothing to open yet
    window.error_dialog.close()
    assert window.load_session("tiny-sim")
    window.activateWindow()
    qtbot.waitUntil(window.isActiveWindow, timeout=5000)
    with qtbot.waitSignal(window.run_finished, timeout=120_000) as sig:
        qtbot.keyClick(window, Qt.Key.Key_R, Qt.KeyboardModifier.ControlModifier)  # the Run shortcut
    window.open_in_rerun()
    assert launched and launched[0][-1] == str(sig.args[0].run_dir / "recording.rrd")


def test_device_backend_choice_per_role_becomes_a_whole_table_override(qtbot) -> None:
    from surgapp.devices.factory import BACKENDS
    from surgapp.gui.forms import DevicesForm
    from surgapp.plugin import DeviceRole
    roles = (DeviceRole("camera", "camera"), DeviceRole("tracker", "tracker", optional=True))
    form = DevicesForm(roles, {"camera": {"backend": "sim", "width": 640}})
    qtbot.addWidget(form)
    cam = form.combos["camera"]
    assert [cam.itemData(i) for i in range(cam.count())] == sorted(BACKENDS["camera"])
    assert cam.currentData() == "sim" and form.overrides() == []
    assert form.combos["tracker"].currentData() is None  # optional role, not configured
    cam.setCurrentIndex(cam.findData("playback"))
    assert form.overrides() == ['devices.camera={ backend = "playback" }']
    from surgapp.session.config import parse_override
    assert parse_override(form.overrides()[0]) == (("devices", "camera"), {"backend": "playback"})


def test_choosing_a_plugin_picks_its_session(window) -> None:
    window.plugin_list.setCurrentRow(0)
    assert window.cfg is not None and window.cfg.plugin == "tiny"
    assert set(window.params_form.fields) == {"frames", "delay", "mode", "fail"}
    assert window.params_form.fields["mode"].editor.currentData() == "circle"


def test_the_launched_viewer_has_analytics_off(monkeypatch, tmp_path) -> None:
    import types

    import surgapp.gui.main_window as mw
    from surgapp import telemetry
    calls = []
    monkeypatch.setattr(mw, "subprocess", types.SimpleNamespace(Popen=lambda cmd, **kw: calls.append((cmd, kw))))
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path))
    monkeypatch.delenv(telemetry.OPT_IN_ENV, raising=False)
    mw.launch_detached(["rerun", "x.rrd"])
    (cmd, kw), = calls
    assert cmd == ["rerun", "x.rrd"] and kw["start_new_session"]
    assert kw["env"]["XDG_CONFIG_HOME"] == str(telemetry.config_home({"XDG_CONFIG_HOME": str(tmp_path)}))
