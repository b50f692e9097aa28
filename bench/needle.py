"""Benchmark the needle_ar plugin's per-frame tracking (both methods, the same frames) and the navigation aid.

    python bench/needle.py [--frames N] [--json PATH]

One thread (``cv2.setNumThreads(1)``), 800 x 600 frames rendered by the needle-sim session's world (the sim
endoscope, the needle over the organ), every 4th frame of the free-motion sequence.  Per method: the median
time per frame with the search window (tracking state carried frame to frame) and on the full frame (no
window), wall clock, the thread's CPU time (what a loaded machine still measures) and each frame's best wall
time over the repeats (the median of those: near the quiet machine's figure when others load it); and each
windowed frame's least thread CPU over the repeats (the frames the median falls between, p90, the dearest frame:
a live view's stall; every frame's in the JSON).  Anchor,
in the same run: what a user writes first with OpenCV alone on the full frame (HSV ``inRange``,
``connectedComponentsWithStats``, ``fitEllipseDirect`` on every green pixel).  The navigation aid:
``vtkCutter`` plane cut + the ``vtkOBBTree`` visibility filter on a 1,000-face organ mesh (the paper's
500-1000), anchor the cut alone.  Targets (issue 16): <= 4 ms with the window, <= 15 ms full frame, <= 5 ms
for cut + visibility.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
import tomllib
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


STEP = 4  # every 4th frame of the sequence


def frames(n: int, step: int = STEP):
    """``n`` rendered frames of needle-sim and the camera's calibration (one world, then closed)."""
    from surgapp.devices.factory import DeviceEnv, open_device
    from surgapp.frames import FrameRegistry
    from surgapp.session.clock import SimClock
    from surgapp.sim.world import SimWorld

    cfg = tomllib.loads((ROOT / "sessions" / "needle-sim.toml").read_text())
    clock = SimClock()
    registry = FrameRegistry(clock=clock)
    world = SimWorld.from_config(cfg["sim"], seed=cfg["seed"], frames=registry, clock=clock)
    try:
        env = DeviceEnv(frames=registry, clock=clock, seed=cfg["seed"], world_factory=lambda: world)
        camera = open_device("camera", "camera", cfg["devices"]["camera"], env).open()
        images = []
        for _ in range(n):
            images.append(camera.grab().image)
            for _ in range(step - 1):
                world.step(1.0 / camera.fps)
        return images, camera.calibration
    finally:
        world.close()


def time_tracking(method: str, images, lens, repeats: int, steps: dict | None = None) -> tuple:
    """Median ms per frame with the search window (in sequence) and on the full frame (wall clock, then the
    thread's CPU time, then each frame's best wall time over the repeats: what a busy machine's quiet moments
    show), each windowed frame's least thread CPU over the repeats (ms, in frame order: which frames the
    median falls between, and the dearest frame, a live view's stall), and how many windowed frames got a pose
    (a tracker still searching its start area costs little and tracks nothing: the times mean little without it);
    ``steps`` collects the windowed frames' per-step wall times (ms) by step name."""
    from surgapp_needle_ar.disambiguation import NeedleGeometry
    from surgapp_needle_ar.segmentation import Thresholds
    from surgapp_needle_ar.tracking import NeedleTracker

    needle = NeedleGeometry(0.0085, 0.001, math.pi, grasp=1 / 3)  # the plugin's defaults
    size = (images[0].shape[1], images[0].shape[0])
    windowed, full, windowed_cpu, full_cpu = [], [], [], []
    posed = 0
    for k in range(repeats):
        tracker = NeedleTracker(method, lens, size, needle, Thresholds(), fps=30.0 / STEP)
        for img in images:
            t0, c0 = time.perf_counter(), time.thread_time()
            r = tracker.process(img)
            windowed.append(time.perf_counter() - t0)
            windowed_cpu.append(time.thread_time() - c0)
            posed += k == 0 and r.pose is not None
            if steps is not None:
                for name, ms in r.ms_steps.items():
                    steps.setdefault(name, []).append(ms)
        fresh = NeedleTracker(method, lens, size, needle, Thresholds())
        for img in images:
            t0, c0 = time.perf_counter(), time.thread_time()
            fresh.process(img, window=(0, 0, *size), update=False)
            full.append(time.perf_counter() - t0)
            full_cpu.append(time.thread_time() - c0)
    best = [1e3 * statistics.median(np.min(np.reshape(v, (repeats, len(images))), axis=0)) for v in (windowed, full)]
    each = 1e3 * np.min(np.reshape(windowed_cpu, (repeats, len(images))), axis=0)
    return (*(1e3 * statistics.median(v) for v in (windowed, full, windowed_cpu, full_cpu)), *best, each, posed)


