"""Forms made cheaper for the bench's per-frame cost against the forms they replace (written out here as oracles):
the same values to the bit, on seeded cases built like the tracker's (the edge fit's finite-difference batches, the
centre line's back-projections, a pose filter whose noise a caller changes)."""

from __future__ import annotations

import math

import numpy as np

from surgapp.vision.circle_pose import CirclePose
from surgapp.vision.filters import PoseKalmanFilter
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar.edges import _FD_STEP_WIDTH, _CircleFrame, _filled, derivative_peaks

K = np.array([[477.0, 0, 399.5], [0, 477.0, 299.5], [0, 0, 1]])


def _turn_plain(X: np.ndarray) -> np.ndarray:
    """``_CircleFrame.turn`` as it was: every row's rotation computed."""
    rows = []
    for a, b in X[:, 3:5].tolist():
        t2 = a * a + b * b
        t = math.sqrt(t2)
        cs = math.cos(t)
        sc = math.sin(t) / max(t, 1e-12) if t > 1e-12 else 1.0
        q = (1.0 - cs) / max(t2, 1e-30) if t > 1e-4 else 0.5 - t2 / 24.0
        qab = q * a * b
        rows += (cs + q * a * a, qab, sc * b, qab, cs + q * b * b, -sc * a, -sc * b, sc * a, cs)
    return np.array(rows).reshape(-1, 3, 3)


def test_the_turned_frames_of_a_batch_are_each_rows_own():
    rng = np.random.default_rng(16)
    pose = CirclePose(np.array([0.004, -0.002, 0.05]), np.array([0.1, 0.2, -0.97]), 0.0085)
    frame = _CircleFrame(pose, np.array([1.0, 0.0, 0.0]), K)
    D = np.zeros((7, 6))
    D.flat[6::7] = _FD_STEP_WIDTH  # a point and its forward-difference neighbours, as the fit batches them
    for k in range(3000):
        x = np.concatenate([pose.center, [0.0, 0.0, 0.0]])
        if k:  # after steps of every size, down to ones that leave the rotation at its small-angle branch
            x = x + rng.normal(size=6) * 10.0 ** rng.uniform(-9, -1)
        X = x + D if k % 3 else np.vstack([x + D, rng.normal(size=(2, 6)) * 0.1])  # (and rows shared by none)
        got = frame.turn(X)
        assert got.tobytes() == _turn_plain(X).tobytes()
        # and against an independent form: Rodrigues' rotation about (a, b, 0) / |(a, b)| by |(a, b)|
        ab = X[:, 3:5]
        t = np.hypot(ab[:, 0], ab[:, 1])[:, None, None]
        k_ = np.zeros((len(X), 3, 3))  # [axis]x times the angle
        k_[:, 0, 2], k_[:, 1, 2], k_[:, 2, 0], k_[:, 2, 1] = ab[:, 1], -ab[:, 0], -ab[:, 1], ab[:, 0]
        tt = np.where(t > 0, t, 1.0)
        R = np.eye(3) + np.sin(t) / tt * k_ + (1 - np.cos(t)) / tt ** 2 * (k_ @ k_)
        np.testing.assert_allclose(got, R, atol=1e-12)


def test_a_filled_batch_is_the_broadcast_row():
    rng = np.random.default_rng(17)
    for m in (1, 5, 80, 163):
        row = rng.normal(size=(1, m))
        got = _filled((7, m), row)
        assert got.flags.c_contiguous and got.tobytes() == np.ascontiguousarray(np.broadcast_to(row, (7, m))).tobytes()


def _peaks_plain(d: np.ndarray, min_step: float):
    """``derivative_peaks`` as it was (the division guarded where the denominator is zero)."""
    j = d.argmax(axis=1)
    last = d.shape[1] - 1
    ok = (j > 0) & (j < last)
    jj = np.minimum(np.maximum(j, 1), last - 1)
    rows = np.arange(len(d))
    y0, y1, y2 = d[rows, jj - 1], d[rows, jj], d[rows, jj + 1]
    ok &= (y0 > -np.inf) & (y2 > -np.inf) & (y1 >= min_step)
    with np.errstate(invalid="ignore", divide="ignore"):
        den = y0 - 2 * y1 + y2
        off = np.where(np.abs(den) > 1e-12, 0.5 * (y0 - y2) / np.where(den == 0, 1, den), 0.0)
    return jj, off, ok


def test_the_derivative_peaks_are_the_guarded_forms():
    rng = np.random.default_rng(18)
    for k in range(500):
        d = rng.normal(size=(80, 9)) * 20.0
        if k % 4 == 0:  # flat tops (a zero denominator), missing samples, rows without any
            d[: 10, 3:6] = 12.5
            d[10:20, rng.integers(0, 9)] = -np.inf
            d[20:25] = -np.inf
        for got, want in zip(derivative_peaks(d, 6.0), _peaks_plain(d, 6.0)):
            assert got.tobytes() == want.tobytes()


def test_the_remembered_rays_back_project_as_the_plain_form():
    rng = np.random.default_rng(19)
    Kinv = np.linalg.inv(K)
    for k in range(300):
        pts = rng.uniform(0, 800, size=(rng.integers(3, 90), 2))
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        pose = CirclePose(rng.normal(size=3) * 0.01 + [0, 0, 0.05], n, 0.0085)
        h = np.column_stack([pts, np.ones(len(pts))])
        rays = h @ dis.k_inverse(K).T
        want = rays * ((pose.normal @ pose.center) / (rays @ pose.normal))[:, None]
        assert dis.backproject(pts, pose, K).tobytes() == want.tobytes()
        assert dis.backproject(pts, pose, K).tobytes() == want.tobytes()  # (remembered)
        np.testing.assert_allclose(dis._rays(pts, K), h @ Kinv.T, rtol=1e-12, atol=1e-15)
        moved = pts.copy()
        moved[0, 0] += 1.0  # the same array shape, another value: another entry, never the stale one
        rays2 = np.column_stack([moved, np.ones(len(pts))]) @ dis.k_inverse(K).T
        assert dis._rays(moved, K).tobytes() == rays2.tobytes()
    assert not dis._rays(pts, K).flags.writeable


def test_a_filters_changed_noise_takes_effect_at_the_next_step():
    """The transition / process noise and the measurement noise are rebuilt when q or r change, assigned anew or
    written in place: the matrices the filter steps with are the ones built for the new values."""
    f = PoseKalmanFilter()
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 0.05]
    for k in range(3):
        f.step(T, k / 30)
    for change in ("assign", "in place"):
        if change == "assign":
            f.q, f.r = f.q * 3.0, f.r * 2.0
        else:
            f.q[:] *= 0.5
            f.r[3:] *= 4.0
        f.step(T, (f.stamp * 30 + 1) / 30)
        dt = 1 / 30
        q2 = f.q ** 2
        want_q = np.diag(np.concatenate([q2 * dt ** 4 / 4, q2 * dt ** 2]) + 1e-15)
        want_q[np.arange(6), np.arange(6, 12)] = want_q[np.arange(6, 12), np.arange(6)] = q2 * dt ** 3 / 2
        np.testing.assert_allclose(f.kf.processNoiseCov, want_q, rtol=1e-12, atol=0)
        np.testing.assert_array_equal(f.kf.measurementNoiseCov, np.diag(f.r ** 2) + 1e-15 * np.eye(6))
