"""A track's prediction states its uncertainty honestly: its truth lies within the stated covariance's 3 sigma in ~99 %
of predictions at every age, moving and held, while the capped sigmas (the gate's scale) do not.  Truth: the
simulator's free-hand script (``surgapp.sim.needle._free``, random phases), independent of the tracker; the track is
fed its poses with noise as large as whole arcs' in needle-sim (0.3 mm across, 0.8 mm along the line of sight,
1.5 deg), or as the measured fed poses err (their p99, correlated from frame to frame as theirs are), then coasts.
Each term of the stated covariance (``continuity._Motion.of``) is pinned by a case that fails without it: a track of
one pose (the velocity it does not know), a held pose of a needle moving at constant velocity (the motion it leaves
out), the measured fed poses' errors (the floor; also tests/needle_ar/test_band_track.py), and the closed form: the
filter's own constant-velocity step over the age with the needle's acceleration as its process noise, carried to the
circle's parameters by a finite difference of ``offset`` under a rotation of the filter's state (the cross term, the
acceleration, the anchor)."""

import dataclasses
import math

import cv2
import numpy as np
import pytest

from surgapp.sim.needle import _free
from surgapp.vision.circle_pose import CirclePose
from surgapp_needle_ar import continuity
from surgapp_needle_ar.circle_params import CHI2_5_3SIGMA, offset
from surgapp_needle_ar.continuity import PoseTrack

FPS = 30.0
AGES = (1, 3, 6, 15, 30, 60)  # frames since the last fed pose


def _truth(t: float, phases: np.ndarray) -> CirclePose:
    """The needle's circle at ``t``, 45 mm in front of the camera, facing it."""
    anchor = np.diag([1.0, -1.0, -1.0])  # its normal toward the camera
    T = _free(t, phases)
    R = anchor @ T[:3, :3]
    return CirclePose(anchor @ T[:3, 3] + [0.0, 0.0, 0.045], R[:, 2], 0.0085)


def _noisy(pose: CirclePose, rng: np.random.Generator) -> CirclePose:
    ray = pose.center / np.linalg.norm(pose.center)
    c = pose.center + rng.normal(0, 3e-4, 3) + ray * rng.normal(0, 8e-4)
    n = pose.normal + rng.normal(0, math.radians(1.5), 3)
    return CirclePose(c, n / np.linalg.norm(n), pose.radius)


# the measured fed poses (needle-sim, 25 seeds' whole-arc poses): p99 2.5 mm / 9.9 deg, so per axis these 1-sigmas (the
# 3-D / 2-D chi's p99 3.37 / 3.03); consecutive poses' errors correlate (0.60 centre, 0.71 normal, 8,445 pairs)
MEASURED_M, MEASURED_RAD = 2.5e-3 / 3.37, math.radians(9.9) / 3.03
MEASURED_RHO_M, MEASURED_RHO_RAD = 0.60, 0.71


def _measured_errors(rng: np.random.Generator):
    """An endless run of fed poses' errors as the measured ones: (centre m, normal rad) per pose, AR(1) with the
    measured frame-to-frame correlation and the measured p99 (Gaussian marginals)."""
    x = rng.normal(size=6)
    rho = np.array([MEASURED_RHO_M] * 3 + [MEASURED_RHO_RAD] * 3)
    while True:
        yield x[:3] * MEASURED_M, x[3:] * MEASURED_RAD
        x = rho * x + np.sqrt(1.0 - rho * rho) * rng.normal(size=6)


def _measured(pose: CirclePose, error) -> CirclePose:
    dc, dn = error
    n = pose.normal + dn
    return CirclePose(pose.center + dc, n / np.linalg.norm(n), pose.radius)


def _distances(fed: int, tracks: int = 24, measured: bool = False):
    """Per (moving, age): the squared distances of the truth from the prediction, in the stated covariance and in the
    capped isotropic sigmas (``measured``: fed with the measured fed poses' errors, else ``_noisy``)."""
    out = {}
    for seed in range(tracks):
        rng = np.random.default_rng(seed)
        phases = rng.uniform(0, 2 * np.pi, 8)
        t0 = rng.uniform(0, 20)
        track = PoseTrack()
        errors = _measured_errors(rng)
        for k in range(fed):
            truth = _truth(t0 + k / FPS, phases)
            track.accept(_measured(truth, next(errors)) if measured else _noisy(truth, rng), t0 + k / FPS)
        last = t0 + (fed - 1) / FPS
        for moving in (True, False):
            for age in AGES:
                stamp = last + age / FPS
                pred = track.predict(stamp, moving=moving)
                truth = _truth(stamp, phases)
                e = offset(pred, truth)
                capped = float(e[:3] @ e[:3]) / pred.sigma_m ** 2 + float(e[3:] @ e[3:]) / pred.sigma_rad ** 2
                out.setdefault((moving, age), []).append((pred.mahalanobis(truth), capped))
    return out


