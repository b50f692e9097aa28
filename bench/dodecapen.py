"""DodecaPen tracking: ours against plain OpenCV and scikit-surgeryarucotracker on the same rendered frames.

    python bench/dodecapen.py [--frames 10] [--captures 2] [--json PATH] [--seed 0] [--repeat 1] [--interleave]

Renders 1280x720 frames of the simulated pen (22 mm dodecahedron, 20 mm DICT_4X4_50 markers, sensor noise
1.5 grey levels, 1 px motion blur) under scripted hand motions at 0.15, 0.20, ..., 0.50 m, then tracks
them with one thread (``cv2.setNumThreads(1)``) three ways, all given the pen's true marker layout and
the true intrinsics (so only tracking differs):

- ours: ``surgapp_dodecapen.tracking.PenTracker``: while it follows the pen (from the third frame of a
  capture) no ArUco detection: the pose predicted at constant velocity is fitted straight on the edge points
  of the model's markers facing the camera, sampled where it projects them (``surgapp.vision.edge_pose``: one
  6-dof Gauss-Newton; bits and edge shift read again every 4 frames and for a marker coming into view; the
  points' residuals checked against their own noise); otherwise, and when that fails, detection in a region
  of interest shrunk for detection (full frame when it misses), corners fitted on the marker edges and
  corrected for the edge shift measured on their borders, SQPnP + LM, oblique markers dropped, single-marker
  flip rejection.  Each pose with its tip covariance;
- opencv: what a user writes first: ``ArucoDetector`` with default parameters, ``Board.matchImagePoints``
  and ``solvePnP`` (its default iterative method) on every detected corner;
- sksurgery: scikit-surgeryarucotracker's ``ArUcoTracker`` with the pen as a rigid body.  It calls
  ``cv2.aruco.detectMarkers`` and ``estimatePoseSingleMarkers``, which OpenCV 5 removed, and imports
  ``imshowtk``: the shims below restore them for this benchmark only (install it with
  ``pip install --no-deps scikit-surgeryarucotracker``, the ``bench`` extra).

Each method runs through all the frames on its own; ``--interleave`` makes them take turns on each frame
(their order rotating: the load of other processes falls on all alike, and each finds the CPU caches as the
others left them); ``--repeat N`` passes over the frames N times and keeps each frame's least time.  Prints
each method's median time per frame (wall, and the thread's CPU time: under load the wall time mostly
measures the other processes), mean translation / rotation error against the simulator's truth and the
share of frames tracked, with ours' ratios to the others, how well ours' per-pose tip covariance predicts
its tip errors (shares within 1 / 2 / 3 sigma, ``tip_within_sigma_pct``) and which path each of ours' frames
took with its CPU time (``paths``: followed without detection, region, fallback, full); ``--json PATH`` writes
``{"ours": {"ms_median", "cpu_ms_median", "trans_mm_mean", "rot_deg_mean", "tracked_pct"}, "opencv": {...},
"sksurgery": {...}}``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import types
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "plugins"))

from surgapp.sim import degrade  # noqa: E402
from surgapp.sim.pen import HandMotion  # noqa: E402
from surgapp.sim.world import SimWorld, look_at  # noqa: E402
from surgapp.vision.errors import pose_error  # noqa: E402
from surgapp_dodecapen.pen_model import PenModel  # noqa: E402
from surgapp_dodecapen.evaluation import CHI2_3  # noqa: E402
from surgapp_dodecapen.tracking import PenTracker  # noqa: E402

DISTANCES = (0.15, 0.20, 0.25, 0.30, 0.35, 0.40, 0.45, 0.50)
SIZE = (1280, 720)
K = np.array([[920.0, 0, 641.5], [0, 920.0, 358.5], [0, 0, 1]])
DIST = np.zeros(5)


def render_frames(frames: int, captures: int, seed: int) -> tuple[list, PenModel]:
    """[(capture id, distance, BGR image, T_camera_pen true)], and the pen's true model."""
    rng = np.random.default_rng(seed)
    world = SimWorld.from_config({"renderer": "auto", "background": [0.22, 0.22, 0.24],
                                  "bodies": [{"name": "pen", "kind": "pen"}]}, seed=seed)
    g = world.body("pen").meta["pen"]
    model = PenModel(g.ids, g.corners, g.marker_size, g.dictionary, g.tip, source="the simulator's true pen")
    T_world_cam = look_at([0, 0, 0], [0, 1, 0])
    out = []
    for d in DISTANCES:
        for c in range(captures):
            from scipy.spatial.transform import Rotation
            T0 = np.eye(4)
            T0[:3, :3] = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
            T0[:3, 3] = [0, d, 0]
            hand = HandMotion.random(rng, amplitude=0.02, turn_rate=90.0)
            for k in range(frames):
                T = hand(k / 30, T0)
                world.set_body_pose("pen", T)
                img = world.render(T_world_cam, K, SIZE)
                img = degrade.motion_blur(img, 1.0, 30.0)
                img = degrade.photometric(img, 1.0, 1.5, rng)
                out.append((f"{d}-{c}", d, img, np.linalg.inv(T_world_cam) @ T))
    world.close()
    return out, model


