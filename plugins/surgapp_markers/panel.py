"""The markers plugin's Qt panel (imported only by the GUI): live status and a table of the run's results.

The GUI calls ``create(main_window)`` and, when present, ``update_scene(scene)`` on each view refresh and
``update_results(results)`` when a run ends.
"""

from __future__ import annotations

from typing import Any

from PySide6.QtWidgets import QHeaderView, QLabel, QTableWidget, QTableWidgetItem, QVBoxLayout, QWidget

COLUMNS = ("frame", "detections", "reproj. px", "err. mm (median)", "err. deg (median)", "size mm / configured")


class MarkersPanel(QWidget):
    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.status = QLabel("no run yet")
        self.table = QTableWidget(0, len(COLUMNS))
        self.table.setHorizontalHeaderLabels(COLUMNS)
        self.table.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.ResizeToContents)
        self.table.setEditTriggers(QTableWidget.EditTrigger.NoEditTriggers)
        layout = QVBoxLayout(self)
        layout.addWidget(self.status)
        layout.addWidget(self.table)

    def update_scene(self, scene: Any) -> None:
        """Live: the plugin's ``markers/status`` Status (typed fields, nothing parsed)."""
        status = scene.items.get("markers/status")
        if status is None:
            return
        f = status.fields
        error = f.get("reprojection_px")
        self.status.setText(f"frame {f['frame']}: {f['markers']} markers, {f['boards']} boards"
                            + (f", {error:.2f} px" if isinstance(error, float) and error == error else ""))
        self.status.setStyleSheet("" if status.level == "ok" else "color: #d9822b;")

    def update_results(self, results: dict) -> None:
        rows = {**results.get("markers", {}), **results.get("boards", {})}
        self.table.setRowCount(len(rows))
        for r, (name, stats) in enumerate(rows.items()):
            error = stats.get("pose_error", {})
            size = stats.get("apparent_marker_size_mm")
            cells = (name, str(stats["detections"]), _fmt(stats.get("mean_reprojection_px"), 3),
                     _fmt(error.get("translation_mm", {}).get("median"), 2),
                     _fmt(error.get("rotation_deg", {}).get("median"), 2),
                     f"{size:.2f} / {stats['configured_marker_size_mm']:.2f}" if size is not None else "")
            for c, text in enumerate(cells):
                self.table.setItem(r, c, QTableWidgetItem(text))
        approx = " (APPROXIMATE intrinsics: not metric)" if results.get("approximate_intrinsics") else ""
        self.status.setText(f"{results.get('frames', 0)} frames, {results.get('frames_with_detections', 0)} with "
                            f"detections{approx}")


def _fmt(value: float | None, digits: int) -> str:
    return "" if value is None else f"{value:.{digits}f}"


def create(main_window: Any) -> MarkersPanel:
    """The panel factory named by ``MarkersPlugin.panel``."""
    return MarkersPanel()
