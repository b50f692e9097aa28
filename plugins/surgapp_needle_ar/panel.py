"""The needle_ar plugin's Qt panel (imported only by the GUI): live tracking state and both methods' accuracy.

The GUI calls ``create(main_window)``, then ``update_scene(scene)`` on each refresh and ``update_results``
when a run ends.
"""

from __future__ import annotations

from typing import Any

from PySide6.QtWidgets import QLabel, QVBoxLayout, QWidget


class NeedlePanel(QWidget):
    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.status = QLabel("no run yet")
        self.summary = QLabel("")
        layout = QVBoxLayout(self)
        layout.addWidget(self.status)
        layout.addWidget(self.summary)

    def update_scene(self, scene: Any) -> None:
        """Live: the plugin's ``needle_ar/status`` Status (state, ms, a pose predicted from the track, one from
        the edge-on band alone, edge-on plane, stale world pose)."""
        status = scene.items.get("needle_ar/status")
        if status is None:
            return
        f = status.fields
        flags = [w for w, on in (("predicted from the track", f.get("predicted")),
                                 ("edge-on, from the band (image only)", f.get("band")),
                                 ("plane edge-on", f.get("degenerate")),
                                 ("world pose STALE", f.get("world_stale"))) if on]
        self.status.setText(f"needle {f.get('state')}, {f.get('ms')} ms" + (f" ({', '.join(flags)})" if flags else ""))
        self.status.setStyleSheet("" if status.level == "ok" else "color: #d9822b;")

    def update_results(self, results: dict) -> None:
        lines = []
        for method, a in results.get("accuracy", {}).items():
            lines.append(f"{method}: {a.get('median_center_mm', float('nan')):.2f} mm, "
                         f"{a.get('median_normal_deg', float('nan')):.1f} deg, "
                         f"{a.get('wrong_normal_pct', float('nan')):.0f} % wrong normals")
        self.summary.setText("\n".join(lines))


def create(main_window: Any) -> NeedlePanel:
    """The panel factory named by ``NeedleARPlugin.panel``."""
    return NeedlePanel()
