"""Benchmark the AR view's rendering (offscreen, the same code as the GUI's AR view).

    python bench/render.py [--frames N]

Per frame: a new 640x480 camera image (with Overlay2D marks), a tool mesh, a textured plane, 3D points,
a polyline and a HUD text, each re-placed from registry lookups, rendered and read back, at 640x480 and
1280x720.  Anchor, timed interleaved in the same run and window size: the bare minimum VTK frame — one
renderer whose textured background is the new image, rendered and read back, no scene.  The difference is
what surgapp's scene layer costs; the GUI's 30 Hz timer can only redraw as fast as ours.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from vtkmodules.vtkRenderingCore import vtkRenderer, vtkTexture

from surgapp.devices.base import CameraFrame
from surgapp.frames import FrameRegistry
from surgapp.render.ar_view import bgr_to_vtk_image
from surgapp.render.offscreen import OffscreenAR, offscreen_window, read_pixels
from surgapp.plugin.visuals import Mesh, Overlay2D, Points, Polyline, Scene, Text

K = np.array([[610.0, 0, 330.0], [0, 640.0, 230.0], [0, 0, 1]])


def scene_for(i: int, reg: FrameRegistry, img: np.ndarray) -> Scene:
    T = np.eye(4)
    T[:3, 3] = [0.03 * np.cos(i / 10), 0.02 * np.sin(i / 10), 0.35]
    reg.set("camera", "tool", T, source="bench")
    items = {
        "tool": Mesh("tool", "tool", primitive="cylinder", size=(0.004, 0.15), color=(0.8, 0.8, 0.3)),
        "plane": Mesh("plane", "camera", primitive="plane", size=(0.2, 0.15), color=(0.3, 0.6, 0.9), opacity=0.4,
                      T_frame_mesh=((1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0.5), (0, 0, 0, 1))),
        "pts": Points("pts", "tool", tuple((0.01 * k, 0.0, 0.0) for k in range(10)), radius=0.002),
        "path": Polyline("path", "camera", tuple((0.01 * k, 0.005 * k, 0.4) for k in range(30))),
        "hud": Text("hud", f"frame {i}"),
        "ov": Overlay2D("ov", "camera", points=((100.0 + i % 50, 100.0),), lines=(((10.0, 10.0), (200.0, 150.0)),)),
    }
    return Scene(items, "camera", CameraFrame(img, 0.0, K, np.zeros(5), "camera", index=i))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (480, 640, 3), dtype=np.uint8) for _ in range(8)]
    print("AR view render + read-back, median per frame (ours: full surgapp scene; anchor: a bare VTK frame "
          "with the same textured background, same run)")
    print(f"{'size':>10} {'ours ms/frame':>14} {'anchor ms/frame':>16} {'ours fps':>9}")
    for size in ((640, 480), (1280, 720)):
        reg = FrameRegistry()
        ours = OffscreenAR(size)
        win = offscreen_window(size)
        ren = vtkRenderer()
        tex = vtkTexture()
        ren.SetBackgroundTexture(tex)
        ren.TexturedBackgroundOn()
        win.AddRenderer(ren)
        t_ours, t_anchor = [], []
        for i in range(args.frames + 3):
            img = images[i % len(images)].copy()
            t0 = time.perf_counter()
            ours.render(scene_for(i, reg, img), reg)
            t1 = time.perf_counter()
            tex.SetInputData(bgr_to_vtk_image(img))
            win.Render()
            read_pixels(win)
            t2 = time.perf_counter()
            if i >= 3:  # warm-up: shader compilation
                t_ours.append(t1 - t0)
                t_anchor.append(t2 - t1)
        mo, ma = statistics.median(t_ours) * 1e3, statistics.median(t_anchor) * 1e3
        print(f"{size[0]:>5}x{size[1]:<4} {mo:>14.1f} {ma:>16.1f} {1e3 / mo:>9.1f}")
        ours.close()
        win.Finalize()


if __name__ == "__main__":
    main()
