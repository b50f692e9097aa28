"""The camera_calib plugin's thin Qt panel (imported only by the GUI): the capture's state while it runs, then
K with its standard deviations and the per-view errors of the calibration.

The GUI calls ``create(main_window)``, ``update_scene(scene)`` on each view refresh (the plugin's typed
``camera_calib/capture`` and ``camera_calib/result`` Status items) and ``update_results(results)`` when a run
ends (results.json's data).  Dropping a view and re-calibrating is not offered yet.
"""

from __future__ import annotations

from typing import Any

from PySide6.QtWidgets import QHeaderView, QLabel, QTableWidget, QTableWidgetItem, QVBoxLayout, QWidget

COLUMNS = ("frame", "corners", "tilt deg", "RMS px (first pass)", "RMS px (final)", "used")


class CameraCalibPanel(QWidget):
    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.capture = QLabel("no run yet")
        self.intrinsics = QLabel("")
        self.table = QTableWidget(0, len(COLUMNS))
        self.table.setHorizontalHeaderLabels(COLUMNS)
        self.table.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.ResizeToContents)
        self.table.setEditTriggers(QTableWidget.EditTrigger.NoEditTriggers)
        layout = QVBoxLayout(self)
        for w in (self.capture, self.intrinsics, self.table):
            layout.addWidget(w)

    def update_scene(self, scene: Any) -> None:
        """Live: views taken, coverage of the image area, whether the board is still, the last decision."""
        status = scene.items.get("camera_calib/capture")
        if status is not None:
            f = status.fields
            still = "" if "still" not in f else (" board still" if f["still"] else " board moving")
            self.capture.setText(f"frame {f['frame']}: {f['views']} views, {f['coverage_pct']:.0f} % of the image "
                                 f"covered;{still} ({f.get('decision', '')})")
        result = scene.items.get("camera_calib/result")
        if result is not None:
            f = result.fields
            self.intrinsics.setText(_intrinsics_text(f, {k: f.get(f"std_{k}") for k in ("fx", "fy", "cx", "cy")},
                                                     f["rms_px"], f["views"], f["rejected"]))
            self.intrinsics.setStyleSheet("" if result.level == "ok" else "color: #d9822b;")

    def update_results(self, results: dict) -> None:
        if "K" not in results:
            return
        K = results["K"]
        fields = {"fx": K[0][0], "fy": K[1][1], "cx": K[0][2], "cy": K[1][2]}
        self.intrinsics.setText(_intrinsics_text(fields, results.get("std_intrinsics") or {}, results["rms_px"],
                                                 results["views_used"], results["views_rejected"])
                                + "".join(f"\nwarning: {w}" for w in results.get("warnings", [])))
        views = results.get("views", [])
        self.table.setRowCount(len(views))
        for r, v in enumerate(views):
            cells = (str(v["frame"]), str(v["corners"]), _fmt(v.get("tilt_deg"), 1), _fmt(v.get("first_pass_rms_px"), 3),
                     _fmt(v.get("rms_px"), 3), "yes" if v["used"] else "rejected")
            for c, text in enumerate(cells):
                self.table.setItem(r, c, QTableWidgetItem(text))
        self.capture.setText(f"{results.get('frames', 0)} frames, board in {results.get('frames_with_board', 0)}, "
                             f"{len(views)} views, {results.get('coverage_pct', 0):.0f} % of the image covered")


def _intrinsics_text(f: dict, std: dict, rms: float, views: int, rejected: int) -> str:
    parts = [f"{k} {f[k]:.2f}" + (f" +- {std[k]:.2f}" if std.get(k) is not None else "") for k in ("fx", "fy", "cx", "cy")]
    return f"{', '.join(parts)} px; RMS {rms:.3f} px over {views} views ({rejected} rejected)"


def _fmt(value: float | None, digits: int) -> str:
    return "" if value is None else f"{value:.{digits}f}"


def create(main_window: Any) -> CameraCalibPanel:
    """The panel factory named by ``CameraCalibPlugin.panel``."""
    return CameraCalibPanel()
