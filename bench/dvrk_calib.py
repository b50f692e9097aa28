"""Benchmark dvrk_calib's processing steps on synthetic data (paper 004: ~1 min of processing per step).

    python bench/dvrk_calib.py [--repeats N] [--json PATH]

Prints, beside an anchor measured in the same run on the same data:
(1) step 1, eq. 5 over 500 board samples (ours: least squares + outlier pass) - anchor: the paper's
    unsquared cost minimised by scipy's BFGS (fmincon's stand-in); target <= 1 s;
(2) step 2's fits (2 circles, 4 spheres, 1 line) and the base from the axes - anchor: the same fits' algebraic
    (Kasa) start only, numpy lstsq; target <= 50 ms; and, beyond the paper, the chain identification;
(3) step 3, g_PC from a 100-frame snapshot (averaging + eq. 3) - anchor: one eq. 3 product; target <= 1 ms.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from surgapp.geometry import invert, mean_T
from surgapp.kinematics.dh import psm_nominal_table, psm_true_offsets
from surgapp_dvrk_calib import step1_camera_marker as s1
from surgapp_dvrk_calib import step2_kinematics as s2
from surgapp_dvrk_calib import step3_update as s3
from surgapp_dvrk_calib.synthetic import PAPER_G_MDD, board_samples, noisy, pose, sweep_samples


CLOCK = time.perf_counter


def median_ms(fn, repeats: int) -> float:
    """Median time of ``fn()`` (ms) on CLOCK: wall time, or this process's CPU time with --cpu (on a machine
    shared with other jobs the CPU time is what an idle machine's wall time would be)."""
    out = []
    for _ in range(repeats):
        t0 = CLOCK()
        fn()
        out.append(CLOCK() - t0)
    return 1000 * statistics.median(out)


def paper_step1(samples, T_Md_D, alpha=0.01):
    """Eq. 5 as written: sum of |p_x| + alpha |angle|, BFGS from the closed-form mean."""
    start = mean_T([np.linalg.solve(s.T_Md_Mc, T_Md_D @ s.T_D_C) for s in samples])
    B = np.array([invert(s.T_D_C) @ invert(T_Md_D) @ s.T_Md_Mc for s in samples])

    def cost(x):
        X = np.eye(4)
        X[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix() @ start[:3, :3]
        X[:3, 3] = start[:3, 3] + x[3:]
        G = X @ B
        return float(np.linalg.norm(G[:, :3, 3], axis=1).sum() + alpha * Rotation.from_matrix(G[:, :3, :3]).magnitude().sum())

    return minimize(cost, np.zeros(6), method="BFGS")


def kasa_only(samples):
    for name in ("J1", "J2"):
        P = np.array([s.T_N_Mt[:3, 3] for s in samples if s.sweep == name])
        c = P.mean(axis=0)
        np.linalg.svd(P - c)
        np.linalg.lstsq(np.column_stack([2 * P, np.ones(len(P))]), np.sum(P * P, axis=1), rcond=None)
    for k in range(4):
        P = np.array([s.T_N_Mt[:3, 3] for s in samples if s.sweep == f"sphere_{k}"])
        np.linalg.lstsq(np.column_stack([2 * P, np.ones(len(P))]), np.sum(P * P, axis=1), rcond=None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", help="also write the figures to this JSON file")
    ap.add_argument("--cpu", action="store_true", help="time by process CPU time instead of wall time")
    args = ap.parse_args()
    global CLOCK
    CLOCK = time.process_time if args.cpu else time.perf_counter
    rng = np.random.default_rng(0)
    board = board_samples(rng, pose([0.2, -0.1, 0.3], [0.0, 0.04, 0.25]), 500, outliers=5)
    nominal = psm_nominal_table()
    true = nominal.with_offsets(psm_true_offsets("paper", seed=3))
    T_N_P, T_tip_Mt, T_P_Mp = pose([0.4, -0.3, 2.0], [0.1, -0.2, 1.4]), pose([0.2, 0, 0.1], [0, 0.02, 0.03]), \
        pose([0.3, -0.2, 0.1], [0.08, 0.05, 0.12])
    sweeps = sweep_samples(rng, true, T_N_P, T_tip_Mt, T_P_Mp)
    readings = [(noisy(rng, pose([0.1, 2.5, 0.2], [0.2, 0.1, 1.3])), noisy(rng, T_N_P @ T_P_Mp)) for _ in range(100)]
    snap = s3.Snapshot(np.eye(4), np.eye(4), 100, 0, 0.0)

    def step3():
        snapshot = s3.Snapshot(s3.mean_pose(np.array([a for a, _ in readings])),
                               s3.mean_pose(np.array([b for _, b in readings])), 100, 0, 0.0)
        return s3.g_PC(invert(T_P_Mp), snapshot, np.eye(4))

    def fits():
        axes = s2.fitted_axes(sweeps)
        return s2.base_from_axes(axes, nominal)

    rows = {
        "step1_500_ms": (median_ms(lambda: s1.solve(board, PAPER_G_MDD), args.repeats),
                         median_ms(lambda: paper_step1(board, PAPER_G_MDD), max(1, args.repeats // 2)), 1000.0),
        "step2_fits_ms": (median_ms(fits, args.repeats), median_ms(lambda: kasa_only(sweeps), args.repeats), 50.0),
        "step2_identification_ms": (median_ms(lambda: s2.identify(sweeps, nominal, T_tip_Mt), max(1, args.repeats // 2)),
                                    None, None),
        "step3_update_ms": (median_ms(step3, args.repeats * 20),
                            median_ms(lambda: s3.g_PC(invert(T_P_Mp), snap, np.eye(4)), args.repeats * 20), 1.0),
    }
    load = os.getloadavg()
    print(f"bench/dvrk_calib.py  ({'CPU' if args.cpu else 'wall'} time; load average {load[0]:.2f} {load[1]:.2f} "
          f"{load[2]:.2f}, {os.cpu_count()} cores)")
    print(f"{'figure':28s} {'ours':>10s} {'anchor':>10s} {'target':>8s}")
    for k, (ours, anchor, target) in rows.items():
        a = f"{anchor:10.2f}" if anchor is not None else f"{'-':>10s}"
        t = f"{target:8.0f}" if target is not None else f"{'-':>8s}"
        print(f"{k:28s} {ours:10.2f} {a} {t}")
    if args.json:
        from surgapp.results.fileio import atomic_write_json
        atomic_write_json(args.json, {"load_average": list(load), "clock": "cpu" if args.cpu else "wall", "figures": {k: {"ours": o, "anchor": a, "target": t}
                                                                              for k, (o, a, t) in rows.items()}},
                          overwrite=True)  # the path was named on the command line; the old file is kept as .bak


if __name__ == "__main__":
    main()