# ---------------------------------------------------------------------------------------------- methods

class Ours:
    name = "ours"

    def __init__(self, model: PenModel) -> None:
        self.tracker = PenTracker(model, K, DIST)
        self.model = model
        self.last = None

    def reset(self) -> None:
        self.tracker.reset()

    def __call__(self, img: np.ndarray) -> np.ndarray | None:
        self.last = self.tracker(img)
        return self.last.T

    def tip_error_sigmas(self, T_true: np.ndarray) -> tuple[np.ndarray, float] | None:
        """The last pose's tip error per axis in its predicted sigmas, and its squared Mahalanobis length."""
        t = self.last
        if t is None or t.tip_covariance is None:
            return None
        e = t.tip - (T_true[:3, :3] @ self.model.tip + T_true[:3, 3])
        return np.abs(e) / np.sqrt(np.diag(t.tip_covariance)), float(e @ np.linalg.solve(t.tip_covariance, e))


class PlainOpenCV:
    name = "opencv"

    def __init__(self, model: PenModel) -> None:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, model.dictionary))
        self.detector = cv2.aruco.ArucoDetector(d, cv2.aruco.DetectorParameters())
        self.board = model.cv_board()

    def reset(self) -> None:
        pass

    def __call__(self, img: np.ndarray) -> np.ndarray | None:
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        corners, ids, _ = self.detector.detectMarkers(gray)
        if ids is None:
            return None
        obj, pts = self.board.matchImagePoints(corners, ids)
        if obj is None or len(obj) < 4:
            return None
        ok, rvec, tvec = cv2.solvePnP(obj, pts, K, DIST)
        if not ok:
            return None
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = tvec.ravel()
        return T


def install_sksurgery_shims() -> None:
    """OpenCV 5 removed cv2.aruco.detectMarkers and estimatePoseSingleMarkers; imshowtk is a GUI helper."""
    def detect_markers(image, dictionary, parameters=None):
        det = cv2.aruco.ArucoDetector(dictionary, parameters or cv2.aruco.DetectorParameters())
        corners, ids, rejected = det.detectMarkers(image)
        return corners, (None if ids is None else ids.reshape(-1, 1)), rejected

    def estimate_pose_single_markers(corners, length, camera_matrix, dist):
        h = length / 2
        obj = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], dtype=np.float64)
        rvecs, tvecs = [], []
        for c in corners:
            _, r, t = cv2.solvePnP(obj, np.asarray(c, np.float64).reshape(4, 2), camera_matrix, dist,
                                   flags=cv2.SOLVEPNP_ITERATIVE)
            rvecs.append(r.reshape(1, 3))
            tvecs.append(t.reshape(1, 3))
        return np.array(rvecs), np.array(tvecs), obj

    cv2.aruco.detectMarkers = detect_markers
    cv2.aruco.estimatePoseSingleMarkers = estimate_pose_single_markers
    shim = types.ModuleType("imshowtk.imshowtk")

    class ImshowTk:
        def __init__(self, *args, **kw):
            self.in_use = False

        def imshow(self, *args, **kw):
            pass

    shim.ImshowTk = ImshowTk
    sys.modules.setdefault("imshowtk", types.ModuleType("imshowtk"))
    sys.modules["imshowtk.imshowtk"] = shim


