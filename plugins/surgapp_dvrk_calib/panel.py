"""The dvrk_calib plugin's Qt panel (imported only by the GUI): each sweep of a real arm shown with its joint
ranges and confirmed (or refused) before it runs, and the run's headline numbers when it ends."""

from __future__ import annotations

from typing import Any

from PySide6.QtCore import QTimer
from PySide6.QtWidgets import QHBoxLayout, QLabel, QPushButton, QTableWidget, QTableWidgetItem, QVBoxLayout, QWidget

from surgapp_dvrk_calib.confirm import CHANNEL, PanelChannel, SweepRequest


class DvrkCalibPanel(QWidget):
    def __init__(self, parent: QWidget | None = None, channel: PanelChannel = CHANNEL) -> None:
        super().__init__(parent)
        self.channel = channel
        channel.attach()  # an operator is here to answer: real sweeps wait for this panel
        self.destroyed.connect(lambda *_: channel.detach())
        self.status = QLabel("no run yet")
        self.status.setWordWrap(True)
        self.request_label = QLabel("")
        self.request_label.setWordWrap(True)
        self.ranges = QTableWidget(0, 3)
        self.ranges.setHorizontalHeaderLabels(["joint", "from", "to"])
        self.confirm_button = QPushButton("Confirm: move the arm")
        self.refuse_button = QPushButton("Refuse")
        self.confirm_button.clicked.connect(lambda: self._answer(True))
        self.refuse_button.clicked.connect(lambda: self._answer(False))
        buttons = QHBoxLayout()
        buttons.addWidget(self.confirm_button)
        buttons.addWidget(self.refuse_button)
        lay = QVBoxLayout(self)
        for w in (self.request_label, self.ranges):
            lay.addWidget(w)
        lay.addLayout(buttons)
        lay.addWidget(self.status)
        self._shown: SweepRequest | None = None
        self._show(None)
        self.timer = QTimer(self)
        self.timer.timeout.connect(self.poll)
        self.timer.start(150)

    def poll(self) -> None:
        """Show the request waiting in the channel (the plugin's thread blocks on it), if it changed."""
        pending = self.channel.pending
        if pending is not self._shown:
            self._show(pending)

    def _show(self, request: SweepRequest | None) -> None:
        self._shown = request
        for w in (self.ranges, self.confirm_button, self.refuse_button):
            w.setVisible(request is not None)
        if request is None:
            self.request_label.setText("")
            return
        self.request_label.setText(f"The arm will move: sweep {request.sweep}, {request.stops} stops, within these "
                                   f"joint ranges (clipped to the safety limits). Is the workspace clear?")
        rows = request.rows()
        self.ranges.setRowCount(len(rows))
        for i, row in enumerate(rows):
            for j, text in enumerate(row):
                self.ranges.setItem(i, j, QTableWidgetItem(text))

    def _answer(self, ok: bool) -> None:
        self.channel.answer(ok)
        self._show(None)

    def update_results(self, results: dict) -> None:
        r, rot, upd = results.get("reaching", {}), results.get("rotation", {}), results.get("update", {})
        g = results.get("grasps", {})
        lines = []
        if r.get("points"):
            lines.append(f"reaching: {r['rms_mm']:.2f} mm RMS, {r['max_mm']:.2f} mm max ({r['points']} points)")
        if rot.get("trials"):
            lines.append(f"rotation: {rot['mean_deg']:.2f} deg mean ({rot['trials']} trials)")
        if upd.get("points"):
            lines.append(f"after passive-joint moves: {upd['rms_mm']:.2f} mm RMS")
        if g.get("trials"):
            after = g.get("after_update", {})
            lines.append(f"needle grasps: {g['success']}/{g['trials']}, after the moves "
                         f"{after.get('success', 0)}/{after.get('trials', 0)}")
        if results.get("peer_ratio"):
            lines.append(f"peer (OpenCV hand-eye, nominal kinematics): {results['peer_ratio']:.1f}x worse")
        self.status.setText("\n".join(lines) or "no validation in this run")


def create(main_window: Any = None) -> DvrkCalibPanel:
    return DvrkCalibPanel()
