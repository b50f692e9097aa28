"""Forms made cheaper for the bench's per-frame cost against the forms they replace (written out here as oracles):
the same values (to the bit on the project's build; within the last bits' rounding on another CPU's kernels:
``tests/rounding.py``), on seeded cases built like the tracker's (the edge fit's finite-difference batches, the
centre line's back-projections, a pose filter whose noise a caller changes, a track's predictions asked again at one
stamp, an arc's extent, the search window's rounding, an arc's sorted anomalies and seen angles, K's inverse, an
ellipse's conic)."""

from __future__ import annotations

import math

import cv2
import numpy as np

from surgapp.vision.circle_pose import CirclePose, Ellipse, normal_angle, plane_basis
from surgapp.vision.filters import PoseKalmanFilter
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar.continuity import CAP_M, CAP_RAD, PoseTrack, Prediction, _Motion
from surgapp_needle_ar.arc_angles import (eccentric_anomalies, largest_gap, sorted_anomalies, unwrapped_from,
                                          unwrapped_span)
from surgapp_needle_ar.edges import _FD_STEP_WIDTH, _CircleFrame, _filled, _where_seen, derivative_peaks
from surgapp_needle_ar.ellipse import ArcFit
from surgapp_needle_ar.segmentation import clip_window
from tests.rounding import assert_rounding_equal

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
        assert_rounding_equal(got, _turn_plain(X))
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
            assert_rounding_equal(got, want)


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
        assert_rounding_equal(dis.backproject(pts, pose, K), want)
        assert_rounding_equal(dis.backproject(pts, pose, K), want)  # (remembered)
        np.testing.assert_allclose(dis._rays(pts, K), h @ Kinv.T, rtol=1e-12, atol=1e-15)
        moved = pts.copy()
        moved[0, 0] += 1.0  # the same array shape, another value: another entry, never the stale one
        rays2 = np.column_stack([moved, np.ones(len(pts))]) @ dis.k_inverse(K).T
        assert_rounding_equal(dis._rays(moved, K), rays2)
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


def _cost_plain(pred, pose: CirclePose, lateral: float = 1.0) -> float:
    """``Prediction.cost`` as it was (numpy on the 3-vectors)."""
    d = pose.center - pred.pose.center
    ray = pred.pose.center / np.linalg.norm(pred.pose.center)
    along = float(d @ ray)
    across = float(np.linalg.norm(d - along * ray)) / lateral
    dn = normal_angle(pose.normal, pred.pose.normal) / pred.sigma_rad
    return (along * along + across * across) / pred.sigma_m ** 2 + dn * dn


def test_a_predictions_cost_is_the_numpy_forms():
    rng = np.random.default_rng(20)
    for k in range(3000):
        c = rng.normal(size=3) * 10.0 ** rng.uniform(-4, -1) + [0, 0, 0.05]
        pred = Prediction(CirclePose(c, _unit(rng), 0.0), 10.0 ** rng.uniform(-4, -2), 10.0 ** rng.uniform(-2, 0), 0.1)
        pose = CirclePose(c + rng.normal(size=3) * 10.0 ** rng.uniform(-6, -1), _unit(rng), 0.0085)
        lateral = 1.0 if k % 2 else float(rng.uniform(0.2, 5.0))
        assert pred.cost(pose, lateral) == _cost_plain(pred, pose, lateral)
    zero = Prediction(CirclePose(np.zeros(3), _unit(rng), 0.0), 1e-3, 0.1, 0.1)  # no line of sight: nan, as numpy's
    with np.errstate(invalid="ignore"):
        assert math.isnan(zero.cost(pose)) and math.isnan(_cost_plain(zero, pose))


def _unit(rng) -> np.ndarray:
    n = rng.normal(size=3)
    return n / np.linalg.norm(n)