class SkSurgery:
    name = "sksurgery"

    def __init__(self, model: PenModel, folder: Path) -> None:
        install_sksurgery_shims()
        from sksurgeryarucotracker.arucotracker import ArUcoTracker
        table = folder / "dodecapen.txt"
        rows = [[m, *(1000 * model.corners[k]).ravel()] for k, m in enumerate(model.ids)]
        np.savetxt(table, np.array(rows), fmt="%.6f")
        self.tracker = ArUcoTracker({"video source": "none", "aruco dictionary": model.dictionary,
                                     "marker size": 1000 * model.marker_size, "camera projection": K,
                                     "camera distortion": DIST.reshape(1, 5), "smoothing buffer": 1,
                                     "rigid bodies": [{"name": "pen", "filename": str(table),
                                                       "aruco dictionary": model.dictionary}]})
        self.tracker.start_tracking()

    def reset(self) -> None:
        pass

    def __call__(self, img: np.ndarray) -> np.ndarray | None:
        ports, _, _, matrices, _ = self.tracker.get_frame(img)
        T = np.asarray(matrices[ports.index("pen")], dtype=float)
        if not np.all(np.isfinite(T)):
            return None
        T = T.copy()
        T[:3, 3] /= 1000.0
        return T


# ---------------------------------------------------------------------------------------------- run

class _Record:
    """One method's figures over the frames: per frame the least wall and thread-CPU time over the passes, and
    the first pass's errors, coverage and paths (the passes give the same poses: each capture starts afresh)."""

    def __init__(self, n: int) -> None:
        self.times, self.cpu = np.full(n, np.inf), np.full(n, np.inf)
        self.trans, self.rot, self.tracked = [], [], 0
        self.axis, self.ellipsoid, self.paths = [], [], {}

    def add(self, method, k: int, first: bool, T, T_true, wall: float, cpu: float) -> None:
        self.times[k], self.cpu[k] = min(self.times[k], wall), min(self.cpu[k], cpu)
        if not first:
            return
        if getattr(method, "last", None) is not None:  # ours: which path the frame took
            self.paths.setdefault(_path(method.last), []).append(k)
        if T is not None:
            e = pose_error(T, T_true)
            self.tracked += 1
            self.trans.append(e.translation_mm)
            self.rot.append(e.rotation_deg)
            sig = method.tip_error_sigmas(T_true) if hasattr(method, "tip_error_sigmas") else None
            if sig is not None:
                self.axis += list(sig[0])
                self.ellipsoid.append(sig[1])

    def figures(self) -> dict:
        out = {}
        if self.axis:  # how often the tip error is within k predicted sigma (normal: 68.3 / 95.4 / 99.7 %)
            a, m = np.array(self.axis), np.array(self.ellipsoid)
            out = {"tip_within_sigma_pct": [round(100 * float(np.mean(a <= k)), 1) for k in (1, 2, 3)],
                   "tip_within_ellipsoid_pct": [round(100 * float(np.mean(m <= q)), 1) for q in CHI2_3.values()]}
        if self.paths:
            out["paths"] = {k: {"frames": len(v), "cpu_ms_median": round(1000 * float(np.median(self.cpu[v])), 3)}
                            for k, v in sorted(self.paths.items())}
        return out | {"ms_median": round(1000 * float(np.median(self.times)), 3),
                      "cpu_ms_median": round(1000 * float(np.median(self.cpu)), 3),
                      "trans_mm_mean": round(float(np.mean(self.trans)), 4) if self.trans else None,
                      "rot_deg_mean": round(float(np.mean(self.rot)), 4) if self.rot else None,
                      "tracked_pct": round(100 * self.tracked / len(self.times), 2)}


