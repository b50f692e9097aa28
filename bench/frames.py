"""Benchmark the frame registry beside pytransform3d on the same chains, in the same run.

    python bench/frames.py [--repeats N]

Prints the median time per call of: (1) the latest lookup through a 5-edge chain, repeated; (2) the same
right after one edge of the chain was updated (the update itself is not timed); (3) a lookup at an
arbitrary stamp through 5 dynamic edges of 300 samples each (interpolation per edge).  Anchors:
pytransform3d's TransformManager (1, 2) and TemporalTransformManager (3), both with ``check=False``, their
fastest setting (with the default checks TransformManager is ~60x slower: it re-validates every product).  Targets (issue 2): (1) and (2)
no slower than the anchor, (3) at least 20x faster.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from pytransform3d.transform_manager import (NumpyTimeseriesTransform, TemporalTransformManager,
                                             TransformManager)
from pytransform3d.transformations import pq_from_transform
from scipy.spatial.transform import Rotation

from surgapp import geometry as g
from surgapp.frames import FrameRegistry

N_EDGES = 5
N_SAMPLES = 300
NAMES = [f"f{i}" for i in range(N_EDGES + 1)]


def median_us(fn, repeats: int, before=None) -> float:
    """Median wall time of ``fn()`` in microseconds; ``before()`` runs untimed ahead of each call."""
    clock = time.perf_counter_ns
    samples = []
    for _ in range(repeats):
        if before is not None:
            before()
        t0 = clock()
        fn()
        samples.append(clock() - t0)
    return statistics.median(samples) / 1e3


def random_poses(rng, n):
    return [g.make_T(Rotation.random(random_state=rng), rng.normal(size=3)) for _ in range(n)]


def bench_latest(repeats: int, rng) -> dict[str, tuple[float, float]]:
    Ts = random_poses(rng, N_EDGES)
    updates = random_poses(rng, 64)
    reg = FrameRegistry()
    tm = TransformManager(check=False)     # its fastest setting; we validate once, on set
    for (p, c), T in zip(zip(NAMES, NAMES[1:]), Ts):
        reg.set(p, c, T)
        tm.add_transform(c, p, T)          # pytransform3d: A2B maps frame A (child) into B (parent)
    ours = reg.lookup(NAMES[0], NAMES[-1])
    theirs = tm.get_transform(NAMES[-1], NAMES[0])
    assert np.allclose(ours, theirs, atol=1e-9), "the two libraries disagree on the chain"

    k_ours, k_theirs = iter(range(10 ** 9)), iter(range(10 ** 9))
    mid_p, mid_c = NAMES[2], NAMES[3]

    def update_ours():
        reg.set(mid_p, mid_c, updates[next(k_ours) % 64])

    def update_theirs():
        tm.add_transform(mid_c, mid_p, updates[next(k_theirs) % 64])

    out = {
        "latest lookup, 5-edge chain, repeated": (
            median_us(lambda: reg.lookup(NAMES[0], NAMES[-1]), repeats),
            median_us(lambda: tm.get_transform(NAMES[-1], NAMES[0]), repeats)),
        "latest lookup, 5-edge chain, after an update": (
            median_us(lambda: reg.lookup(NAMES[0], NAMES[-1]), repeats, update_ours),
            median_us(lambda: tm.get_transform(NAMES[-1], NAMES[0]), repeats, update_theirs)),
        "set one edge (ours validates it; no target)": (
            median_us(update_ours, repeats), median_us(update_theirs, repeats)),
    }
    reg.set(mid_p, mid_c, updates[5])
    tm.add_transform(mid_c, mid_p, updates[5])
    assert np.allclose(reg.lookup(NAMES[0], NAMES[-1]), tm.get_transform(NAMES[-1], NAMES[0]), atol=1e-9)
    return out


def bench_interpolated(repeats: int, rng) -> dict[str, tuple[float, float]]:
    reg = FrameRegistry(history=1e6)
    ttm = TemporalTransformManager(check=False)
    for p, c in zip(NAMES, NAMES[1:]):
        stamps = np.sort(rng.uniform(0.0, 10.0, N_SAMPLES))
        # smooth motion so both slerp (ours) and screw interpolation (theirs) give nearby answers
        rot = Rotation.from_rotvec(np.outer(stamps, rng.normal(size=3) * 0.2))
        trans = np.outer(stamps, rng.normal(size=3) * 0.05)
        Ts = [g.make_T(r, t) for r, t in zip(rot, trans)]
        for s, T in zip(stamps, Ts):
            reg.set(p, c, T, stamp=float(s))
        ttm.add_transform(c, p, NumpyTimeseriesTransform(stamps, np.array([pq_from_transform(T) for T in Ts])))
    lo = max(reg.history_of(p, c)[0][0] for p, c in zip(NAMES, NAMES[1:]))
    hi = min(reg.history_of(p, c)[0][-1] for p, c in zip(NAMES, NAMES[1:]))
    queries = rng.uniform(lo, hi, 4096)
    for s in queries[:20]:
        ours = reg.lookup(NAMES[0], NAMES[-1], stamp=float(s))
        theirs = ttm.get_transform_at_time(NAMES[-1], NAMES[0], float(s))
        assert g.translation_error(ours, theirs) < 1e-3 and g.rotation_error_deg(ours, theirs) < 0.1, \
            "the two libraries disagree on an interpolated chain"
    k = iter(range(10 ** 9))
    q = [float(s) for s in queries]

    def ours_at():
        reg.lookup(NAMES[0], NAMES[-1], stamp=q[next(k) % 4096])

    def theirs_at():
        ttm.get_transform_at_time(NAMES[-1], NAMES[0], q[next(k) % 4096])

    return {f"lookup at a stamp, {N_EDGES} dynamic edges x {N_SAMPLES} samples": (
        median_us(ours_at, repeats), median_us(theirs_at, max(200, repeats // 20)))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20000)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    rows = {**bench_latest(args.repeats, rng), **bench_interpolated(args.repeats, rng)}
    import pytransform3d
    print(f"frame registry benchmark (median per call, {args.repeats} repeats; "
          f"anchor: pytransform3d {pytransform3d.__version__} in the same run)")
    print(f"{'case':<52} {'surgapp':>12} {'pytransform3d':>14} {'speed-up':>9}")
    for name, (ours, theirs) in rows.items():
        print(f"{name:<52} {ours:>9.2f} us {theirs:>11.2f} us {theirs / ours:>8.1f}x")
    tm = TransformManager()
    for i, (p, c) in enumerate(zip(NAMES, NAMES[1:])):
        tm.add_transform(c, p, random_poses(rng, 1)[0])
    checked = median_us(lambda: tm.get_transform(NAMES[-1], NAMES[0]), max(200, args.repeats // 20))
    print(f"(pytransform3d TransformManager with its default checks: {checked:.1f} us per latest lookup)")
    print("targets: latest lookups no slower than pytransform3d (speed-up >= 1x); "
          "stamped lookup >= 20x")


if __name__ == "__main__":
    main()
