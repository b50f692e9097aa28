"""Concurrent writers and readers: no exceptions, every result one a writer really stored, atomic batches."""

from __future__ import annotations

import threading

import numpy as np
from scipy.spatial.transform import Rotation

from surgapp import geometry as g
from surgapp.frames import FrameRegistry


def pose(k: int) -> np.ndarray:
    """A distinct, exactly reproducible pose per integer k (k is readable back from the translation)."""
    return g.make_T(Rotation.from_rotvec([0, 0, 0.001 * (k % 5000)]), [float(k), 0.0, 0.0])


def test_concurrent_writers_and_readers():
    reg = FrameRegistry(history=1e9)
    reg.set("world", "base", pose(0), static=True)
    reg.set_many([("base", "a", pose(0)), ("a", "b", g.invert(pose(0)))], stamp=0.0)
    reg.set("base", "tool", pose(0), stamp=0.0)
    n, errors, stop = 1500, [], threading.Event()

    def writer_pair():       # a and b always cancel: lookup(base, b) must be identity at any moment
        for k in range(1, n):
            reg.set_many([("base", "a", pose(k)), ("a", "b", g.invert(pose(k)))], stamp=float(k))

    def writer_tool():
        for k in range(1, n):
            reg.set("base", "tool", pose(k), stamp=float(k))

    def reader():
        try:
            while not stop.is_set():
                np.testing.assert_allclose(reg.lookup("base", "b"), np.eye(4), atol=1e-9)
                T = reg.lookup("world", "tool")
                k = int(round(T[0, 3]))
                np.testing.assert_allclose(T, pose(0) @ pose(k), atol=1e-9)
                latest = reg.edges()[-1].stamp
                if latest >= 2:
                    s = latest / 2 + 0.5
                    Ti = reg.lookup("base", "tool", stamp=s)
                    np.testing.assert_allclose(Ti[0, 3], s, atol=1e-9)
        except Exception as exc:          # pragma: no cover - reported below
            errors.append(exc)
            stop.set()

    readers = [threading.Thread(target=reader) for _ in range(3)]
    writers = [threading.Thread(target=writer_pair), threading.Thread(target=writer_tool)]
    for t in readers + writers:
        t.start()
    for t in writers:
        t.join(timeout=60)
    stop.set()
    for t in readers:
        t.join(timeout=60)
    assert not errors, errors[0]
    np.testing.assert_allclose(reg.lookup("world", "tool"), pose(0) @ pose(n - 1), atol=1e-9)
    stamps, _ = reg.history_of("base", "tool")
    assert len(stamps) == n and np.all(np.diff(stamps) > 0)


def test_subscribers_see_every_update_from_many_threads():
    reg = FrameRegistry()
    seen = []
    lock = threading.Lock()

    def on_set(info, T):
        with lock:
            seen.append((info.child, int(round(T[0, 3]))))

    reg.subscribe(on_set)

    def writer(name):
        for k in range(500):
            reg.set("world", name, pose(k), stamp=float(k))

    ts = [threading.Thread(target=writer, args=(f"dev{i}",)) for i in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert sorted(seen) == sorted((f"dev{i}", k) for i in range(4) for k in range(500))


def test_stamped_reads_while_history_is_pruned():
    """A short history forces pruning and compaction while readers interpolate: every answer is exact or
    a clean ExtrapolationError, never a wrong pose or another exception."""
    from surgapp.frames import ExtrapolationError
    reg = FrameRegistry(history=0.05)
    dt, n = 0.001, 2000

    def f(t):   # translation = stamp, rotation proportional to stamp: interpolation is exact
        return g.make_T(Rotation.from_rotvec([0, 0, 0.1 * t]), [t, 0, 0])

    reg.set("w", "tool", f(0.0), stamp=0.0)
    errors, counts, stop = [], {"ok": 0, "extrap": 0}, threading.Event()

    def writer():
        for k in range(1, n):
            reg.set("w", "tool", f(k * dt), stamp=k * dt)

    def reader():
        try:
            while not stop.is_set():
                newest = reg.edges()[0].stamp
                s = newest - 0.03
                if s < 0:
                    continue
                try:
                    T = reg.lookup("tool", "w", stamp=s)
                except ExtrapolationError:
                    counts["extrap"] += 1
                    continue
                np.testing.assert_allclose(T, g.invert(f(s)), atol=1e-9)
                counts["ok"] += 1
        except Exception as exc:          # pragma: no cover - reported below
            errors.append(exc)
            stop.set()

    readers = [threading.Thread(target=reader) for _ in range(2)]
    w = threading.Thread(target=writer)
    for t in readers + [w]:
        t.start()
    w.join(timeout=60)
    stop.set()
    for t in readers:
        t.join(timeout=60)
    assert not errors, errors[0]
    assert counts["ok"] > 0
    stamps, _ = reg.history_of("w", "tool")
    assert stamps[-1] - stamps[0] <= 0.05 + 1e-9 and len(stamps) <= 52
