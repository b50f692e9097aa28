"""The glenoid panel shows live R against the threshold and a clear hand-over state on failure, read from the
typed Status the run's recording publishes (never from text drawn on the view)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

pytestmark = pytest.mark.gui


class _Recorder:
    def __getattr__(self, name):  # the recording's log_* calls are not under test here
        return lambda *a, **k: None


def _recording(threshold: float):
    """The run's RunRecording with a stand-in recorder and protocol, publishing to a real VisualSink."""
    from surgapp.plugin.visuals import VisualSink
    from surgapp_glenoid.run_recording import RunRecording

    ctx = SimpleNamespace(recorder=_Recorder(), visuals=VisualSink())
    protocol = SimpleNamespace(camera=SimpleNamespace(K_est=np.eye(3), dist_est=np.zeros(5)), datasets=[],
                               nav=SimpleNamespace(threshold=threshold, distances=(0.6, 0.55)),
                               rig=SimpleNamespace(T_world_target=np.eye(4)))
    return RunRecording(ctx, protocol), ctx.visuals


def test_panel_reads_live_R_and_handover_from_the_runs_status(qtbot):
    from surgapp_glenoid.navigation import FAILURE_FLAGGED, STATUS_KEY, Evaluation
    from surgapp_glenoid.panel import HANDOVER, GlenoidPanel

    panel = GlenoidPanel()
    qtbot.addWidget(panel)
    rec, sink = _recording(0.9)
    rec.stop("A", 0, (1, 0, None), Evaluation(0.85, 0.1, 20, 18), None)
    status = sink.snapshot().items[STATUS_KEY]
    assert status.fields["R"] == pytest.approx(0.85) and status.level == "warn"
    panel.update_scene(sink.snapshot())
    assert panel.R_bar.value() == 85 and not panel.handover and "0.90" in panel.R_label.text()

    rec.stop("A", 0, (2, 0, None), Evaluation(None, math.nan, 20, 0), None)  # no pose: R undefined
    panel.update_scene(sink.snapshot())
    assert panel.R_bar.value() == 0 and "undefined" in panel.R_label.text()

    rec.trial({"trial": 1, "dataset": "E", "outcome": FAILURE_FLAGGED, "path": [],
               "message": "localization failure — user intervention needed: x"})
    assert sink.snapshot().items[STATUS_KEY].level == "error"
    panel.update_scene(sink.snapshot())
    assert panel.handover and panel.state.text().startswith(HANDOVER)

    panel.update_results({"summary": {"table1_mean_rot_reduction": 0.3},
                          "navigation": [{"trial": 1, "dataset": "E", "outcome": "failure_flagged",
                                          "message": "localization failure — user intervention needed: x"}]})
    assert panel.handover and panel.state.text().startswith(HANDOVER)
    assert panel.form.rowCount() == 1


def test_panel_ignores_a_text_item_under_the_status_key(qtbot):
    from surgapp.plugin.visuals import Text, VisualSink
    from surgapp_glenoid.navigation import STATUS_KEY
    from surgapp_glenoid.panel import GlenoidPanel

    panel = GlenoidPanel()
    qtbot.addWidget(panel)
    sink = VisualSink()
    sink.put(Text(STATUS_KEY, "R = 0.85  threshold 0.90"))
    panel.update_scene(sink.snapshot())
    assert panel.R_bar.value() != 85 and panel.state.text() == "idle"  # untouched
