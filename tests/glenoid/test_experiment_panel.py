"""The glenoid panel shows live R against the threshold and a clear hand-over state on failure."""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.gui


def test_panel_live_R_and_handover(qtbot):
    from surgapp.plugin.visuals import VisualSink, Text
    from surgapp_glenoid.panel import HANDOVER, GlenoidPanel

    panel = GlenoidPanel()
    qtbot.addWidget(panel)
    sink = VisualSink()
    sink.put(Text("glenoid.R", "R = 0.85  threshold 0.90"), Text("glenoid.state", "navigating (trial 0, dataset A)"))
    panel.update_scene(sink.snapshot())
    assert panel.R_bar.value() == 85 and not panel.handover
    panel.update_results({"summary": {"table1_mean_rot_reduction": 0.3},
                          "navigation": [{"trial": 1, "dataset": "E", "outcome": "failure_flagged",
                                          "message": "localization failure — user intervention needed: x"}]})
    assert panel.handover and panel.state.text().startswith(HANDOVER)
    assert panel.form.rowCount() == 1
