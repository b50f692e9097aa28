"""dodecapen's live tracking in the main window: a pen video played back in real time is read on its own
thread, the AR view paints the camera's frames as they come with the overlays of the newest frame the
plugin tracked (never a newer one than the picture), and the panel follows the pen's typed state."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from .test_live_loop import K, SIZE, _truth
from .synthetic import render

pytestmark = [pytest.mark.gui, pytest.mark.slow]  # a main window and a run: ~12 s
N = 16


def test_live_pen_video_in_the_main_window(qtbot, tmp_path):
    from PySide6.QtCore import QSettings
    from surgapp.gui.main_window import MainWindow
    from surgapp.vision.calibration import CameraCalibration, save_calibration
    from surgapp_dodecapen.pen_model import nominal_model

    model = nominal_model(0.022, 0.020, "DICT_4X4_50", tuple(range(11)), 0.12)
    video = tmp_path / "pen"
    video.mkdir()
    for i in range(N):
        cv2.imwrite(str(video / f"{i:03d}.bmp"), render(model, _truth(i), K, SIZE))
    calib = save_calibration(tmp_path / "calibration.json", CameraCalibration(K, np.zeros(5), SIZE))
    session = tmp_path / "pen-live.toml"
    session.write_text(f'name = "pen-live"\nplugin = "dodecapen"\nseed = 0\n\n[devices.camera]\nbackend = "playback"\n'
                       f'path = "{video}"\nfps = 20.0\nrealtime = true\ncalibration = "{calib}"\n\n'
                       f'[params]\nmodel = "nominal"\npivot = false\n', encoding="utf-8")
    win = MainWindow(settings=QSettings(str(tmp_path / "settings.ini"), QSettings.Format.IniFormat),
                     session_dirs_=[tmp_path], interactive=False, run_out=tmp_path / "run")
    qtbot.addWidget(win)
    win.resize(1280, 860)
    win.show()
    qtbot.waitExposed(win)
    assert win.load_session(session), win.session_info.text()
    with qtbot.waitSignal(win.run_finished, timeout=120_000) as sig:
        assert win.start_run()
    assert sig.args[0].status == "completed", sig.args[0].error
    painted = [p.index for p in win.ar_view.painted]
    # the camera's frames in order, painted while the run went on, not only its last (how many depends on the
    # machine's load: the reader and the view keep only the newest, and a fresh clone's suite once painted only
    # frames 0 and 15 of 16; that every delivered frame reaches the view is tested in test_live_loop)
    assert painted == sorted(set(painted)) and len(painted) >= 2 and painted[0] < N - 1, painted
    overlays = [p for p in win.ar_view.overlays_painted if p.overlay_index is not None]
    assert overlays and all(p.overlay_index <= p.index for p in overlays), [(p.index, p.overlay_index) for p in overlays]
    assert "pen tracking" in win.plugin_panel.status.text(), win.plugin_panel.status.text()
    win.close()
