"""Fixtures for the GUI tests: a tiny synthetic plugin (no devices), its session file, isolated settings."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from surgapp.devices.base import CameraFrame
from surgapp.plugin.discovery import Catalog
from surgapp.plugin import Param, Plugin, Results
from surgapp.plugin.visuals import Mesh, Overlay2D, Points, Polyline, Text

W, H = 640, 480
K = np.array([[610.0, 0.0, 355.0], [0.0, 660.0, 215.0], [0.0, 0.0, 1.0]])  # off-centre, fx != fy


def T_world_camera() -> np.ndarray:
    from scipy.spatial.transform import Rotation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [-2.3, 0.1, 0.2]).as_matrix()
    T[:3, 3] = [0.05, -0.35, 0.30]
    return T


class TinyPlugin(Plugin):
    """Moves a tool tip on a circle over a synthetic checkerboard image, publishing visuals each frame."""

    name = "tiny"
    title = "Tiny synthetic"
    description = "A GUI test plugin: a moving tool over a synthetic camera image."
    params = (
        Param("frames", int, 12, "frames to produce", min=1, max=100000),
        Param("delay", float, 0.01, "seconds per frame", min=0.0, max=5.0, unit="s"),
        Param("mode", str, "circle", "trajectory", choices=("circle", "line")),
        Param("fail", bool, False, "raise an error halfway (to test the error dialog)"),
    )

    def run(self, ctx, config):
        reg = ctx.frames
        reg.set("world", "camera", T_world_camera(), static=True, source="tiny")
        reg.set("world", "table", np.eye(4), static=True, source="tiny")
        ctx.progress.total(config["frames"])
        board = np.indices((H, W)).sum(axis=0) // 40 % 2
        base = np.where(board[..., None] == 1, 150, 60).astype(np.uint8).repeat(3, axis=2)
        sink = ctx.visuals
        sink.put(Mesh("table", "table", primitive="box", size=(0.3, 0.3, 0.005), color=(0.3, 0.5, 0.7), opacity=0.5))
        path = []
        for i in range(config["frames"]):
            ctx.check_cancelled()
            a = 2 * np.pi * i / max(1, config["frames"])
            p = np.array([0.08 * np.cos(a), 0.08 * np.sin(a), 0.05]) if config["mode"] == "circle" else \
                np.array([-0.1 + 0.2 * i / config["frames"], 0.0, 0.05])
            T = np.eye(4)
            T[:3, 3] = p
            reg.set("table", "tool", T, source="tiny-tracker")
            path.append(p)
            img = base.copy()
            cv2.putText(img, f"frame {i}", (20, 40), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (0, 200, 255), 2)
            sink.show_frame(CameraFrame(img, reg.now(), K, np.zeros(5), "camera", index=i))
            sink.put(Mesh("tool", "tool", primitive="cylinder", size=(0.005, 0.12), color=(0.9, 0.8, 0.3),
                          T_frame_mesh=((1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0.06), (0, 0, 0, 1))),
                     Points("tip", "tool", ((0.0, 0.0, 0.0),), color=(1.0, 0.2, 0.2), radius=0.004),
                     Polyline("path", "table", tuple(map(tuple, path)) if len(path) > 1 else ((0, 0, 0), (0, 0, 0))),
                     Text("hud", f"tip {p[0] * 1000:+.1f} {p[1] * 1000:+.1f} mm"),
                     Overlay2D("ov", "camera", points=((30.0, 30.0),), label="tracked"))
            ctx.recorder.set_frame(i)
            ctx.recorder.log_scalar("tiny/x", float(p[0]))
            ctx.progress.advance()
            if config["fail"] and i >= config["frames"] // 2:
                raise ValueError("the tiny plugin failed on purpose (fail = true)")
            time.sleep(config["delay"])
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(4, 3))
        xs = np.array(path)
        ax.plot(xs[:, 0], xs[:, 1])
        fig.savefig(ctx.artifacts / "trajectory.png")
        plt.close(fig)
        return Results(data={"x": xs[:, 0].tolist()}, metrics={"frames": len(path), "radius_mm": 80.0})


SESSION = """name = "tiny-sim"
plugin = "tiny"
seed = 3
description = "the GUI test session"

[params]
frames = {frames}
delay = {delay}
"""


@pytest.fixture
def catalog() -> Catalog:
    return Catalog.of(TinyPlugin)


@pytest.fixture
def session_dir(tmp_path: Path) -> Path:
    d = tmp_path / "sessions"
    d.mkdir()
    (d / "tiny-sim.toml").write_text(SESSION.format(frames=12, delay=0.01))
    (d / "tiny-ar.toml").write_text(SESSION.format(frames=12, delay=0.0).replace("tiny-sim", "tiny-ar")
                                    + "\n[output]\nar_frames = true\nar_every = 4\n")
    (d / "tiny-long.toml").write_text(SESSION.format(frames=100000, delay=0.02).replace("tiny-sim", "tiny-long"))
    return d


@pytest.fixture
def settings(tmp_path: Path):
    from PySide6.QtCore import QSettings
    return QSettings(str(tmp_path / "settings.ini"), QSettings.Format.IniFormat)


@pytest.fixture
def window(qtbot, catalog, session_dir, settings):
    from surgapp.gui.main_window import MainWindow
    from surgapp.gui.theme import apply_dark_theme
    from PySide6.QtWidgets import QApplication
    apply_dark_theme(QApplication.instance())
    win = MainWindow(catalog=catalog, settings=settings, session_dirs_=[session_dir], interactive=False)
    qtbot.addWidget(win)
    win.resize(1280, 860)
    win.show()
    qtbot.waitExposed(win)
    yield win
    if win.worker is not None:
        win.worker.cancel()
        win.worker.join(10)
