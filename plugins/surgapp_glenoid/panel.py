"""The glenoid plugin's Qt panel (imported by the GUI only): live R against the threshold, and a clear
"hand over to the surgeon" state when navigation flags a localization failure.

The plugin publishes a typed ``surgapp.plugin.Status`` on the run's VisualSink under
``navigation.STATUS_KEY`` (fields R, R_defined, threshold, passes, state, handover, trial, dataset); the
panel reads its fields, never the text drawn on the camera view.  After the run it shows the summary
numbers from results.json.
"""

from __future__ import annotations

import math
from typing import Any

from PySide6.QtCore import Qt
from PySide6.QtWidgets import QFormLayout, QLabel, QProgressBar, QVBoxLayout, QWidget

from .navigation import STATUS_KEY

HANDOVER = "HAND OVER TO THE SURGEON"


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
        """Live: the plugin's navigation Status (``STATUS_KEY``)."""
        status = getattr(scene, "items", {}).get(STATUS_KEY)
        if status is None or not hasattr(status, "fields"):
            return
        f = status.fields
        R, thr = float(f.get("R", math.nan)), float(f.get("threshold", math.nan))
        if f.get("R_defined", math.isfinite(R)) and math.isfinite(R):
            self.R_label.setText(f"R = {R:.2f}  threshold {thr:.2f}")
            self.R_bar.setValue(int(round(100 * R)))
            colour = "#3c9d4f" if f.get("passes", R >= thr) else "#d9822b"
            self.R_bar.setStyleSheet(f"QProgressBar::chunk {{ background: {colour}; }}")
        else:
            self.R_label.setText(f"R undefined (no pose)  threshold {thr:.2f}")
            self.R_bar.setValue(0)
        self.set_state(str(f.get("state", "")), handover=bool(f.get("handover", False)))

    def set_state(self, text: str, *, handover: bool | None = None) -> None:
        self.handover = text.startswith(HANDOVER) if handover is None else handover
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
                           f"{failed[-1]['message']}", handover=True)
        elif results.get("navigation"):
            self.set_state("every navigation trial reached the target", handover=False)
