"""The camera_calib plugin's thin Qt panel (imported only by the GUI): the capture's state while it runs, then
K with its standard deviations and the per-view errors of the calibration.

The GUI calls ``create(main_window)``, ``update_scene(scene)`` on each view refresh (the plugin's typed
``camera_calib/capture`` and ``camera_calib/result`` Status items) and ``update_results(results)`` when a run
ends (results.json's data).  "Drop selected views" re-calibrates without the selected rows' views
(``review.recalibrate``: the logic is headless; this panel only passes the rows and shows what comes back).
"""

from __future__ import annotations

from typing import Any

from PySide6.QtGui import QFontDatabase
from PySide6.QtWidgets import (QAbstractItemView, QHBoxLayout, QHeaderView, QLabel, QPushButton, QTableWidget,
                               QTableWidgetItem, QVBoxLayout, QWidget)

from surgapp.errors import ConfigError

COLUMNS = ("frame", "corners", "tilt deg", "RMS px (first pass)", "RMS px (final)", "used")


class CameraCalibPanel(QWidget):
    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.capture = QLabel("no run yet")
        self.coverage = QLabel("")  # the image area as the selector's grid: a cell is dark until a view covers it
        self.coverage.setFont(QFontDatabase.systemFont(QFontDatabase.SystemFont.FixedFont))
        self.intrinsics = QLabel("")
        self.table = QTableWidget(0, len(COLUMNS))
        self.table.setHorizontalHeaderLabels(COLUMNS)
        self.table.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.ResizeToContents)
        self.table.setEditTriggers(QTableWidget.EditTrigger.NoEditTriggers)
        self.table.setSelectionBehavior(QAbstractItemView.SelectionBehavior.SelectRows)
        self.drop_button = QPushButton("Drop selected views and re-calibrate")
        self.drop_button.setEnabled(False)
        self.drop_button.clicked.connect(self.drop_selected)
        self.edit_status = QLabel("")
        self.edit_status.setWordWrap(True)
        self.views_file: str | None = None
        self.dropped: set[int] = set()
        buttons = QHBoxLayout()
        buttons.addWidget(self.drop_button)
        buttons.addStretch(1)
        layout = QVBoxLayout(self)
        for w in (self.capture, self.coverage, self.intrinsics, self.table):
            layout.addWidget(w)
        layout.addLayout(buttons)
        layout.addWidget(self.edit_status)

    def update_scene(self, scene: Any) -> None:
        """Live: views taken, coverage of the image area, whether the board is still, the last decision."""
        status = scene.items.get("camera_calib/capture")
        if status is not None:
            f = status.fields
            still = "" if "still" not in f else (" board still" if f["still"] else " board moving")
            self.capture.setText(f"frame {f['frame']}: {f['views']} views, {f['coverage_pct']:.0f} % of the image "
                                 f"covered;{still} ({f.get('decision', '')})")
            if "cells" in f:
                self.coverage.setText(coverage_map(f["cells"]))
        result = scene.items.get("camera_calib/result")
        if result is not None:
            f = result.fields
            self.intrinsics.setText(_intrinsics_text(f, {k: f.get(f"std_{k}") for k in ("fx", "fy", "cx", "cy")},
                                                     f["rms_px"], f["views"], f["rejected"]))
            self.intrinsics.setStyleSheet("" if result.level == "ok" else "color: #d9822b;")

    def drop_selected(self) -> None:
        """Re-calibrate without the selected views (and those dropped before); show the new result."""
        rows = {i.row() for i in self.table.selectionModel().selectedRows()}
        if not rows or self.views_file is None:
            return
        from surgapp_camera_calib.review import recalibrate
        try:
            results = recalibrate(self.views_file, self.dropped | rows)
        except ConfigError as exc:
            self.edit_status.setText(f"not dropped: {exc}")
            return
        self.update_results(results)
        self.edit_status.setText(f"dropped views {', '.join(str(k) for k in results['views_dropped'])}; saved "
                                 f"{results['files'][0]}")

    def update_results(self, results: dict) -> None:
        if "K" not in results:
            return
        self.views_file = results.get("views_file")
        self.dropped = set(results.get("views_dropped", []))
        self.drop_button.setEnabled(self.views_file is not None)
        self.edit_status.setText("")
        K = results["K"]
        fields = {"fx": K[0][0], "fy": K[1][1], "cx": K[0][2], "cy": K[1][2]}
        self.intrinsics.setText(_intrinsics_text(fields, results.get("std_intrinsics") or {}, results["rms_px"],
                                                 results["views_used"], results["views_rejected"])
                                + "".join(f"\nwarning: {w}" for w in results.get("warnings", [])))
        views = results.get("views", [])
        self.table.setRowCount(len(views))
        for r, v in enumerate(views):
            cells = (str(v["frame"]), str(v["corners"]), _fmt(v.get("tilt_deg"), 1), _fmt(v.get("first_pass_rms_px"), 3),
                     _fmt(v.get("rms_px"), 3), "yes" if v["used"] else "dropped" if v.get("dropped") else "rejected")
            for c, text in enumerate(cells):
                self.table.setItem(r, c, QTableWidgetItem(text))
        self.capture.setText(f"{results.get('frames', 0)} frames, board in {results.get('frames_with_board', 0)}, "
                             f"{len(views)} views, {results.get('coverage_pct', 0):.0f} % of the image covered")


def coverage_map(cells: str) -> str:
    """The selector's grid as text: one character per image cell, darker the fewer views reached it."""
    shades = " ░▒▓█"
    return "\n".join("".join(shades[min(int(c), 4)] * 2 for c in row) for row in cells.split("/"))


def _intrinsics_text(f: dict, std: dict, rms: float, views: int, rejected: int) -> str:
    parts = [f"{k} {f[k]:.2f}" + (f" +- {std[k]:.2f}" if std.get(k) is not None else "") for k in ("fx", "fy", "cx", "cy")]
    return f"{', '.join(parts)} px; RMS {rms:.3f} px over {views} views ({rejected} rejected)"


def _fmt(value: float | None, digits: int) -> str:
    return "" if value is None else f"{value:.{digits}f}"


def create(main_window: Any) -> CameraCalibPanel:
    """The panel factory named by ``CameraCalibPlugin.panel``."""
    return CameraCalibPanel()
