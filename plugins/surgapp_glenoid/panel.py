"""The glenoid plugin's Qt panel (imported by the GUI only): live R against the threshold, and a clear
"hand over to the surgeon" state when navigation flags a localization failure.

The plugin publishes two Text items on the run's VisualSink: ``glenoid.R`` ("R = 0.93  threshold 0.90")
and ``glenoid.state`` (navigating / target reached / HAND OVER TO THE SURGEON ...).  After the run the
panel shows the summary numbers from results.json.
"""

from __future__ import annotations

import re
from typing import Any

from PySide6.QtCore import Qt
from PySide6.QtWidgets import QFormLayout, QLabel, QProgressBar, QVBoxLayout, QWidget

HANDOVER = "HAND OVER TO THE SURGEON"
_R_RE = re.compile(r"R = ([0-9.]+)\s+threshold ([0-9.]+)")


class GlenoidPanel(QWidget):
    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        lay = QVBoxLayout(self)
        self.state = QLabel("idle")
        self.state.setWordWrap(True)
        self.state.setAlignment(Qt.AlignmentFlag.AlignCenter)
        self.state.setStyleSheet("font-size: 15px; padding: 8px; border-radius: 4px;")
        lay.addWidget(self.state)
        self.R_label = QLabel("R: —")
        lay.addWidget(self.R_label)
        self.R_bar = QProgressBar()
        self.R_bar.setRange(0, 100)
        self.R_bar.setFormat("R %v% of frames predicted accurate")
        lay.addWidget(self.R_bar)
        self.form = QFormLayout()
        lay.addLayout(self.form)
        lay.addStretch(1)
        self.handover = False

    def update_scene(self, scene: Any) -> None:
        """Live: the plugin's ``glenoid.R`` and ``glenoid.state`` Text items."""
        items = getattr(scene, "items", {})
        r_item, s_item = items.get("glenoid.R"), items.get("glenoid.state")
        if r_item is not None:
            self.R_label.setText(r_item.text)
            m = _R_RE.search(r_item.text)
            if m:
                R, thr = float(m.group(1)), float(m.group(2))
                self.R_bar.setValue(int(round(100 * R)))
                colour = "#3c9d4f" if R >= thr else "#d9822b"
                self.R_bar.setStyleSheet(f"QProgressBar::chunk {{ background: {colour}; }}")
        if s_item is not None:
            self.set_state(s_item.text)

    def set_state(self, text: str) -> None:
        self.handover = text.startswith(HANDOVER)
        self.state.setText(text)
        style = "background: #b3261e; color: white; font-weight: bold;" if self.handover else \
            "background: #2e3440; color: #d8dee9;"
        self.state.setStyleSheet(f"font-size: 15px; padding: 8px; border-radius: 4px; {style}")

    def update_results(self, results: dict) -> None:
        """After the run: the summary against the paper, and the handover state if any trial failed."""
        while self.form.rowCount():
            self.form.removeRow(0)
        for key, value in (results.get("summary") or {}).items():
            text = f"{value:.3f}" if isinstance(value, float) else str(value)
            self.form.addRow(key, QLabel(text))
        failed = [t for t in results.get("navigation", []) if t.get("outcome") == "failure_flagged"]
        if failed:
            self.set_state(f"{HANDOVER} — trial {failed[-1]['trial']} ({failed[-1]['dataset']}): "
                           f"{failed[-1]['message']}")
        elif results.get("navigation"):
            self.set_state("every navigation trial reached the target")
