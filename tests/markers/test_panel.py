"""The markers panel (GUI only): the table shows a run's results, the status line follows the scene."""

from __future__ import annotations

import importlib

import pytest

pytestmark = pytest.mark.gui


def test_panel_shows_results_and_status(qtbot):
    from surgapp.plugin.visuals import Scene, Status
    from surgapp_markers.plugin import MarkersPlugin
    module, attr = MarkersPlugin.panel.split(":")
    panel = getattr(importlib.import_module(module), attr)(None)
    qtbot.addWidget(panel)
    results = {"frames": 12, "frames_with_detections": 11, "approximate_intrinsics": True,
               "markers": {"marker_3": {"detections": 11, "mean_reprojection_px": 0.0412,
                                        "configured_marker_size_mm": 40.0, "apparent_marker_size_mm": 36.04,
                                        "pose_error": {"translation_mm": {"median": 1.234},
                                                       "rotation_deg": {"median": 0.25}}}},
               "boards": {"board_calib": {"detections": 12, "mean_reprojection_px": 0.05,
                                          "configured_marker_size_mm": 17.5}}}
    panel.update_results(results)
    table = panel.table
    assert table.rowCount() == 2
    assert [table.item(0, c).text() for c in range(table.columnCount())] == \
        ["marker_3", "11", "0.041", "1.23", "0.25", "36.04 / 40.00"]
    assert table.item(1, 0).text() == "board_calib" and table.item(1, 3).text() == ""
    assert "APPROXIMATE" in panel.status.text() and "12 frames" in panel.status.text()
    status = Status("markers/status", "markers", {"frame": 4, "markers": 3, "boards": 1, "frames_with_detections": 5,
                                                  "reprojection_px": 0.123})
    panel.update_scene(Scene(items={"markers/status": status}))
    assert panel.status.text() == "frame 4: 3 markers, 1 boards, 0.12 px"