def test_the_stated_covariance_holds_its_truth_at_every_age():
    """Young tracks (one pose: the velocity it does not know, ``MOTION_SPEED_*``, carries the truth at 3-6 frames; two
    poses) and an established one."""
    for fed in (1, 2, 45):
        d = _distances(fed)
        for (moving, age), v in d.items():
            stated = np.array([x[0] for x in v])
            assert np.mean(stated < CHI2_5_3SIGMA) >= 23 / 24, (fed, moving, age, np.sort(stated)[-3:])
        allv = np.array([x[0] for v in d.values() for x in v])
        assert np.mean(allv < CHI2_5_3SIGMA) >= 0.985, fed


def test_the_capped_sigmas_do_not_and_the_covariance_still_informs():
    d = _distances(45)
    capped_late = np.array([x[1] for (moving, age), v in d.items() if age >= 30 for x in v])
    assert np.mean(capped_late < CHI2_5_3SIGMA) < 0.7  # the gate's scale is no statement of the error
    # informative one frame on: the centre's largest 1-sigma within a few mm, the normal's within 10 deg
    rng = np.random.default_rng(0)
    phases = rng.uniform(0, 2 * np.pi, 8)
    track = PoseTrack()
    for k in range(45):
        track.accept(_noisy(_truth(k / FPS, phases), rng), k / FPS)
    C = track.predict(45 / FPS).covariance
    assert math.sqrt(max(np.linalg.eigvalsh(C[:3, :3]))) < 3e-3
    assert math.degrees(math.sqrt(max(np.linalg.eigvalsh(C[3:, 3:])))) < 10.0


def test_fed_poses_erring_as_measured_stay_within_the_stated_covariance():
    """Fed poses as uncertain as the measured ones (their p99, correlated from frame to frame, so that the filter's
    averaging, which assumes 0.4 mm / 2 deg independent, does not shrink them): the truth within 3 sigma at every
    age, the one-frame predictions too (``FED_FLOOR_*``: without it 4-6 of 48 there)."""
    for fed in (3, 45):
        d = _distances(fed, tracks=48, measured=True)
        for (moving, age), v in d.items():
            stated = np.array([x[0] for x in v])
            assert np.mean(stated < CHI2_5_3SIGMA) >= 46 / 48, (fed, moving, age, np.sort(stated)[-3:])


def _velocity(t: float, phases: np.ndarray) -> np.ndarray:
    """The script's velocity at ``t`` in the camera frame (centre m/s, then the normal's rotation rad/s), by a central
    difference of ``_truth``."""
    h = 1e-4
    a, b = _truth(t - h, phases), _truth(t + h, phases)
    n = b.normal / np.linalg.norm(b.normal)
    w = np.cross(a.normal, n)
    angle = math.atan2(np.linalg.norm(w), float(a.normal @ n))
    return np.concatenate([(b.center - a.center) / (2 * h), w / max(np.linalg.norm(w), 1e-300) * angle / (2 * h)])


def _steady(t: float, start: CirclePose, velocity: np.ndarray) -> CirclePose:
    """A needle moving at the constant ``velocity`` (as ``_velocity``) from ``start`` at 0 s."""
    n = cv2.Rodrigues(velocity[3:] * t)[0] @ start.normal
    return CirclePose(start.center + velocity[:3] * t, n, start.radius)


def test_a_held_pose_states_the_motion_it_leaves_out():
    """A needle moving at a constant velocity the script reaches (its velocity at a random moment), the track fed 45
    exact poses: the held prediction (where the needle was last seen) leaves out its motion since, dt times the track's
    velocity, and states it: the truth within 1 sigma (d2 < 1, at 1-30 frames; the held ``v v^T``: without it up to
    9.1, and 1.9 with the velocity's rotation not carried from the filter's anchor to the camera)."""
    worst = []
    for seed in range(24):
        rng = np.random.default_rng(seed)
        phases = rng.uniform(0, 2 * np.pi, 8)
        t0 = rng.uniform(0, 20)
        start, velocity = _truth(t0, phases), _velocity(t0, phases)
        track = PoseTrack()
        for k in range(45):
            track.accept(_steady(k / FPS, start, velocity), k / FPS)
        for age in (1, 3, 6, 15, 30):
            stamp = (44 + age) / FPS
            pred = track.predict(stamp, moving=False)
            worst.append(pred.mahalanobis(_steady(stamp, start, velocity)))
    assert max(worst) < 1.0, np.sort(worst)[-3:]


def _edge_on_covariance() -> np.ndarray:
    """An edge-on pose's stated covariance (5x5): the depth and the normal's turn about one axis poorly known."""
    return np.diag([3e-4 ** 2, 3e-4 ** 2, 3e-3 ** 2, math.radians(1.0) ** 2, math.radians(12.0) ** 2])


