"""The dodecapen panel (GUI only): it follows the plugin's typed Status and shows the run's headline."""

from __future__ import annotations

import importlib

import pytest

pytestmark = pytest.mark.gui


def test_panel_shows_state_and_results(qtbot):
    from surgapp.plugin.visuals import Scene, Status
    from surgapp_dodecapen.plugin import DodecapenPlugin
    module, attr = DodecapenPlugin.panel.split(":")
    panel = getattr(importlib.import_module(module), attr)(None)
    qtbot.addWidget(panel)
    state = Status(key="dodecapen/state", title="DodecaPen", level="warn",
                   fields={"status": "predicting", "markers": 0, "tip_sigma_mm": 0.25, "tracking_ms": 2.0,
                           "lost": False})
    panel.update_scene(Scene(items={"dodecapen/state": state}))
    assert "predicting" in panel.status.text() and "0.25" in panel.status.text()
    lost = Status(key="dodecapen/state", level="error", fields={**state.fields, "lost": True})
    panel.update_scene(Scene(items={"dodecapen/state": lost}))
    assert panel.status.text() == "PEN LOST"
    panel.update_results({"summary": {"mean_trans_mm": 0.14, "mean_rot_deg": 0.13, "filtered_tracked_pct": 100.0},
                          "tip": {"pivot_rms_mm": 0.2}})
    assert "0.14 mm" in panel.summary.text() and "pivot RMS 0.2 mm" in panel.summary.text()


def test_jaw_key_in_the_panel_opens_the_running_tools_jaws(qtbot):
    """Key J (or the button) sets the shared jaw key that the run's instrument mapping reads each frame."""
    import numpy as np
    from PySide6.QtCore import Qt
    from PySide6.QtWidgets import QWidget
    from surgapp_dodecapen.controls import JAW_KEY
    from surgapp_dodecapen.instrument import InstrumentMapping, InstrumentSettings
    from surgapp_dodecapen.panel import create

    JAW_KEY.set(False)
    window = QWidget()
    qtbot.addWidget(window)
    panel = create(window)
    panel.setParent(window)
    with qtbot.waitActive(window):
        window.show()
        window.activateWindow()
    settings = InstrumentSettings()
    mapping = InstrumentMapping(settings)
    T = np.eye(4)
    T[2, 3] = 0.3
    qtbot.keyClick(window, Qt.Key.Key_J)
    assert JAW_KEY.is_open() and panel.jaws.isChecked()
    mapping.jaw_key = JAW_KEY.is_open()  # as the procedure does each frame
    assert mapping.update(T, np.zeros(3)).jaw_deg == settings.max_jaw_deg
    qtbot.keyClick(window, Qt.Key.Key_J)
    assert not JAW_KEY.is_open()
    mapping.jaw_key = JAW_KEY.is_open()
    assert mapping.update(T, np.zeros(3)).jaw_deg == 0.0
    panel.jaws.click()  # the button does the same
    assert JAW_KEY.is_open()
    JAW_KEY.set(False)