def _predict_plain(track: PoseTrack, stamp: float, moving: bool = True):
    """``PoseTrack.predict`` as it was (computed on every call): (centre, normal, sigma_m, sigma_rad) or None."""
    if track._out is None or track._stamp is None:
        return None
    dt = float(stamp) - track._stamp
    if dt > track.max_age_s or dt < 0 or float(stamp) - track._strong > track.coast_s:
        return None
    v = track._out.velocity if moving else np.zeros(6)
    T = track._out.T
    c = T[:3, 3] + v[:3] * dt
    n = T[:3, :3] @ cv2.Rodrigues(v[3:] * dt)[0][:, 2]
    if n @ c > 0:
        n = -n
    young = 1.0 if track.accepted >= 3 else 2.0
    m_m, m_r = track._sigmas
    g_m, g_r = 0.5 * track.accel_m * dt * dt + 0.02 * dt, 0.5 * track.accel_rad * dt * dt + 0.5 * dt
    return c, n, young * math.hypot(m_m, min(g_m, CAP_M)), young * math.hypot(m_r, min(g_r, CAP_RAD))


def _same_as_plain(track: PoseTrack, stamp: float, moving: bool = True) -> None:
    """The track's prediction at ``stamp`` equals the plain form's to the bit, its arrays read-only, and its covariance
    is the one computed from the filter's covariance as it is now."""
    got, want = track.predict(stamp, moving=moving), _predict_plain(track, stamp, moving)
    assert (got is None) == (want is None)
    if got is None:
        return
    assert_rounding_equal(got.pose.center, want[0])
    assert_rounding_equal(got.pose.normal, want[1])
    assert (got.sigma_m, got.sigma_rad) == want[2:]
    assert not got.pose.center.flags.writeable and not got.pose.normal.flags.writeable
    motion = _Motion(track.kf.kf.errorCovPost.copy(), track._out.T[:3, :3], track._out.velocity, moving,
                     track.accepted < 3)
    assert_rounding_equal(got.covariance, motion.of(got.pose.normal, got.age_s))


def test_a_remembered_prediction_is_never_stale():
    """A prediction asked again at one stamp (remembered) equals the plain form's after every change of the track in
    between: a pose accepted (whole, weak, with a covariance: another sigma), a partial measurement, the noise
    changed, a track restarted from another pose at its last stamp; either motion model."""
    rng = np.random.default_rng(21)
    track = PoseTrack()
    c, n = np.array([0.003, -0.002, 0.05]), _unit(rng)
    cov = np.diag([1e-6, 2e-6, 4e-6, 1e-3, 2e-3])
    for k in range(400):
        stamp, ahead = k / 30.0, (k + 1) / 30.0
        pose = CirclePose(c + rng.normal(size=3) * 1e-3, -np.sign(n[2]) * (n + rng.normal(size=3) * 0.05), 0.0085)
        moving = k % 4 != 1
        for _ in range(2):  # asked twice before the change
            _same_as_plain(track, ahead, moving)
        step = k % 7
        if step == 6:  # a whole pose, asked about, then the track restarted from another pose at that stamp (the
            track.accept(pose, stamp)  # same count of poses, stamps and sigmas: only the filtered pose differs)
            _same_as_plain(track, ahead, moving)
            count = track.accepted
            track.reset()
            other = CirclePose(pose.center + 1e-3, pose.normal, pose.radius)
            for _ in range(count):
                track.accept(other, stamp)
        elif step == 5:
            track.accel_m *= 1.5
            track.accel_rad *= 0.8
        elif step == 4:
            track.accept(pose, stamp, covariance=cov * (1 + k % 3), posterior=cov * 2)  # another sigma
        elif step == 3:
            track.accept(pose, stamp, weak=True)
        elif step == 2 and track.active:
            track.partial([("centre", np.array([0.0, 0.0, 1.0]), 0.04, 0.06)], stamp)
        else:
            track.accept(pose, stamp)
        _same_as_plain(track, ahead, moving)  # the same stamp asked again after the change
        _same_as_plain(track, ahead, not moving)


