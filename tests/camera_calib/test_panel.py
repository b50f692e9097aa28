"""The camera_calib panel (GUI only): live capture state and K with std devs, the per-view table after a run."""

from __future__ import annotations

import importlib

import pytest

pytestmark = pytest.mark.gui


def test_panel_follows_the_capture_and_shows_the_result(qtbot):
    from surgapp.plugin.visuals import Scene, Status
    from surgapp_camera_calib.plugin import CameraCalibPlugin
    module, attr = CameraCalibPlugin.panel.split(":")
    panel = getattr(importlib.import_module(module), attr)(None)
    qtbot.addWidget(panel)
    live = Status("camera_calib/capture", "capture", {"frame": 12, "views": 3, "coverage_pct": 41.7, "still": True,
                                                      "decision": "taken"})
    panel.update_scene(Scene(items={"camera_calib/capture": live}))
    assert panel.capture.text() == "frame 12: 3 views, 42 % of the image covered; board still (taken)"
    results = {"K": [[615.1, 0, 322.4], [0, 613.2, 236.5], [0, 0, 1]], "rms_px": 0.0431, "views_used": 2,
               "views_rejected": 1, "std_intrinsics": {"fx": 0.16, "fy": 0.158, "cx": 0.17, "cy": 0.19},
               "warnings": [], "frames": 150, "frames_with_board": 140, "coverage_pct": 83.3,
               "views": [{"frame": 1, "corners": 54, "tilt_deg": 10.2, "first_pass_rms_px": 0.04, "rms_px": 0.041,
                          "used": True},
                         {"frame": 6, "corners": 50, "tilt_deg": None, "first_pass_rms_px": 0.9, "rms_px": None,
                          "used": False}]}
    panel.update_results(results)
    assert panel.intrinsics.text().startswith("fx 615.10 +- 0.16, fy 613.20 +- 0.16, cx 322.40 +- 0.17")
    assert "2 views (1 rejected)" in panel.intrinsics.text()
    assert panel.table.rowCount() == 2
    assert [panel.table.item(1, c).text() for c in range(6)] == ["6", "50", "", "0.900", "", "rejected"]
