"""Benchmark camera_calib's calibration beside a plain OpenCV loop on the same images, in the same run.

    python bench/calibration.py [--repeats N] [--json PATH]

1. Calibrating 25 views at 640x480 (a 9 x 6 chessboard warped through a known K with lens distortion).
   ours = what ``surgapp run camera-calib-images`` does with an image folder, minus file reading and recording:
   the plugin's ``Capture`` in batch mode (``selection = "all"``, ``refine = "none"``, the defaults) per image,
   then ``surgapp.vision.calibrate.calibrate_views`` (outlier-view check, std devs and per-view errors).
   anchor = OpenCV's reference pipeline, its calibration sample step by step (findChessboardCorners +
   cornerSubPix 11x11 + calibrateCamera).  Like with like: the same detector with the same flags
   (findChessboardCorners, adaptive threshold + normalise, its defaults), the same cornerSubPix criteria
   (30 iterations / 0.001 px) with a half window of at most the anchor's 11 (smaller only where the corners are
   closer than 2.5 x 11 px, so this set runs 8-11), the same ``calibrateCamera`` flags (0: 5 coefficients) and
   criteria; ours also computes the intrinsics' standard deviations and per-view errors, which the anchor does
   not (``calibrate.intrinsic_std_devs``: calibrateCameraExtended's figures, without its SVD of the whole
   JtJ), and would re-solve if a view were an outlier (none is here).  Both results' focal / principal-point
   errors against the true K are printed.  Target: no slower than 1.2x.  ``refine = "edges"`` (our edge
   refinement, off by default) is timed too, for information.
2. Live view selection at 1280x720 on one core (cv2.setNumThreads(1)): ours = the plugin's ``Capture.add``
   on a ChArUco board moving and pausing (half-size pre-screen, full-size detection for taken views);
   anchor = a bare ``CharucoDetector.detectBoard`` at full size.  Target: >= 25 frames/s.

Calibration is timed in wall-clock time and in process CPU time (``time.process_time``: all threads, OpenCV's
included), each the median of ``--repeats`` runs (and the ratio of the fastest runs' CPU times), ours and the
anchor interleaved; selection in wall-clock and this thread's CPU time.  On a loaded machine the wall time
measures the machine and even the CPU time does not measure the code alone (the two cores share caches and
execution units with the other processes): instruction counts do, e.g. ``valgrind --tool=callgrind`` on N runs
of each minus a run without them (2026-12-17: ours 0.517e9 instructions per 25 views, the anchor 0.505e9: 1.02x).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.vision.boards import parse_board
from surgapp.vision.calibrate import calibrate_views
from surgapp_camera_calib.capture import Capture

K = np.array([[600.0, 0, 320.5], [0, 598.0, 240.2], [0, 0, 1]])
DIST = np.array([-0.15, 0.06, 0.0005, -0.0003, 0.0])
CHESS = {"kind": "chessboard", "cols": 9, "rows": 6, "square_length_m": 0.025}
CHARUCO = {"kind": "charuco", "cols": 10, "rows": 7, "square_length_m": 0.03, "marker_length_m": 0.021,
           "dictionary": "DICT_4X4_50"}


def render(spec, T: np.ndarray, K: np.ndarray, size: tuple[int, int], dist: np.ndarray, rng, n: int = 2) -> np.ndarray:
    """The board seen from ``T`` (T_camera_board) through K and ``dist``: an exact pinhole warp at n x, area-averaged,
    then distorted by remapping, plus noise (sigma 1.5 grey levels)."""
    px_per_m = 4000.0
    tex = spec.render(px_per_m)
    m = (tex.shape[1] - spec.extent[0] * px_per_m) / 2
    A = np.array([[1 / px_per_m, 0, (0.5 - m) / px_per_m], [0, 1 / px_per_m, (0.5 - m) / px_per_m], [0, 0, 1]])
    Kh = np.diag([n, n, 1.0]) @ K
    Kh[:2, 2] += (n - 1) / 2
    H = Kh @ np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]]) @ A
    hi = cv2.warpPerspective(tex, H, (size[0] * n, size[1] * n), flags=cv2.INTER_LINEAR, borderValue=140)
    ideal = cv2.resize(hi, size, interpolation=cv2.INTER_AREA)
    u, v = np.meshgrid(np.arange(size[0], dtype=np.float32), np.arange(size[1], dtype=np.float32))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    norm = cv2.undistortPoints(pts, K, dist).reshape(-1, 2)
    mx = (K[0, 0] * norm[:, 0] + K[0, 2]).reshape(size[1], size[0]).astype(np.float32)
    my = (K[1, 1] * norm[:, 1] + K[1, 2]).reshape(size[1], size[0]).astype(np.float32)
    img = cv2.remap(ideal, mx, my, cv2.INTER_LINEAR, borderValue=140)
    return np.clip(img + rng.normal(scale=1.5, size=img.shape), 0, 255).astype(np.uint8)


def pose(rng, spec, tilt_deg: float = 35.0, z=(0.35, 0.55)) -> np.ndarray:
    R = Rotation.from_euler("xyz", [*rng.uniform(-tilt_deg, tilt_deg, 2), rng.uniform(-20, 20)],
                            degrees=True).as_matrix()
    c = np.array([spec.extent[0] / 2, spec.extent[1] / 2, 0])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.04, 0.04), rng.uniform(*z)]) - R @ c
    return T


def reference_pipeline(images: list[np.ndarray], spec) -> tuple[np.ndarray, float, int]:
    """OpenCV's own calibration sample, step by step."""
    objp = np.zeros((spec.cols * spec.rows, 3), np.float32)
    objp[:, :2] = np.mgrid[0:spec.cols, 0:spec.rows].T.reshape(-1, 2) * spec.square_length
    objs, imgs = [], []
    for g in images:
        ok, corners = cv2.findChessboardCorners(g, (spec.cols, spec.rows), None)
        if ok:
            corners = cv2.cornerSubPix(g, corners, (11, 11), (-1, -1),
                                       (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001))
            objs.append(objp)
            imgs.append(corners)
    rms, Kr, _, _, _ = cv2.calibrateCamera(objs, imgs, images[0].shape[::-1], None, None)
    return Kr, rms, len(objs)


