"""Benchmark the simulated devices: camera frames per second, tracker sample rate, Panda IK time.

    python bench/devices.py [--frames N]

Camera: a SimCamera (grab = render + noise + clock step) on a scene of a textured target, a floor and a
Panda, at 640x480 and 1280x720, on the EGL renderer and on TinyRenderer, each beside its anchor: the bare
``p.getCameraImage`` call of the same renderer, size and scene (no segmentation pass), timed interleaved
with ours in the same run.  With lens distortion the camera renders a larger image and remaps it: that row
shows the cost.  Tracker: SimTracker reads per wall-clock second (3 tools, ray-test occlusion, noise)
beside the simulated Polaris rate it serves (20 Hz).  IK: ``surgapp.sim.panda.ik_time`` when that module
exists, else n/a.  Targets (issue 3): the camera close to the bare render, the tracker far above 20 Hz.
"""

from __future__ import annotations

import argparse
import importlib
import statistics
import time

import numpy as np
import pybullet as p

from surgapp.session.clock import SimClock
from surgapp.devices.factory import DeviceEnv
from surgapp.errors import ConfigError
from surgapp.frames import FrameRegistry
from surgapp.sim import projection
from surgapp.sim.camera import open_sim_camera
from surgapp.sim.tracker import open_sim_tracker
from surgapp.sim.world import SimWorld, look_at

SCENE = {"bodies": [
    {"name": "floor", "kind": "primitive", "shape": "plane", "size": [2.0, 2.0], "xyz": [0, 0, -0.001],
     "colour": [0.45, 0.40, 0.38]},
    {"name": "target", "kind": "target", "image": "skimage:ihc", "size": 0.15, "xyz": [0, 0, 0.05],
     "rpy": [15, -10, 0]},
    {"name": "panda", "kind": "urdf", "path": "franka_panda/panda.urdf", "xyz": [0.35, 0.25, 0]},
    {"name": "m1", "kind": "primitive", "shape": "sphere", "size": 0.02, "xyz": [0.0, 0.1, 0.1]},
    {"name": "m2", "kind": "primitive", "shape": "sphere", "size": 0.02, "xyz": [0.1, 0.0, 0.1]},
    {"name": "m3", "kind": "primitive", "shape": "sphere", "size": 0.02, "xyz": [-0.1, 0.0, 0.1]},
]}
SIZES = [(640, 480), (1280, 720)]
EYE, AT = [0.1, -0.55, 0.45], [0.05, 0.05, 0.1]


def _session(renderer: str):
    clock = SimClock()
    frames = FrameRegistry(clock=clock)
    world = SimWorld.from_config({**SCENE, "renderer": renderer}, seed=0, frames=frames, clock=clock)
    return world, DeviceEnv(frames=frames, clock=clock, seed=0, world_factory=lambda: world)


def _paired_median_ms(fns, n: int) -> list[float]:
    """Median ms per call of each function, calls interleaved so machine load hits all alike."""
    for fn in fns:
        fn()  # warm-up (the first EGL frame allocates buffers)
    samples: list[list[float]] = [[] for _ in fns]
    for _ in range(n):
        for s, fn in zip(samples, fns):
            t0 = time.perf_counter()
            fn()
            s.append(time.perf_counter() - t0)
    return [1000 * statistics.median(s) for s in samples]


def bench_camera(renderer: str, n: int) -> list[tuple[str, float, float]]:
    """(label, ours ms, anchor ms) rows for one renderer."""
    try:
        world, env = _session(renderer)
    except ConfigError as e:
        print(f"  {renderer}: not available ({e})")
        return []
    rows = []
    with world:
        for w, h in SIZES:
            K = np.array([[0.9 * w, 0, w / 2 - 3.7], [0, 0.88 * w, h / 2 + 2.1], [0, 0, 1]])
            V = projection.to_gl(projection.view_matrix(look_at(EYE, AT)))
            P = projection.to_gl(projection.projection_matrix(K, w, h, 0.01, 10.0,
                                                              projection.RENDERER_OFFSETS[world.renderer]))
            flag = p.ER_BULLET_HARDWARE_OPENGL if world.renderer == "egl" else p.ER_TINY_RENDERER

            def bare(w=w, h=h, V=V, P=P, flag=flag):
                p.getCameraImage(w, h, V, P, renderer=flag, flags=p.ER_NO_SEGMENTATION_MASK,
                                 physicsClientId=world.client)

            cams = []
            for dist in (None, [-0.2, 0.05, 0.0, 0.0, 0.0]):
                params = {"width": w, "height": h, "K": K.tolist(), "xyz": EYE, "look_at": AT, "noise_sigma": 2.0}
                if dist:
                    params["dist"] = dist
                cams.append(open_sim_camera(f"cam{w}{'d' if dist else ''}", params, env).open())
            anchor, plain, distorted = _paired_median_ms([bare, cams[0].grab, cams[1].grab], n)
            rows.append((f"{world.renderer} {w}x{h}", plain, anchor))
            rows.append((f"{world.renderer} {w}x{h} +distortion", distorted, anchor))
    return rows


def bench_tracker(n: int) -> tuple[float, float]:
    world, env = _session("auto")
    with world:
        trk = open_sim_tracker("tracker", {"frame": "polaris", "xyz": [0.0, -1.5, 0.4], "look_at": [0, 0, 0.1],
                                           "tools": {"t1": "m1", "t2": "m2", "t3": "m3"}}, env).open()
        trk.read()
        t0 = time.perf_counter()
        for _ in range(n):
            trk.read()
        return n / (time.perf_counter() - t0), trk.rate


def bench_ik() -> str:
    try:
        panda = importlib.import_module("surgapp.sim.panda")
    except ImportError:
        return "n/a (surgapp.sim.panda not there yet)"
    if not hasattr(panda, "ik_time"):
        return "n/a (surgapp.sim.panda has no ik_time)"
    r = panda.ik_time(n=30)
    return (f"median {r['median_ms']:.1f} ms, mean {r['mean_ms']:.1f} ms per solve, success {r['success']:.0%}, "
            f"worst residual {r['worst_mm']:.3f} mm / {r['worst_deg']:.3f} deg over {r['n']} targets")


def main() -> None:
    ap = argparse.ArgumentParser(description="Benchmark the simulated camera, tracker and Panda IK.")
    ap.add_argument("--frames", type=int, default=10, help="timed frames per camera row")
    args = ap.parse_args()
    print("Simulated camera (median ms per frame)   ours: SimCamera.grab (render+noise)   anchor: bare getCameraImage")
    for renderer in ("egl", "tiny"):
        for label, ours, anchor in bench_camera(renderer, args.frames):
            print(f"  {label:<26} ours {ours:7.1f} ms ({1000 / ours:5.1f} fps)   anchor {anchor:7.1f} ms "
                  f"({1000 / anchor:5.1f} fps)   overhead {ours - anchor:+6.1f} ms")
    rate, sim_rate = bench_tracker(400)
    print(f"Simulated tracker: {rate:,.0f} samples/s wall clock (3 tools, occlusion, noise)   "
          f"anchor: the simulated Polaris rate {sim_rate:.0f} Hz")
    print(f"Panda IK: {bench_ik()}")


if __name__ == "__main__":
    main()