def time_anchor(images, repeats: int) -> float:
    """OpenCV alone on the full frame: HSV inRange, components, fitEllipseDirect on every green pixel."""
    out = []
    for _ in range(repeats):
        for img in images:
            t0 = time.perf_counter()
            hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
            mask = cv2.inRange(hsv, (32, 38, 15), (80, 255, 255))
            n, labels, stats, _ = cv2.connectedComponentsWithStats(mask)
            keep = np.isin(labels, np.nonzero(stats[:, cv2.CC_STAT_AREA] >= 100)[0][1:])
            ys, xs = np.nonzero(keep)
            if len(xs) >= 5:
                cv2.fitEllipseDirect(np.column_stack([xs, ys]).astype(np.float32))
            out.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(out)


def time_mesh(repeats: int) -> tuple[float, float, int, float]:
    """Median ms of cut + visibility and of the cut alone on a ~1,000-face organ mesh, its faces, segments."""
    from surgapp.render.mesh_cut import MeshCutter, polydata_from_arrays
    from surgapp.sim.needle import _height_field, height_field_mesh

    heights = _height_field(23, (0.1, 0.08), 0.004, np.random.default_rng(0))
    V, _, _, F = height_field_mesh(heights, (0.1, 0.08))
    cutter = MeshCutter(polydata_from_arrays(V, F))
    rng = np.random.default_rng(1)
    both, cut, nseg = [], [], []
    eye = np.array([0.0, -0.03, 0.06])
    for _ in range(repeats):
        origin = np.array([rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), 0.003])
        normal = rng.normal(size=3)
        t0 = time.perf_counter()
        segs = cutter.cut(origin, normal)
        t1 = time.perf_counter()
        cutter.visible(segs, eye)
        t2 = time.perf_counter()
        cut.append(t1 - t0)
        both.append(t2 - t0)
        nseg.append(len(segs))
    return 1e3 * statistics.median(both), 1e3 * statistics.median(cut), cutter.faces, float(np.median(nseg))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    sys.path.insert(0, str(ROOT / "plugins"))
    from surgapp_needle_ar.ellipse import Lens

    images, calib = frames(args.frames)
    lens = Lens(calib)
    load = os.getloadavg()[0]
    out = {"load_average": load, "frames": len(images), "size": [images[0].shape[1], images[0].shape[0]]}
    print(f"needle_ar, {len(images)} frames 800x600, one thread, load average {load:.2f}")
    for method in ("paper", "ours"):
        steps: dict[str, list[float]] = {}
        w, f, wc, fc, wb, fb, each, posed = time_tracking(method, images, lens, args.repeats, steps)
        out[method] = {"ms_window": w, "ms_full": f, "cpu_ms_window": wc, "cpu_ms_full": fc,
                       "ms_window_best_of_repeats": wb, "ms_full_best_of_repeats": fb,
                       "cpu_ms_window_each_frame_least": [float(v) for v in each],
                       "ms_steps_window_median": {k: statistics.median(v) for k, v in steps.items()},
                       "frames_with_pose_window": int(posed)}
        print(f"  {method:5s}: {w:6.2f} ms with the search window, {f:6.2f} ms full frame  (targets 4 / 15); "
              f"thread CPU {wc:.2f} / {fc:.2f} ms; each frame's best of the repeats {wb:.2f} / {fb:.2f} ms")
        print(f"         a pose in {posed} of {len(images)} frames with the search window"
              + (" (the rest waiting for the needle to pass the start area in the image centre: their times are that"
                 " area's search)" if method == "paper" and 2 * posed < len(images) else ""))
        order = np.argsort(each)
        mid = order[(len(each) - 1) // 2], order[len(each) // 2]
        print(f"         each frame's least thread CPU with the window: median {np.median(each):.2f} ms (between frames "
              f"{mid[0]} and {mid[1]}), p90 {np.percentile(each, 90):.2f}, max {each.max():.2f} (frame {int(order[-1])})")
        print("         steps with the window, median wall ms where run: " + ", ".join(
            f"{k} {statistics.median(v):.2f} ({len(v)} frames)" for k, v in steps.items()))
    a = time_anchor(images, args.repeats)
    out["anchor_opencv_full_ms"] = a
    print(f"  anchor (OpenCV HSV + components + fitEllipseDirect, full frame): {a:6.2f} ms")
    both, cut, faces, nseg = time_mesh(50)
    out["mesh"] = {"ms_cut_visibility": both, "ms_cut_only": cut, "faces": faces, "segments": nseg}
    print(f"  mesh aid: cut + visibility {both:.2f} ms (cut alone {cut:.2f} ms), {faces} faces, "
          f"{nseg:.0f} segments  (target 5)")
    end = os.getloadavg()[0]  # the load at the end too: others' processes came or went during the run
    out["load_average_end"] = end
    print(f"  load average at the end {end:.2f} (at the start {load:.2f}; above ~1 the wall times carry others' work)")
    if args.json:
        from surgapp.results.fileio import atomic_write_json
        replaced = args.json.exists()  # a re-run's figures replace the last run's: said, not silent
        atomic_write_json(args.json, out, overwrite=True)
        print(f"  figures written to {args.json}" + (" (replacing the file there)" if replaced else ""))


if __name__ == "__main__":
    main()