def ours(images: list[np.ndarray], spec, refine: str = "none") -> tuple[np.ndarray, float, int]:
    """The plugin's batch path on the images (see the module docstring)."""
    capture = Capture(spec, "all", refine=refine)
    for i, g in enumerate(images):
        capture.add(SimpleNamespace(image=g, index=i, stamp=float(i)))
    views = capture.views
    out = calibrate_views([v.object_points for v in views], [v.image_points for v in views], capture.stats.size)
    return out.final.K, out.final.rms_px, len(out.final.views)


def focal_pct(Kx: np.ndarray) -> float:
    return float(100 * max(abs(Kx[0, 0] / K[0, 0] - 1), abs(Kx[1, 1] / K[1, 1] - 1)))


def pp_px(Kx: np.ndarray) -> float:
    return float(np.hypot(*(Kx[:2, 2] - K[:2, 2])))


def errors(Kx: np.ndarray) -> str:
    return f"focal {focal_pct(Kx):.3f} %, pp {pp_px(Kx):.2f} px"


def bench_calibration(repeats: int) -> dict:
    rng = np.random.default_rng(0)
    spec = parse_board(CHESS, "bench")
    images = [render(spec, pose(rng, spec), K, (640, 480), DIST, rng) for _ in range(25)]
    t_ours, t_edges, t_ref = [], [], []  # (wall, CPU) seconds

    def timed(into: list, fn, *args):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn(*args)
        into.append((time.perf_counter() - t0, time.process_time() - c0))
        return out

    for _ in range(repeats):
        K_o, rms_o, n_o = timed(t_ours, ours, images, spec, "none")
        K_r, rms_r, n_r = timed(t_ref, reference_pipeline, images, spec)
        K_e, rms_e, n_e = timed(t_edges, ours, images, spec, "edges")
    (o, oc), (e, ec), (r, rc) = ([statistics.median(x[k] for x in t) for k in (0, 1)]
                                 for t in (t_ours, t_edges, t_ref))
    least = min(x[1] for x in t_ours) / min(x[1] for x in t_ref)  # the least disturbed runs' CPU times
    print(f"calibrate 25 views 640x480: ours {o * 1e3:.0f} ms wall, {oc * 1e3:.0f} ms CPU ({n_o} views, RMS "
          f"{rms_o:.3f} px, {errors(K_o)})  anchor OpenCV reference {r * 1e3:.0f} ms wall, {rc * 1e3:.0f} ms CPU "
          f"({n_r} views, RMS {rms_r:.3f} px, {errors(K_r)})  ratio {o / r:.2f}x wall, {oc / rc:.2f}x CPU "
          f"(medians; fastest runs {least:.2f}x CPU) (target <= 1.2x)")
    print(f"  ours with refine = edges (not the default): {e * 1e3:.0f} ms wall, {ec * 1e3:.0f} ms CPU (RMS "
          f"{rms_e:.3f} px, {errors(K_e)}), {e / r:.2f}x wall, {ec / rc:.2f}x CPU")
    return {"calibrate_ms": 1e3 * o, "calibrate_cpu_ms": 1e3 * oc, "reference_ms": 1e3 * r,
            "reference_cpu_ms": 1e3 * rc, "ratio": o / r, "cpu_ratio": oc / rc, "cpu_ratio_fastest": least,
            "calibrate_refine_edges_ms": 1e3 * e, "ratio_refine_edges": e / r, "cpu_ratio_refine_edges": ec / rc,
            "ours_rms_px": rms_o, "ours_refine_edges_rms_px": rms_e, "reference_rms_px": rms_r,
            "ours_focal_error_pct": focal_pct(K_o), "reference_focal_error_pct": focal_pct(K_r),
            "ours_pp_error_px": pp_px(K_o), "reference_pp_error_px": pp_px(K_r),
            "ours_views": n_o, "reference_views": n_r}