def _filter_step(P: np.ndarray, dt: float, velocity: np.ndarray | None) -> np.ndarray:
    """The pose block of OpenCV's constant-velocity Kalman step over ``dt`` from the posterior ``P`` (12x12), with the
    needle's largest acceleration as its white process noise (as the core filter's Q, one step); ``velocity``: a held
    pose's displacement it leaves out (dt v) added as an uncertainty."""
    kf = cv2.KalmanFilter(12, 6, 0, cv2.CV_64F)
    F = np.eye(12)
    F[:6, 6:] = dt * np.eye(6)
    q2 = np.array([continuity.MOTION_ACCEL_M] * 3 + [continuity.MOTION_ACCEL_RAD] * 3) ** 2
    Q = np.zeros((12, 12))
    Q[:6, :6], Q[6:, 6:] = np.diag(q2 * dt ** 4 / 4), np.diag(q2 * dt ** 2)
    Q[:6, 6:] = Q[6:, :6] = np.diag(q2 * dt ** 3 / 2)
    kf.transitionMatrix, kf.processNoiseCov = F, Q
    kf.errorCovPost, kf.statePost = P.copy(), np.zeros((12, 1))
    kf.predict()
    S = kf.errorCovPre[:6, :6].copy()
    if velocity is not None:
        S += dt * dt * np.outer(velocity, velocity)
    return S


def _circle_jacobian(track: PoseTrack, pred, dt: float, moving: bool) -> np.ndarray:
    """d offset(pred, the circle) / d (centre, the filter's rotation error), 5x6, by central differences: the filter's
    rotation is ``anchor exp([r]x)`` with r its velocity times dt (moving) or 0 (held); a rotation error e makes it
    ``anchor exp([r + e]x)``, the circle's normal its z axis."""
    A, v = track._out.T[:3, :3], track._out.velocity
    r = v[3:] * dt if moving else np.zeros(3)
    c = pred.pose.center
    J = np.zeros((5, 6))
    J[:3, :3] = np.eye(3)
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        ends = [offset(pred, CirclePose(c, (A @ cv2.Rodrigues(r + s * e)[0])[:, 2], 0.0)) for s in (1.0, -1.0)]
        J[:, 3 + k] = (ends[0] - ends[1]) / (2 * h)
    return J


@pytest.mark.parametrize("moving", [True, False])
def test_the_covariance_is_the_filters_step_in_the_circles_parameters(moving):
    """Closed form: an established track (its last pose edge-on, so that the rotation's uncertainty is anisotropic and
    its frame matters), the needle turning; the stated covariance at 1-15 frames is the filter's constant-velocity step
    over the age (the posterior's cross terms, its velocity's uncertainty, the needle's acceleration as white noise;
    held: plus the velocity it leaves out) carried into the circle's parameters by the Jacobian above, plus the fed
    poses' floor, to 0.5 % (the anchor's first order: 0.05 % at 6 frames).  Without the cross term it is off by 29-35 %,
    the acceleration 1.6-3.5 % (3 frames), the anchor 1.6-7.8 %, the floor 84-86 %, the held v v^T 51 %."""
    rng = np.random.default_rng(3)
    phases = rng.uniform(0, 2 * np.pi, 8)
    track = PoseTrack()
    for k in range(45):
        track.accept(_noisy(_truth(k / FPS, phases), rng), k / FPS)
    edge_on = _truth(45 / FPS, phases)
    track.accept(edge_on, 45 / FPS, covariance=_edge_on_covariance())
    floor = np.diag([continuity.FED_FLOOR_M ** 2] * 3 + [continuity.FED_FLOOR_RAD ** 2] * 2)
    for age in (1, 3, 6):
        dt = age / FPS
        pred = track.predict(45 / FPS + dt, moving=moving)
        S = _filter_step(track.kf.kf.errorCovPost, dt, None if moving else track._out.velocity)
        M = _circle_jacobian(track, pred, dt, moving)
        want = M @ S @ M.T + floor
        scale = np.sqrt(np.outer(np.diag(want), np.diag(want)))
        assert np.max(np.abs(pred.covariance - want) / scale) < 5e-3, (age, pred.covariance - want)


def test_a_prediction_copied_to_another_pose_states_its_own_covariance():
    """``dataclasses.replace(pred, pose=...)`` after ``pred.covariance`` was asked: the copy states the covariance about
    its own normal, as a copy made before anyone asked (the rotation block anisotropic after an edge-on pose, so the
    normal it is expressed about matters; a cache shared with ``pred`` answered ``pred``'s)."""
    rng = np.random.default_rng(3)
    phases = rng.uniform(0, 2 * np.pi, 8)
    track = PoseTrack()
    for k in range(45):
        track.accept(_noisy(_truth(k / FPS, phases), rng), k / FPS)
    track.accept(_truth(45 / FPS, phases), 45 / FPS, covariance=_edge_on_covariance())
    stamp = 46 / FPS
    turned = _truth(60 / FPS, phases)  # the normal 0.5 s on
    pred = track.predict(stamp)
    asked = pred.covariance
    moved = dataclasses.replace(pred, pose=CirclePose(pred.pose.center, turned.normal, 0.0))
    fresh = dataclasses.replace(track.predict(stamp), pose=moved.pose)
    assert np.array_equal(moved.covariance, fresh.covariance)
    assert np.max(np.abs(moved.covariance - asked)) > 1e-3 * np.max(np.abs(asked[3:, 3:]))
