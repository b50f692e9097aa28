"""The paper's accuracy experiments staged in the simulation (paper 003, "Results", Tables I-IV), plus the
absolute errors against the simulator's truth that the paper could not measure.

- Positioning: 15 positions X_i,0 over the working volume (5 across x 3 depths, 35-55 mm), the needle's
  orientation constant; around each, 8 shifts of 0.1 mm (a ring in the x-z plane, the table's two axes).
  Table I: |d_X - d_Y| of the distances to the reference X_0,0 / Y_0,0.  Table III / IV: distances and per-axis
  deviations after a rigid registration of the estimates Y onto the table positions X (Umeyama).
- Angular: 5 positions, the plane inclined by alpha = 0, 30, 60 deg and alpha +- 5 deg; Table II: the error of the
  measured angle to the reference normal n_0 against the true angle beta.

Each measurement is one fresh detection on a still frame (``experiment_frames`` frames averaged).  The needle
is held still by ``surgapp.sim.needle.hold``; the camera keeps its own scripted motion, so positions are set
relative to the camera at each frame.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.geometry import umeyama_fit
from surgapp.results.stats import describe
from surgapp.vision.circle_pose import normal_angle
from surgapp_needle_ar.tracking import METHODS, NeedleTracker

SHIFT_M = 1e-4


def run_experiments(ctx: Any, camera: Any, lens: Any, needle: Any, th: Any, config: dict) -> dict:
    """Both methods on the positioning and angular protocols; tables and summaries."""
    from surgapp.sim.needle import hold
    world, body = ctx.world, config["needle_body"]
    size = tuple(int(v) for v in lens.calibration.size)

    def measure(T_cam_needle: np.ndarray) -> dict:
        world.sync()
        world.publish(world.clock())
        T_wc = ctx.frames.lookup("world", camera.frame)
        hold(world, body, T_wc @ T_cam_needle)
        est = {m: [] for m in METHODS}
        for _ in range(config["experiment_frames"]):
            frame = camera.grab()
            for m in METHODS:
                t = NeedleTracker(m, lens, size, needle, th)
                r = t.process(frame.image, window=(0, 0, *size), update=False)
                est[m].append(r.pose)
        out = {}
        for m, poses in est.items():
            good = [p for p in poses if p is not None]
            if not good:
                out[m] = None
                continue
            n = np.array([p.normal if p.normal @ good[0].normal >= 0 else -p.normal for p in good]).mean(axis=0)
            out[m] = (np.mean([p.center for p in good], axis=0), n / np.linalg.norm(n))
        return out

    ctx.log.info("needle_ar: experiments (positioning 15 x 9 frames, angular 5 x 3 x 3)")
    positioning = _positioning(measure)
    angular = _angular(measure)
    tables = {"table1_relative": positioning["table1"], "table3_absolute_registered": positioning["table3"],
              "table4_axes_registered": positioning["table4"], "table_absolute_truth": positioning["truth"],
              "table2_angular": angular["table2"], "positioning_points": positioning["points"]}
    return {"positioning": positioning["summary"], "angular": angular["summary"], "tables": tables}


def _positions() -> list[np.ndarray]:
    """15 centres (camera frame, m): 5 across the view x 3 depths, in front of the simulated tissue (about
    63 mm from the endoscope: farther positions would put the needle inside it)."""
    out = []
    for z in (0.035, 0.045, 0.055):
        half = 0.45 * z * 0.8  # within the image
        for x in np.linspace(-half, half, 5):
            out.append(np.array([x, 0.0, z]))
    return out


def _pose(centre: np.ndarray, tilt_deg: float, axis: str = "x") -> np.ndarray:
    """A needle pose: its normal facing the camera, inclined by ``tilt_deg`` about the camera's x (or y) axis."""
    T = np.eye(4)
    face = Rotation.from_euler("x", 180, degrees=True)  # needle z toward the camera
    T[:3, :3] = (Rotation.from_euler(axis, tilt_deg, degrees=True) * face).as_matrix()
    T[:3, 3] = centre
    return T


def _positioning(measure) -> dict:
    shifts = [SHIFT_M * np.array([math.cos(a), 0.0, math.sin(a)]) for a in np.arange(8) * math.pi / 4]
    X, Y = {m: [] for m in METHODS}, {m: [] for m in METHODS}
    for i, c in enumerate(_positions()):
        for j, s in enumerate([np.zeros(3)] + shifts):
            got = measure(_pose(c + s, 20.0))
            for m in METHODS:
                if got[m] is not None:
                    X[m].append((i, j, c + s))
                    Y[m].append(got[m][0])
    t1, t3, t4, tt, summary, points = [], [], [], [], {}, []
    for m in METHODS:
        if not X[m]:
            continue
        Xa = np.array([x for _, _, x in X[m]])
        Ya = np.array(Y[m])
        ref = next((k for k, (i, j, _) in enumerate(X[m]) if i == 0 and j == 0), 0)
        dX = np.linalg.norm(Xa - Xa[ref], axis=1)
        dY = np.linalg.norm(Ya - Ya[ref], axis=1)
        rel = 1e3 * np.abs(dX - dY)
        fit = umeyama_fit(Ya, Xa)
        reg = Ya @ fit.R.T + fit.t
        dev = 1e3 * (reg - Xa)
        absd = np.linalg.norm(dev, axis=1)
        truth = 1e3 * np.linalg.norm(Ya - Xa, axis=1)
        t1.append({"method": m, **_stats(rel)})
        t3.append({"method": m, **_stats(absd)})
        for k, ax in enumerate("xyz"):
            t4.append({"method": m, "axis": ax, **_stats(np.abs(dev[:, k]))})
        tt.append({"method": m, **_stats(truth)})
        points += [{"method": m, "position": i, "shift": j, "x_mm": 1e3 * x[0], "y_mm": 1e3 * x[1], "z_mm": 1e3 * x[2],
                    "error_mm": e, "relative_mm": r} for (i, j, x), e, r in zip(X[m], truth, rel)]
        summary[m] = {"points": int(len(Xa)), "relative_mean_mm": float(rel.mean()), "relative_max_mm": float(rel.max()),
                      "registered_mean_mm": float(absd.mean()), "truth_median_mm": float(np.median(truth))}
    return {"table1": t1, "table3": t3, "table4": t4, "truth": tt, "summary": summary, "points": points}


def _angular(measure) -> dict:
    rows, summary = [], {}
    eps = 5.0
    for alpha in (0.0, 30.0, 60.0):
        errs = {m: [] for m in METHODS}
        for i, c in enumerate(_positions()[5:10]):  # the middle depth's 5 positions
            got = {a: measure(_pose(c, a, "y")) for a in (alpha, alpha - eps, alpha + eps)}
            for m in METHODS:
                if got[alpha][m] is None:
                    continue
                n0 = got[alpha][m][1]
                for a in (alpha - eps, alpha + eps):
                    if got[a][m] is not None:
                        errs[m].append(abs(math.degrees(normal_angle(got[a][m][1], n0)) - eps))
        for m in METHODS:
            rows.append({"method": m, "alpha_deg": alpha, **_stats(np.array(errs[m]))})
            summary.setdefault(m, {})[f"alpha_{int(alpha)}_mean_deg"] = float(np.mean(errs[m])) if errs[m] else math.nan
    return {"table2": rows, "summary": summary}


def _stats(values: np.ndarray) -> dict:
    d = describe(values)
    return {"n": d["n"], "mean": d["mean"], "std": d["std"], "median": d["median"], "max": d["max"]}
