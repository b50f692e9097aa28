"""The dodecapen plugin's Qt panel (imported only by the GUI): the pen's state and the run's headline results.

The GUI calls ``create(main_window)``, ``update_scene(scene)`` on each view refresh and ``update_results``
when a run ends.  It reads the plugin's typed ``dodecapen/state`` Status by field name (nothing parsed).
The jaws button (key ``J`` anywhere in the window) opens and closes the virtual instrument's jaws in the
running session (``controls.JAW_KEY``).
"""

from __future__ import annotations

from typing import Any

from PySide6.QtCore import Qt
from PySide6.QtGui import QKeySequence, QShortcut
from PySide6.QtWidgets import QLabel, QPushButton, QVBoxLayout, QWidget

from surgapp_dodecapen.controls import JAW_KEY

#: the key that opens / closes the jaws
JAW_SHORTCUT = "J"


class DodecapenPanel(QWidget):
    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.status = QLabel("no run yet")
        self.summary = QLabel("")
        self.jaws = QPushButton(f"jaws open ({JAW_SHORTCUT})")
        self.jaws.setCheckable(True)
        self.jaws.setChecked(JAW_KEY.is_open())
        self.jaws.toggled.connect(JAW_KEY.set)
        self.shortcut = QShortcut(QKeySequence(JAW_SHORTCUT), parent if parent is not None else self)
        self.shortcut.setContext(Qt.ShortcutContext.ApplicationShortcut)
        self.shortcut.activated.connect(self.jaws.toggle)
        layout = QVBoxLayout(self)
        layout.addWidget(self.status)
        layout.addWidget(self.jaws)
        layout.addWidget(self.summary)

    def update_scene(self, scene: Any) -> None:
        state = scene.items.get("dodecapen/state")
        if state is None:
            return
        f = state.fields
        sigma = f.get("tip_sigma_mm")
        self.status.setText("PEN LOST" if f.get("lost") else
                            f"pen {f.get('status')}: {f.get('markers')} markers, tip +-{sigma:.2f} mm, "
                            f"{f.get('tracking_ms', 0.0):.1f} ms")
        self.status.setStyleSheet({"error": "color: #d9342b;", "warn": "color: #d9822b;"}.get(state.level, ""))

    def update_results(self, results: dict) -> None:
        s = results.get("summary", {})
        tip = results.get("tip", {})
        self.summary.setText(f"mean {s.get('mean_trans_mm')} mm / {s.get('mean_rot_deg')} deg, tracked "
                             f"{s.get('filtered_tracked_pct')} %, pivot RMS {tip.get('pivot_rms_mm')} mm")


def create(parent: Any = None) -> DodecapenPanel:
    return DodecapenPanel(parent)
