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
                                                      "decision": "taken", "cells": "0120/0009"})
    panel.update_scene(Scene(items={"camera_calib/capture": live}))
    assert panel.capture.text() == "frame 12: 3 views, 42 % of the image covered; board still (taken)"
    assert panel.coverage.text() == "  ░░▒▒  \n      ██"  # one character pair per cell, by views covering it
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


def test_the_panel_drops_the_selected_view_and_shows_the_repeated_calibration(qtbot, tmp_path):
    import numpy as np
    from surgapp_camera_calib.capture import View
    from surgapp_camera_calib.review import recalibrate, write_views
    from surgapp_camera_calib.plugin import CameraCalibPlugin
    import cv2
    K = np.array([[605.0, 0, 321.0], [0, 603.5, 238.4], [0, 0, 1]])
    rng = np.random.default_rng(2)
    i, j = np.meshgrid(np.arange(9), np.arange(6))
    obj = np.stack([i.ravel() * 0.025, j.ravel() * 0.025, np.zeros(54)], axis=1)
    views = []
    for n in range(8):
        rvec = np.radians([rng.uniform(-30, 30), rng.uniform(-30, 30), 0])
        t = np.array([-0.1, -0.06, rng.uniform(0.4, 0.5)])
        img = cv2.projectPoints(obj, rvec, t, K, None)[0].reshape(-1, 2) + rng.normal(scale=0.1, size=(54, 2))
        views.append(View(n, n / 30, obj, img, np.arange(54)))
    path = write_views(tmp_path, views, (640, 480), {"kind": "chessboard", "cols": 9, "rows": 6,
                                                      "square_length_m": 0.025}, "test",
                       {"model": "pinhole", "reject_factor": 3.0, "min_views": 6}, {"frames": 8})
    module, attr = CameraCalibPlugin.panel.split(":")
    panel = getattr(importlib.import_module(module), attr)(None)
    qtbot.addWidget(panel)
    panel.update_results(recalibrate(path, []))  # as the GUI hands it results.json's data at the end of a run
    assert panel.drop_button.isEnabled() and panel.table.rowCount() == 8
    before = panel.intrinsics.text()
    panel.table.selectRow(3)
    panel.drop_button.click()
    assert panel.table.item(3, 5).text() == "dropped" and "over 7 views" in panel.intrinsics.text()
    assert panel.intrinsics.text() != before and (tmp_path / "calibration-edited.json").exists()
    assert "dropped views 3" in panel.edit_status.text()
    panel.table.selectRow(5)
    panel.drop_button.click()  # the second drop keeps the first
    assert [panel.table.item(r, 5).text() for r in (3, 5)] == ["dropped", "dropped"]
    panel.table.selectRow(0)
    panel.drop_button.click()  # a third would leave 5 views: refused, the table unchanged
    assert panel.edit_status.text().startswith("not dropped: ") and panel.table.item(0, 5).text() == "yes"
