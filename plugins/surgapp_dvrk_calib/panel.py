"""The dvrk_calib plugin's Qt panel (imported only by the GUI): the run's headline numbers when it ends."""

from __future__ import annotations

from typing import Any

from PySide6.QtWidgets import QLabel, QVBoxLayout, QWidget


class DvrkCalibPanel(QWidget):
    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.status = QLabel("no run yet")
        self.status.setWordWrap(True)
        QVBoxLayout(self).addWidget(self.status)

    def update_results(self, results: dict) -> None:
        r, rot, upd = results.get("reaching", {}), results.get("rotation", {}), results.get("update", {})
        lines = []
        if r.get("points"):
            lines.append(f"reaching: {r['rms_mm']:.2f} mm RMS, {r['max_mm']:.2f} mm max ({r['points']} points)")
        if rot.get("trials"):
            lines.append(f"rotation: {rot['mean_deg']:.2f} deg mean ({rot['trials']} trials)")
        if upd.get("points"):
            lines.append(f"after passive-joint moves: {upd['rms_mm']:.2f} mm RMS")
        if results.get("peer_ratio"):
            lines.append(f"peer (OpenCV hand-eye, nominal kinematics): {results['peer_ratio']:.1f}x worse")
        self.status.setText("\n".join(lines) or "no validation in this run")


def create(main_window: Any = None) -> DvrkCalibPanel:
    return DvrkCalibPanel()