def bench_selection(frames: int) -> dict:
    cv2.setNumThreads(1)
    rng = np.random.default_rng(1)
    spec = parse_board(CHARUCO, "bench")
    size = (1280, 720)
    Kw = np.array([[1000.0, 0, 639.5], [0, 1000.0, 359.5], [0, 0, 1]])
    stream = []
    for _ in range(frames // 6):  # each pose held 4 frames, then 2 moving frames
        T0, T1 = pose(rng, spec, 30.0, (0.5, 0.8)), pose(rng, spec, 30.0, (0.5, 0.8))
        still = render(spec, T0, Kw, size, np.zeros(5), rng)
        stream += [still] * 4 + [render(spec, T1, Kw, size, np.zeros(5), rng)] * 2
    cap = Capture(spec, "live")
    t0, c0 = time.perf_counter(), time.thread_time()
    for i, g in enumerate(stream):
        cap.add(SimpleNamespace(image=g, index=i, stamp=i / 30))
    ours_s, ours_cpu = (time.perf_counter() - t0) / len(stream), (time.thread_time() - c0) / len(stream)
    detector = cv2.aruco.CharucoDetector(spec.cv_board())
    t0, c0 = time.perf_counter(), time.thread_time()
    for g in stream:
        detector.detectBoard(g)
    bare, bare_cpu = (time.perf_counter() - t0) / len(stream), (time.thread_time() - c0) / len(stream)
    print(f"live view selection 1280x720, one core: ours {1 / ours_s:.1f} frames/s wall, {1 / ours_cpu:.1f} by CPU "
          f"time ({len(cap.views)} views of {len(stream) // 6} poses)  anchor bare CharucoDetector {1 / bare:.1f} "
          f"frames/s wall, {1 / bare_cpu:.1f} by CPU time  (target >= 25)")
    return {"selection_fps": 1 / ours_s, "selection_cpu_fps": 1 / ours_cpu, "bare_detector_fps": 1 / bare,
            "bare_detector_cpu_fps": 1 / bare_cpu, "views": len(cap.views), "poses": len(stream) // 6}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    print(f"load: {os.getloadavg()[0]:.2f} (1 min), {os.cpu_count()} cores")
    out = {"load_1min": os.getloadavg()[0], **bench_calibration(args.repeats), **bench_selection(args.frames)}
    if args.json:
        from surgapp.results.fileio import atomic_write_json
        atomic_write_json(args.json, out, overwrite=True)


if __name__ == "__main__":
    main()