def measure(methods: list, frames: list, repeat: int = 1, interleave: bool = False) -> dict:
    """Each method's wall time per frame (the figure the targets name) and thread CPU time (what a loaded
    machine distorts least), errors against the truth, frames tracked.  Each method runs through all the frames
    on its own (its working set stays in the CPU's caches from frame to frame, as in any one-method loop); with
    ``interleave`` the methods take turns on each frame instead (their order rotating), so a burst of load falls
    on all alike and each one finds the caches as the others left them (closer to a tracker inside an
    application that does other work between frames).  With ``repeat`` > 1 all frames are passed again and
    each frame's least time kept."""
    records = {m.name: _Record(len(frames)) for m in methods}

    def one(m, k: int, rep: int) -> None:
        _, _, img, T_true = frames[k]
        t0, c0 = time.perf_counter(), time.thread_time()
        T = m(img)
        records[m.name].add(m, k, rep == 0, T, T_true, time.perf_counter() - t0, time.thread_time() - c0)

    def starts(k: int) -> bool:
        return k == 0 or frames[k][0] != frames[k - 1][0]

    for rep in range(repeat):
        if interleave:
            for k in range(len(frames)):
                for m in methods[k % len(methods):] + methods[:k % len(methods)]:
                    if starts(k):
                        m.reset()
                    one(m, k, rep)
        else:
            for m in methods:
                for k in range(len(frames)):
                    if starts(k):
                        m.reset()
                    one(m, k, rep)
    return {name: r.figures() for name, r in records.items()}


def _path(track) -> str:
    """followed (no detection), region (detection around the last projection), fallback (the region missed: full
    frame too), full (no previous pose), lost."""
    if track.predicted:
        return "followed"
    if not track.found:
        return "lost"
    return "fallback" if track.fallback else ("full" if track.roi is None else "region")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=10, help="frames per capture")
    ap.add_argument("--captures", type=int, default=2, help="captures per distance")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--repeat", type=int, default=1, help="passes over the frames; each frame's least time is kept")
    ap.add_argument("--interleave", action="store_true",
                    help="the methods take turns on each frame (cold caches) instead of each running alone")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    frames, model = render_frames(args.frames, args.captures, args.seed)
    print(f"{len(frames)} frames {SIZE[0]}x{SIZE[1]} at {DISTANCES[0]}-{DISTANCES[-1]} m; load {os.getloadavg()}")
    with tempfile.TemporaryDirectory() as tmp:
        methods = [Ours(model), PlainOpenCV(model)]
        try:
            methods.append(SkSurgery(model, Path(tmp)))
        except ImportError as e:
            print(f"sksurgery: not installed ({e}); pip install --no-deps scikit-surgeryarucotracker")
        results = measure(methods, frames, args.repeat, args.interleave)
    print(f"load average after: {os.getloadavg()}")
    print(f"{'method':<10} {'ms/frame':>9} {'cpu ms':>7} {'trans mm':>9} {'rot deg':>8} {'tracked %':>9}")
    for name, r in results.items():
        print(f"{name:<10} {r['ms_median']:>9.2f} {r['cpu_ms_median']:>7.2f} {r['trans_mm_mean'] or float('nan'):>9.3f} "
              f"{r['rot_deg_mean'] or float('nan'):>8.3f} {r['tracked_pct']:>9.1f}")
    ours = results["ours"]
    for name, r in results.items():
        if name != "ours" and r["trans_mm_mean"] and ours["trans_mm_mean"]:
            print(f"ours vs {name}: {r['ms_median'] / ours['ms_median']:.1f}x faster "
                  f"({r['cpu_ms_median'] / ours['cpu_ms_median']:.1f}x in CPU time), "
                  f"{r['trans_mm_mean'] / ours['trans_mm_mean']:.1f}x lower translation error, "
                  f"{r['rot_deg_mean'] / ours['rot_deg_mean']:.1f}x lower rotation error")
    print("targets: ours <= 2.5 ms median, <= 0.2 mm / 0.2 deg; vs sksurgery >= 5x faster, >= 10x / 2.5x lower")
    if "paths" in ours:
        print("ours per path (frames, median thread CPU ms): " + ", ".join(
            f"{k} {v['frames']} at {v['cpu_ms_median']:.2f}" for k, v in ours["paths"].items()))
    if "tip_within_sigma_pct" in ours:
        print(f"ours' tip covariance: per-axis tip errors within 1/2/3 sigma {ours['tip_within_sigma_pct']} %, "
              f"in the 1/2/3-sigma ellipsoids {ours['tip_within_ellipsoid_pct']} % (normal: 68.3 / 95.4 / 99.7)")
    if args.json:
        from surgapp.results.fileio import atomic_write_json
        atomic_write_json(args.json, results, overwrite=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