def test_an_arcs_extent_is_the_unwrapped_arrays():
    """``unwrapped_span`` from the runs' ends equals max - min of ``unwrapped_from``'s array: arcs across the -pi / pi
    wrap or not, short and long, with repeated angles, a single angle, a nan."""
    rng = np.random.default_rng(22)
    for k in range(5000):
        n = int(rng.integers(1, 120))
        start, extent = rng.uniform(-math.pi, math.pi), rng.uniform(0.0, 2 * math.pi) * (0.1 if k % 5 == 0 else 1.0)
        a = np.mod(start + rng.uniform(0.0, extent, n) + math.pi, 2 * math.pi) - math.pi
        if k % 7 == 0:
            a[: n // 2] = a[-1]  # repeated angles
        if k % 50 == 0:
            a[0] = math.nan
        a.sort()
        g = largest_gap(a)
        out = unwrapped_from(a, g)
        want = float(out.max() - out.min())
        got = unwrapped_span(a, g)
        assert got == want or (math.isnan(got) and math.isnan(want))


def test_a_clipped_window_is_numpys_rounding():
    rng = np.random.default_rng(23)
    for k in range(3000):
        win = tuple(rng.uniform(-100, 900, 4)) if k % 3 else tuple(int(v) for v in rng.integers(-100, 900, 4))
        x0, y0, x1, y1 = win
        want = (max(0, int(np.floor(x0))), max(0, int(np.floor(y0))), min(800, int(np.ceil(x1))),
                min(600, int(np.ceil(y1))))
        want = (*want[:2], max(want[0], want[2]), max(want[1], want[3]))
        assert clip_window(win, (800, 600)) == want


def _rotation_plain(track: PoseTrack, normal: np.ndarray) -> np.ndarray:
    """``PoseTrack._rotation`` as it was (numpy's norms, the dot product taken again after the sign flip)."""
    n = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
    R0 = track._out.T[:3, :3]
    z0 = R0[:, 2]
    if z0 @ n < 0:
        n = -n
    axis = np.cross(z0, n)
    s = np.linalg.norm(axis)
    if s < 1e-12:
        return R0.copy()
    return cv2.Rodrigues(axis / s * math.atan2(s, float(z0 @ n)))[0] @ R0


def test_a_tracks_rotation_is_the_plain_forms():
    """The rotation continuing the filtered in-plane angle, for normals on either side of the filter's (the flipped
    branch), nearly the same (the small-angle test) and far off."""
    rng = np.random.default_rng(24)
    track = PoseTrack()
    track.accept(CirclePose(np.array([0.0, 0.0, 0.05]), _unit(rng), 0.0085), 0.0)
    for k in range(3000):
        z0 = track._out.T[:3, 2]
        n = (z0 + rng.normal(size=3) * 10.0 ** rng.uniform(-14, 0)) * (1.0 if k % 2 else -1.0) * rng.uniform(0.5, 2)
        assert_rounding_equal(track._rotation(n), _rotation_plain(track, n))
        if k % 100 == 0:
            track.accept(CirclePose(np.array([0.0, 0.0, 0.05]), _unit(rng), 0.0085), k / 30.0)


def test_the_remembered_sorted_anomalies_and_k_inverse_are_never_stale():
    """``sorted_anomalies`` and ``k_inverse`` remember their last answer by value: another ellipse (one float, or only
    the sign of a zero angle), other points (another value, dtype or shape with the same bytes) or another K is
    another answer, equal to the plain form's; the answers are read-only."""
    rng = np.random.default_rng(25)
    pts = rng.uniform(0, 800, size=(60, 2))
    e = Ellipse(400.0, 300.0, 120.0, 80.0, 0.0)
    cases = [(e, pts), (Ellipse(400.0, 300.0, 120.0, 80.0, -0.0), pts), (Ellipse(400.0, 300.0, 120.0, 80.5, 0.0), pts),
             (e, pts + [1.0, 0.0]), (e, pts.astype(np.float32)), (e, pts.reshape(30, 4)[:, :2].copy()), (e, pts)]
    for ell, p in cases * 2:
        got = sorted_anomalies(ell, p)
        assert_rounding_equal(got, np.sort(eccentric_anomalies(ell, p)))
        assert not got.flags.writeable
        assert got.dtype == eccentric_anomalies(ell, p).dtype
    for Km in (K, K * [[1.01], [1.0], [1.0]], K, np.array([[477.0, 0, 399.5], [0, 477.0, 299.5], [0, 1e-3, 1]])):
        Kinv = dis.k_inverse(Km)
        np.testing.assert_allclose(Kinv @ Km, np.eye(3), atol=1e-12)
        assert not Kinv.flags.writeable


def test_an_ellipses_conic_is_the_matmul_forms():
    rng = np.random.default_rng(26)
    for _ in range(2000):
        e = Ellipse(*rng.uniform(0, 800, 2), a := float(rng.uniform(5, 400)), a * float(rng.uniform(0.05, 1)),
                    float(rng.uniform(0, 180)))
        t = math.radians(e.theta_deg)
        c, s = math.cos(t), math.sin(t)
        A = np.array([[c, s, -(c * e.cx + s * e.cy)], [-s, c, -(-s * e.cx + c * e.cy)], [0.0, 0.0, 1.0]])
        assert_rounding_equal(e.conic(), (A.T @ np.diag([1.0 / e.a ** 2, 1.0 / e.b ** 2, -1.0]) @ A))


def test_the_remembered_seen_angles_are_the_plain_forms():
    """The seen centre line's sorted angles on a candidate (remembered with its points) equal the plain form's, for
    either candidate asked in any order and after another arc; so do the arc's extent and the edge fit's angles."""
    rng = np.random.default_rng(27)
    for k in range(300):
        n = _unit(rng) * -1.0 if k % 2 else _unit(rng)
        poses = [CirclePose(rng.normal(size=3) * 0.01 + [0, 0, 0.05], -np.sign(m[2]) * m, 0.0085)
                 for m in (n, _unit(rng))]
        pts = rng.uniform(100, 700, size=(int(rng.integers(8, 90)), 2))
        fit = ArcFit(Ellipse(400.0, 300.0, 100.0, 60.0, 10.0), pts, np.zeros(0), pts[:2], 3.0)
        for pose in (poses if k % 3 else poses[::-1]) * 2:
            X = dis.backproject(pts, pose, K)
            u, v = plane_basis(pose.normal)
            d = X - pose.center
            want = np.sort(np.arctan2(d @ v, d @ u))
            got = dis.seen_angles(fit, pose, K)
            assert_rounding_equal(got, want)
            assert not got.flags.writeable
            out = unwrapped_from(want, largest_gap(want))
            assert dis.seen_arc(fit, pose, K) == float(out.max() - out.min())
            lens = type("L", (), {"K": K})()
            seen = _where_seen(fit, pose, lens, 2)
            if len(want) - 4 >= 5:
                assert_rounding_equal(seen, out[2:len(want) - 2])


def _random_circle(rng: np.random.Generator, lateral: float, depth: tuple[float, float]) -> CirclePose:
    """A needle-sized circle facing the camera, its centre within ``lateral`` (m) of the axis at ``depth`` (m)."""
    n = rng.normal(size=3)
    n = -n / np.linalg.norm(n) if n[2] > 0 else n / np.linalg.norm(n)
    return CirclePose(np.array([rng.uniform(-lateral, lateral), rng.uniform(-lateral, lateral), rng.uniform(*depth)]),
                      n, 0.0085)


def _widths_plain(X: np.ndarray, pose: CirclePose, wire: float, project) -> np.ndarray:
    """``disambiguation.predicted_widths`` as it was: one pose, both ends' projections in one call."""
    from surgapp.vision.circle_pose import cross3
    across = cross3(cross3(pose.normal, X - pose.center), X)
    across /= np.sqrt(np.add.reduce(across * across, axis=1, keepdims=True))
    half = 0.5 * wire * across
    if project is None:
        p = np.concatenate([X + half, X - half]) @ K.T
        p = p[:, :2] / p[:, 2:]
    else:
        p = project(np.concatenate([X + half, X - half]))
    g = p[:len(X)] - p[len(X):]
    return np.sqrt(np.add.reduce(g * g, axis=1))


def _extra_plain(fit: ArcFit, pose: CirclePose, arc: float, px: np.ndarray, fraction: float) -> float:
    """``disambiguation.extra_point_cost`` as it was (its points back-projected on the one pose)."""
    X = dis.backproject(np.vstack([fit.ends, px[None]]), pose, K)
    u, v = plane_basis(pose.normal)
    a0, a1, a2 = np.arctan2((X - pose.center) @ v, (X - pose.center) @ u).tolist()
    t0, t1 = (abs((a - a2 + math.pi) % (2 * math.pi) - math.pi) for a in (a0, a1))
    w0, w1 = fraction * arc, (1.0 - fraction) * arc
    return float(min((t0 - w0) * (t0 - w0) + (t1 - w1) * (t1 - w1), (t0 - w1) * (t0 - w1) + (t1 - w0) * (t1 - w0)) /
                 math.radians(8.0) ** 2)


def test_the_candidates_image_costs_in_one_batch_are_each_ones_alone():
    """``disambiguation.image_costs`` (both candidates' predicted widths in one lens projection, the extra points'
    rays once) against each candidate's cost from the forms it replaced, to the bit, through the sim's lens and the
    pinhole; and the widths it remembers are the ones ``width_scale`` then reads."""
    from surgapp.vision.calibration import CameraCalibration
    from surgapp_needle_ar.ellipse import Lens
    from tests.needle_ar.synthetic import DIST
    lens = Lens(CameraCalibration(K=K, dist=DIST, size=(800, 600)))
    needle = dis.NeedleGeometry(0.0085, 0.001, math.pi, grasp=1 / 3)
    rng = np.random.default_rng(29)
    for k in range(60):
        poses = [_random_circle(rng, 0.01, (0.03, 0.1)) for _ in range(2)]
        X = poses[0].points(rng.uniform(-math.pi, math.pi) + np.sort(rng.uniform(0, 3.0, int(rng.integers(8, 90)))))
        px = X @ K.T
        px = px[:, :2] / px[:, 2:]
        fit = ArcFit(Ellipse(400, 300, 80, 60, 0), px, rng.uniform(4, 9, len(px)), px[[0, -1]], 3.0)
        extra = ((px[len(px) // 3] + rng.normal(size=2), 1 / 3),) * (k % 3) if k % 3 else ()
        project = lens.project if k % 2 else None
        dis._SEEN.memo = {}
        got = dis.image_costs(fit, tuple(poses), K, needle, project, extra=extra)
        for i, pose in enumerate(poses):
            X = dis.backproject(px, pose, K)
            widths = _widths_plain(X, pose, needle.wire, project)
            want = dis._span_cost(X, pose, needle, True, dis.seen_angles(fit, pose, K)) + \
                dis.WIDTH_WEIGHT * dis._width_cost(fit.widths, widths)
            want += sum(_extra_plain(fit, pose, needle.arc, p, f) for p, f in extra)
            assert got[i] == want
            assert dis.image_cost(fit, pose, K, needle, project, extra=extra) == want
            assert dis.width_scale(fit, pose, K, needle, project) == float(np.median(fit.widths) / np.median(widths))


def test_the_lens_projection_in_numpy_is_opencvs():
    """``ellipse._project_radial`` (``Lens.project`` from ``PROJECT_NUMPY_FROM`` points on) against
    ``cv2.projectPoints``, to the bit: the sim's lens, a tangential one, the 8-coefficient form with its rational
    terms zero; a lens with them nonzero, or a point at Z = 0, stays with OpenCV."""
    from surgapp.vision.calibration import CameraCalibration
    from surgapp_needle_ar.ellipse import PROJECT_NUMPY_FROM, Lens, _project_radial
    rng = np.random.default_rng(31)
    for dist in ([-0.28, 0.08, 0.0, 0.0, 0.0], [-0.2795, 0.0788, -6.4e-5, -3.3e-5, 7.0e-4],
                 [0.1, -0.3, 1e-3, -2e-3, 0.05, 0.0, 0.0, 0.0], [-0.28, 0.08, 1e-4, 2e-4]):
        lens = Lens(CameraCalibration(K=K, dist=np.array(dist), size=(800, 600)))
        assert lens._radial is not None
        for n in (1, 7, PROJECT_NUMPY_FROM, 500):
            P = np.column_stack([rng.uniform(-0.06, 0.06, n), rng.uniform(-0.05, 0.05, n), rng.uniform(-0.05, 0.2, n)])
            want = cv2.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, np.array(dist))[0].reshape(-1, 2)
            assert_rounding_equal(_project_radial(P, lens._radial), want)
            assert_rounding_equal(lens.project(P), want)
        P[0, 2] = 0.0
        assert _project_radial(P, lens._radial) is None
        assert np.array_equal(lens.project(P), lens.calibration.project(P), equal_nan=True)
    rational = Lens(CameraCalibration(K=K, dist=np.array([-0.28, 0.08, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0]),
                                      size=(800, 600)))
    assert rational._radial is None


def test_the_centre_line_rms_by_scaled_conics_is_fit_rms():
    """``edges._centre_line_rms`` (each pose's conic from its homography's adjugate, a positive multiple of
    ``circle_conic``) against ``refine.fit_rms`` of each pose, random circles and points."""
    from surgapp_needle_ar.edges import _centre_line_rms
    from surgapp_needle_ar.refine import fit_rms
    rng = np.random.default_rng(37)
    for _ in range(300):
        poses = []
        for _ in range(2):
            p = _random_circle(rng, 0.02, (0.02, 0.15))
            if rng.uniform() < 0.2:  # a normal nearly along x: ``circle_conic``'s other in-plane reference
                p = CirclePose(p.center, np.array([rng.choice([-1.0, 1.0]) * 0.95, 0.0, -math.sqrt(1 - 0.95 ** 2)]),
                               p.radius)
            poses.append(CirclePose(p.center, p.normal * rng.uniform(0.5, 2.0), p.radius))  # (not unit: normalised)
        pts = rng.uniform(50, 750, (int(rng.integers(5, 90)), 2))
        want = np.array([fit_rms(p, pts, K) for p in poses])
        np.testing.assert_allclose(_centre_line_rms(tuple(poses), pts, K), want, rtol=1e-12, atol=0)


def test_a_circles_frame_on_scalars_is_the_numpy_forms():
    """``edges._CircleFrame``'s basis W (u along ``ref`` in the circle's plane, v = n x u, n) on Python scalars
    against the numpy form it replaced, to the bit: random normals of any length, references in the plane or not."""
    from surgapp.vision.circle_pose import cross3
    rng = np.random.default_rng(41)
    for _ in range(2000):
        n = rng.normal(size=3) * 10.0 ** rng.uniform(-1, 1)
        ref = plane_basis(n)[0] if rng.uniform() < 0.5 else rng.normal(size=3)
        n0 = n / math.sqrt(np.dot(n, n))
        u0 = ref - np.dot(ref, n0) * n0
        u0 /= math.sqrt(np.dot(u0, u0))
        want = np.empty((3, 3))
        want[:, 0], want[:, 1], want[:, 2] = u0, cross3(n0, u0), n0
        frame = _CircleFrame(CirclePose(rng.normal(size=3), n, 0.0085), ref, K)
        assert_rounding_equal(frame.W, want)
        assert_rounding_equal(frame.KW, np.dot(K, want))
