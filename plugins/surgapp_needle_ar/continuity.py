"""Ours: temporal continuity of the needle's pose through the core's pose Kalman filter.

The filter (``surgapp.vision.filters.PoseKalmanFilter``, constant velocity on translation and rotation)
follows the chosen circle poses; before each frame it predicts where the needle is, and the disambiguation
charges each candidate for its distance from that prediction, in units of how uncertain the prediction is
(it grows with the time since the last accepted pose).  A circle pose has no in-plane angle, so each
measurement's rotation is the previous filtered rotation turned by the smallest rotation that takes its z
axis to the new normal: the in-plane angle stays continuous and the filter sees only the normal's motion.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
import cv2
from scipy.special import ndtr

from surgapp.sim.needle import FREE_BOUNDS
from surgapp.vision.circle_pose import CirclePose, _dot, cross3, norm3, normal_angle, plane_basis
from surgapp.vision.filters import _EYE4, FilteredPose, PoseKalmanFilter
from surgapp.vision.so3 import right_jacobian
from surgapp_needle_ar.circle_params import offset
from surgapp_needle_ar.edge_on import largest_sigma

WEAK = 10.0  # a weak pose's measurement noise, in multiples of a whole arc's
CAP_M, CAP_RAD = 0.003, math.radians(6.0)  # the prediction's growth of uncertainty is capped at these
# (``sigma_m`` / ``sigma_rad``: the gate's and the priors' scale, not a statement of the error; ``covariance`` is that)
# The prediction's stated covariance (``Prediction.covariance``): the filter's own posterior carried over the age, the
# left-out velocity for a held pose, and what the filter does not model (needle-sim, 13 seeds: with these, 99.3 % of
# 11,262 predictions held their truth within 3 sigma; free motion's one frame old 98.7 / 99.4 % (moving / held), 2-6
# frames old 90.7-97.6 % (tracks on the wrong circle), older 97.4-100 %; MEASUREMENTS.md, "Session 16, the gate"):
# needle-sim's free motion in the camera frame (the one source of these bounds and of tracking's CONFIRM_SPEED /
# CONFIRM_TURN; needle-sim's, though they gate real video too: README "Ours, beyond the paper"): the script's
# (``surgapp.sim.needle.FREE_BOUNDS``, from ``_free``'s terms: 56.0 mm/s, 65.4 mm/s^2, the normal 21.5 deg/s, 0.222
# rad/s^2) plus the endoscope's own motion (sessions/needle-sim.toml: 4 mm at 0.05 Hz along x, 2 deg at 0.04 Hz about
# its marker; the needle within 0.294 m of the marker: its anchor 0.2372 m away plus the script's 56.1 mm reach), to
# first order: the rotating frame's cross terms (Coriolis 2 w_scope x v ~1.0 mm/s^2, w_scope x w_needle ~0.003
# rad/s^2) are left out, ~1.5 % of each bound
SCOPE_SWAY_M, SCOPE_SWAY_HZ, SCOPE_TURN_RAD, SCOPE_TURN_HZ = 0.004, 0.05, math.radians(2.0), 0.04
SCOPE_REACH_M = 0.294  # 0.2933 rounded up (tests/needle_ar/test_scope_bounds.py reads it from the session)
_SCOPE_W, _SCOPE_V = 2 * math.pi * SCOPE_SWAY_HZ, 2 * math.pi * SCOPE_TURN_HZ
MOTION_ACCEL_M = FREE_BOUNDS.accel_m + SCOPE_SWAY_M * _SCOPE_W ** 2 + SCOPE_TURN_RAD * _SCOPE_V ** 2 * SCOPE_REACH_M
MOTION_ACCEL_RAD = FREE_BOUNDS.turn_accel_rad + SCOPE_TURN_RAD * _SCOPE_V ** 2  # the needle's largest acceleration
# (m/s^2, 0.0665) and the normal's (rad/s^2, 0.224), white over the age (as the filter's q)
MOTION_SPEED_M = FREE_BOUNDS.speed_m + SCOPE_SWAY_M * _SCOPE_W + SCOPE_TURN_RAD * _SCOPE_V * SCOPE_REACH_M
MOTION_SPEED_RAD = FREE_BOUNDS.turn_rad + SCOPE_TURN_RAD * _SCOPE_V  # ... its largest speed (m/s, 0.0598; the
# normal's rad/s, 0.384): the velocity a track of fewer than 3 poses does not know (the filter starts it at rest
# within 10x r)
FED_FLOOR_M, FED_FLOOR_RAD = 0.75e-3, math.radians(3.3)  # the poses fed to the tracks are this uncertain, not the
# filter's 0.4 mm / 2 deg: the p99 of 4,417 fed poses' errors (measured and branch-from-the-track, both sequences of
# 13 needle-sim seeds at 6cc94bc: centre 2.53 mm, normal 9.9 deg) over the 3-D / 2-D chi's p99 (3.37 / 3.03)


@dataclass(frozen=True)
class Prediction:
    """The predicted circle (centre m, normal toward the camera) and its 1-sigma uncertainty (m, rad)."""

    pose: CirclePose
    sigma_m: float
    sigma_rad: float
    age_s: float  # time since the last accepted pose
    held: bool = False  # the last pose held (``PoseTrack.predict(moving=False)``), not moved by the track's velocity
    track: int | None = None  # the index of the ``TwoHypotheses`` track that predicted it (None: no such track)
    motion: "_Motion | None" = field(default=None, compare=False)  # what its stated covariance is computed from
    # (``PoseTrack.predict``; None: none)

    @functools.cached_property
    def covariance(self) -> np.ndarray | None:
        """The prediction's stated 5x5 covariance about ``pose`` (centre m; the normal's small rotation rad about
        ``plane_basis(pose.normal)``'s u, v: the parameters of ``band_pose.offset`` and ``FrameResult.covariance``), or
        None for a prediction no track made.  Unlike ``sigma_m`` / ``sigma_rad`` (capped: the gate's scale) it grows
        with the age as the needle's motion allows, and it is anisotropic (a held pose is uncertain along the track's
        velocity, a moving one where the filter's velocity is).  Computed when first asked (the tracker's gates do
        not need it) and kept by this prediction (``cached_property``: a copy by ``dataclasses.replace``, another
        pose or age, computes its own about its own normal and age)."""
        return None if self.motion is None else self.motion.of(self.pose.normal, self.age_s)

    def mahalanobis(self, pose: CirclePose) -> float:
        """The squared Mahalanobis distance (5 dof) of ``pose`` from the prediction in its stated ``covariance``
        (nan without one)."""
        C = self.covariance
        if C is None:
            return math.nan
        e = offset(self, pose)  # (the prediction has the band pose's ``pose``)
        return float(e @ np.linalg.solve(C, e))

    def cost(self, pose: CirclePose, lateral: float = 1.0) -> float:
        """Squared normalised distance of a candidate from the prediction (centre and normal); the centre's
        offset across the line of sight counts ``1 / lateral`` as much."""
        # on Python scalars: the numpy form's IEEE operations (3-vector dot products and norms sum in order; a zero
        # centre gives nan, as numpy's 0 / 0), at a fifth of its per-call cost (five calls a tracked frame)
        c0, c1, c2 = np.asarray(self.pose.center, dtype=float).tolist()
        p0, p1, p2 = np.asarray(pose.center, dtype=float).tolist()
        d0, d1, d2 = p0 - c0, p1 - c1, p2 - c2
        k = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2) or math.nan
        r0, r1, r2 = c0 / k, c1 / k, c2 / k
        along = d0 * r0 + d1 * r1 + d2 * r2
        e0, e1, e2 = d0 - along * r0, d1 - along * r1, d2 - along * r2
        across = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2) / lateral
        dn = normal_angle(pose.normal, self.pose.normal) / self.sigma_rad
        return (along * along + across * across) / self.sigma_m ** 2 + dn * dn


@dataclass(frozen=True, eq=False)
class _Motion:
    """A track's state behind one prediction: the filter's posterior covariance (12x12, pose then velocity), its
    rotation anchor, velocity and whether the pose was moved; ``of(normal, dt)`` the stated 5x5."""

    P: np.ndarray
    anchor: np.ndarray
    velocity: np.ndarray
    moving: bool
    young: bool  # fewer than 3 poses: the velocity is not known

    def of(self, normal: np.ndarray, dt: float) -> np.ndarray:
        """The pose block carried over ``dt`` (moving: F P F^T with F the constant-velocity step; held: the pose's own
        block plus the velocity left out, its uncertainty and itself), the needle's unmodelled acceleration over dt
        (``MOTION_ACCEL_*``, white: a^2 dt^4 / 4), an unknown velocity for a young track (``MOTION_SPEED_*``), in the
        5 circle parameters about ``normal``, plus the fed poses' floor (``FED_FLOOR_*``)."""
        P = self.P
        Pvv = P[6:, 6:].copy()
        if self.young:
            Pvv += np.diag([MOTION_SPEED_M ** 2] * 3 + [MOTION_SPEED_RAD ** 2] * 3)
        cross = P[:6, 6:] + P[6:, :6]
        S = P[:6, :6] + dt * cross + dt * dt * Pvv
        if not self.moving:
            S = S + dt * dt * np.outer(self.velocity, self.velocity)
        q = dt ** 4 / 4
        S[:3, :3] += np.eye(3) * (MOTION_ACCEL_M ** 2 * q)
        S[3:, 3:] += np.eye(3) * (MOTION_ACCEL_RAD ** 2 * q)
        u, v = plane_basis(normal / np.linalg.norm(normal))
        G = np.column_stack([u, v]).T @ self.anchor  # the anchor-frame rotation error's (u, v) components
        out = np.zeros((5, 5))
        out[:3, :3] = S[:3, :3]
        out[3:, 3:] = G @ S[3:, 3:] @ G.T
        out[:3, 3:] = S[:3, 3:] @ G.T
        out[3:, :3] = out[:3, 3:].T
        out[:3, :3] += np.eye(3) * FED_FLOOR_M ** 2
        out[3:, 3:] += np.eye(2) * FED_FLOOR_RAD ** 2
        return out


class PoseTrack:
    """The filtered needle pose over frames: ``predict(stamp)`` before a frame, ``accept(pose, stamp)`` after
    a valid one.  Forgets the track ``max_age_s`` after the last accepted pose, or ``coast_s`` after the last
    strong one (a whole arc's: edge-on and weak poses lean on the prediction, so they cannot keep a track alive)."""

    def __init__(self, *, meas_sigma_m: float = 4e-4, meas_sigma_rad: float = math.radians(2.0),
                 accel_sigma_m: float = 0.5, angular_accel_sigma_rad: float = 8.0, max_age_s: float = 3.0,
                 coast_s: float = 3.0) -> None:
        self._args = dict(meas_sigma_m=meas_sigma_m, meas_sigma_rad=meas_sigma_rad, accel_sigma_m=accel_sigma_m,
                          angular_accel_sigma_rad=angular_accel_sigma_rad, max_predict_s=max_age_s)
        self.meas_sigma_m, self.meas_sigma_rad = meas_sigma_m, meas_sigma_rad
        self.accel_m, self.accel_rad = accel_sigma_m, angular_accel_sigma_rad
        self.max_age_s = max_age_s
        self.coast_s = coast_s  # ... and it ends this long after the last strong (whole-arc) pose
        self.index: int | None = None  # its place in a ``TwoHypotheses`` (set there), carried by its predictions
        self.reset()

    def reset(self) -> None:
        self.kf = PoseKalmanFilter(**self._args)
        self._out = None  # the last FilteredPose
        self._stamp: float | None = None
        self._strong = -math.inf  # the stamp of the last pose from a whole arc
        self.accepted = 0  # poses accepted since the reset
        self._sigmas = (self.meas_sigma_m, self.meas_sigma_rad)  # the last accepted pose's 1-sigma (m, rad)
        self._predicted: tuple | None = None  # ``predict``'s last answer and what it was computed from

    @property
    def active(self) -> bool:
        return self._out is not None

    def predict(self, stamp: float, *, moving: bool = True) -> Prediction | None:
        """Where the needle should be at ``stamp`` (None without a recent track); the state is not changed.
        ``moving=False``: where it was last seen (no extrapolation; for coasting through cut arcs, where a
        velocity from the arc's last, shrinking, whole views carried the prior away: measured 12 mm in 1 s)."""
        if self._out is None or self._stamp is None:
            return None
        dt = float(stamp) - self._stamp
        if dt > self.max_age_s or dt < 0 or float(stamp) - self._strong > self.coast_s:
            return None
        T = self._out.T
        # a frame predicts each track several times at its stamp: the circle and sigmas are remembered by what they
        # are computed from (the filtered pose by identity: every change of the track replaces it; the scalars by
        # value), their arrays read-only; each call still gets its own Prediction and ``_Motion``, with a copy of
        # the filter's covariance: OpenCV's KalmanFilter predicts and corrects into the array it hands out, so a
        # covariance asked after the track stepped on would otherwise be the stepped one
        key = (float(stamp), moving, self._stamp, self._strong, self.accepted, self._sigmas, self.accel_m,
               self.accel_rad)
        last = self._predicted
        if last is not None and last[0] is self._out and last[1] == key:
            c, n, sigmas = last[2]
        else:
            c, n, sigmas = self._predicted_circle(dt, moving)
            self._predicted = (self._out, key, (c, n, sigmas))
        motion = _Motion(self.kf.kf.errorCovPost.copy(), T[:3, :3], self._out.velocity, moving, self.accepted < 3)
        return Prediction(CirclePose(c, n, 0.0), sigmas[0], sigmas[1], dt, not moving, self.index, motion)

    def _predicted_circle(self, dt: float, moving: bool) -> tuple[np.ndarray, np.ndarray, tuple]:
        """``predict``'s centre and normal (read-only) ``dt`` after the last pose, and its (capped) sigma_m,
        sigma_rad."""
        v = self._out.velocity if moving else np.zeros(6)
        T = self._out.T
        c = T[:3, 3] + v[:3] * dt
        n = T[:3, :3] @ cv2.Rodrigues(v[3:] * dt)[0][:, 2]  # cv2: a tenth of scipy's Rotation per call
        if n @ c > 0:
            n = -n
        c.flags.writeable = n.flags.writeable = False
        # measurement noise plus the white-acceleration growth over dt (a constant-velocity model's sigma)
        young = 1.0 if self.accepted >= 3 else 2.0  # a track of one or two poses has no velocity yet
        m_m, m_r = self._sigmas  # the last pose's own uncertainty (an edge-on one's is larger)
        g_m, g_r = 0.5 * self.accel_m * dt * dt + 0.02 * dt, 0.5 * self.accel_rad * dt * dt + 0.5 * dt
        return c, n, (young * math.hypot(m_m, min(g_m, CAP_M)), young * math.hypot(m_r, min(g_r, CAP_RAD)))

    def accept(self, pose: CirclePose, stamp: float, *, weak: bool = False,
               covariance: np.ndarray | None = None, posterior: np.ndarray | None = None) -> None:
        """Fuse an accepted circle pose; a ``weak`` one (from a short arc, leaning on the prediction itself)
        with ``WEAK`` times the measurement noise, so that it cannot drag the track along; one with a
        ``covariance`` (5x5: centre m, the normal's small rotation rad about ``plane_basis(normal)``'s u, v;
        an edge-on needle's image-only estimate and covariance, ``edge_on``) with that noise, and the
        predictions after it as uncertain as its ``posterior`` (the same 5x5 with the prior it was fitted with)
        at least.  Only a whole arc's pose (neither weak nor with a covariance) renews ``coast_s``."""
        R = self._rotation(pose.normal)
        T = _EYE4.copy()  # (np.eye's construction costs twice a copy)
        T[:3, :3], T[:3, 3] = R, pose.center
        cov = None
        if weak:
            cov = np.diag([(WEAK * self.meas_sigma_rad) ** 2] * 3 + [(WEAK * self.meas_sigma_m) ** 2] * 3)
            self._sigmas = (self.meas_sigma_m, self.meas_sigma_rad)  # not an earlier edge-on pose's
        elif covariance is not None:
            cov = self._filter_covariance(pose, R, covariance)
            P = covariance if posterior is None else posterior
            self._sigmas = (max(self.meas_sigma_m, largest_sigma(P[:3, :3])),
                            max(self.meas_sigma_rad, largest_sigma(P[3:, 3:])))
        else:
            self._strong = float(stamp)
            self._sigmas = (self.meas_sigma_m, self.meas_sigma_rad)
        self._out = self.kf.step(T, float(stamp), cov)
        self._stamp = float(stamp)
        self.accepted += 1

    def partial(self, bounds, stamp: float, *, gate: float = 5.0, max_sigma_m: float = math.inf,
                max_sigma_rad: float = math.inf, check=None, commit: bool = True
                ) -> tuple[CirclePose, np.ndarray] | None:
        """Fuse what an image bounds but does not measure (an edge-on band's: ``band_pose.BandBounds``):
        ``bounds`` are (kind, t, lo, hi), the circle's centre ("centre": t . c, m) or normal ("normal": t . n, lo =
        -hi: a normal is a line) known to lie within [lo, hi] (either may be infinite), and nothing else.
        Each is a flat likelihood, so the filter's Gaussian (its own prediction, state and covariance, the
        velocities included) is truncated to it and moment-matched, one bound after the other (a Kalman update
        along that direction only: inside its interval a prediction is left as it is, its uncertainty
        growing; Simon and Simon's truncated-density form of the inequality-constrained Kalman filter); a
        prediction more than 1 sigma beyond a bound is first made that uncertain along it (its miss).  Returns
        the filtered circle and its 5x5 covariance (the filter's posterior); None, the track unchanged, when a
        bound lies ``gate`` sigmas or more beyond the prediction (the band is off the track).  Like an edge-on
        pose it does not renew ``coast_s``; the predictions after it are as uncertain as its posterior.  Nor
        is the track changed when the posterior's centre or normal is more uncertain than ``max_sigma_m`` /
        ``max_sigma_rad`` (largest 1-sigma): a track that vague would still decide the next whole arc's ambiguity
        by continuity (needle-sim seed 3 re-locked on the wrong circle, 24-44 deg off, after such a stretch),
        where a track left to age restarts from the image.  ``check`` (the filtered circle -> bool): the caller's
        last word on the result (the image it must explain) before the track is changed.  ``commit`` False: the
        same answer, the track left as it was (the caller reports the result without feeding it)."""
        if self._out is None or self.predict(stamp) is None:
            return None
        kf = self.kf
        saved = (kf.kf.statePost.copy(), kf.kf.errorCovPost.copy(), kf.anchor.copy(), kf.stamp, kf.T.copy(),
                 kf.last_measurement)

        def restore() -> None:
            kf.kf.statePost, kf.kf.errorCovPost, kf.anchor, kf.stamp, kf.T, kf.last_measurement = saved

        kf.step(None, float(stamp))  # the filter's own prediction (within max_age_s: predict() said so)
        x, P = kf.kf.statePost[:, 0].copy(), kf.kf.errorCovPost.copy()
        A = kf.anchor
        n0 = A[:, 2].copy()
        for kind, t, lo, hi in bounds:
            h = np.zeros(12)
            if kind == "centre":
                h[:3] = t
                value = float(t @ x[:3])
            else:  # t . n with n = A exp([delta]) e_z ~ n0 + (A delta) x n0: d(t . n) / d delta = A^T (n0 x t)
                h[3:6] = A.T @ cross3(n0, t)
                value = float(t @ n0) + float(h[3:6] @ x[3:6])
            s2 = float(h @ P @ h)
            s = math.sqrt(max(s2, 1e-30))
            a, b = (lo - value) / s, (hi - value) / s
            if a >= gate or b <= -gate:
                restore()
                return None
            if a <= 0.0 <= b:  # the prediction within the bound: left alone (truncating it every frame by the same
                continue  # bound, a constraint and no new measurement, pushed it inward frame after frame: needle-sim
                # seed 11's depth gained 4 mm/s of velocity a frame and ran 25 mm off in 0.6 s)
            Ph = P @ h
            beyond = a if a > 0.0 else -b  # sigmas beyond the bound: a prediction the band shows over-confident
            if beyond > 1.0:  # is made as uncertain as its miss along h first (a track fed poses that drifted
                # keeps a tight covariance; truncated as it is, it sat on the bound, its stated 1-sigma a tenth
                # of its error: ray-cast, 6.4 deg off at 0.7 deg stated)
                P = P + np.outer(Ph, Ph) * ((beyond * beyond - 1.0) / s2)
                Ph, s2, s = Ph * beyond * beyond, s2 * beyond * beyond, s * beyond
                a, b = (lo - value) / s, (hi - value) / s
            mean, var = _truncated(a, b)
            x = x + Ph * (mean * s / s2)
            P = P - np.outer(Ph, Ph) * ((1.0 - var) / s2)
        P = 0.5 * (P + P.T)
        if largest_sigma(P[:3, :3]) > max_sigma_m or largest_sigma(P[3:6, 3:6]) > max_sigma_rad:
            restore()
            return None
        anchor = A @ cv2.Rodrigues(np.ascontiguousarray(x[3:6]))[0]  # the rotation folded into the anchor, as the
        x[3:6] = 0.0  # filter does after each step (its rotation state stays near zero)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = anchor, x[:3]
        kf.kf.statePost, kf.kf.errorCovPost, kf.anchor, kf.T = x[:, None].copy(), P, anchor, T
        out = self._circle()
        ok = check is None or check(out[0])
        if not (commit and ok):
            restore()
            return out if ok else None
        kf.last_measurement = float(stamp)
        self._out = FilteredPose(T.copy(), "tracking", 0.0, x[6:].copy())
        self._stamp = float(stamp)
        self.accepted += 1
        self._sigmas = (max(self.meas_sigma_m, largest_sigma(out[1][:3, :3])),
                        max(self.meas_sigma_rad, largest_sigma(out[1][3:, 3:])))
        return out

    def _circle(self) -> tuple[CirclePose, np.ndarray]:
        """The filter's current circle (its rotation's z axis the normal, toward the camera) and 5x5 covariance
        (centre m; the normal's small rotation about ``plane_basis(normal)``'s u, v): its pose block, the rotation
        errors taken from the anchor's axes to the camera's."""
        T, P = self.kf.T, self.kf.kf.errorCovPost
        c, n = T[:3, 3].copy(), T[:3, 2].copy()
        if n @ c > 0:
            n = -n
        A = T[:3, :3]
        u, v = plane_basis(n)
        G = np.column_stack([u, v]).T @ A  # the anchor-frame rotation error's (u, v) components
        out = np.zeros((5, 5))
        out[:3, :3] = P[:3, :3]
        out[3:, 3:] = G @ P[3:6, 3:6] @ G.T
        out[:3, 3:] = P[:3, 3:6] @ G.T
        out[3:, :3] = out[:3, 3:].T
        return CirclePose(c, n, 0.0), out

    def expire(self, stamp: float) -> None:
        """A frame without a pose: the track ends once the last pose is ``max_age_s`` old."""
        if self._stamp is not None and (float(stamp) - self._stamp > self.max_age_s
                                        or float(stamp) - self._strong > self.coast_s):
            self.reset()

    def _filter_covariance(self, pose: CirclePose, R: np.ndarray, covariance: np.ndarray) -> np.ndarray:
        """A circle pose's 5x5 covariance as the filter's 6x6 measurement noise (rvec, then tvec): the normal's
        rotations about u, v in the camera frame, the in-plane angle (which a circle does not show: the
        measurement continues the filter's) at the configured noise; then from rotations about the camera's
        axes to the rotation vector's errors (the inverse of the left Jacobian the filter applies)."""
        n = pose.normal / np.linalg.norm(pose.normal)
        u, v = plane_basis(n)
        B = np.column_stack([u, v, n])
        rot = np.zeros((3, 3))
        rot[:2, :2] = covariance[3:, 3:]
        rot[2, 2] = self.meas_sigma_rad ** 2
        cross = np.zeros((3, 3))
        cross[:2] = covariance[3:, :3]
        Jl_inv = np.linalg.inv(right_jacobian(cv2.Rodrigues(R)[0][:, 0]).T)
        G = Jl_inv @ B
        out = np.zeros((6, 6))
        out[:3, :3] = G @ rot @ G.T
        out[3:, 3:] = covariance[:3, :3]
        out[:3, 3:] = G @ cross
        out[3:, :3] = out[:3, 3:].T
        return out

    def _rotation(self, normal: np.ndarray) -> np.ndarray:
        """A rotation whose z axis is ``normal``, continuing the previous filtered rotation's in-plane angle."""
        n = np.asarray(normal, dtype=float)
        n = n / norm3(n)  # (``np.linalg.norm``'s arithmetic on a 3-vector, without its argument handling)
        if self._out is None:
            u, v = plane_basis(n)
            return np.column_stack([u, v, n])
        R0 = self._out.T[:3, :3]
        z0 = R0[:, 2]
        cos = float(_dot(z0, n))
        if cos < 0:  # a normal is a line: follow the sign the filter has (it flips when the plane is edge-on)
            n, cos = -n, -cos  # (z0 . -n is -(z0 . n) to the bit: each product and the sum change sign)
        axis = cross3(z0, n)
        s = norm3(axis)
        if s < 1e-12:
            return R0.copy()
        return cv2.Rodrigues(axis / s * math.atan2(s, cos))[0] @ R0


class TwoHypotheses:
    """Ours: both readings of the ambiguity followed over time, each by its own ``PoseTrack``.

    Every frame the two candidate circles are assigned to the two tracks by the cheaper pairing (each track
    takes the candidate nearest its prediction, and the two never take the same one, so the ambiguity stays
    represented through a face-on pass, where the candidates cross).  Each track accumulates the image cost of
    the candidates it took (decaying by ``memory`` per frame); the track with the lower sum is the needle.  A
    wrong first reading is so overturned once the image keeps disagreeing, and a single frame with a
    misleading cue does not flip the answer."""

    def __init__(self, *, memory: float = 0.9, **track_args) -> None:
        self.memory = memory
        self.tracks = (PoseTrack(**track_args), PoseTrack(**track_args))
        for k, track in enumerate(self.tracks):
            track.index = k
        self.evidence = np.zeros(2)

    def reset(self) -> None:
        for t in self.tracks:
            t.reset()
        self.evidence = np.zeros(2)

    @property
    def best(self) -> int:
        """The track that is the needle (the lower accumulated image cost among the active ones)."""
        active = [k for k in (0, 1) if self.tracks[k].active]
        return min(active, key=lambda k: self.evidence[k]) if active else 0

    def predict(self, stamp: float, *, moving: bool = True) -> Prediction | None:
        """The best track's prediction (None without a track)."""
        return self.tracks[self.best].predict(stamp, moving=moving)

    def other_motion(self, pred: Prediction, stamp: float) -> Prediction | None:
        """The prediction ``pred`` of one of the tracks under its other motion model: held where the needle was
        last seen for a moving one, moved by its velocity for a held one; None when no track of these predicted
        ``pred`` (its ``track`` index, which ``dataclasses.replace`` keeps: found by the index, not by comparing
        predicted centres, which a prediction moved or rebuilt elsewhere no longer matched)."""
        if pred.track is None or not 0 <= pred.track < len(self.tracks):
            return None
        return self.tracks[pred.track].predict(stamp, moving=pred.held)

    def assign(self, poses: tuple[CirclePose, CirclePose], stamp: float, *, cap: float = math.inf
               ) -> tuple[int, int] | None:
        """Which candidate each track takes (candidate index per track); None when no track is active.
        ``cap``: a track whose costs for both candidates reach it (beyond its gate for both: neither is that track's
        reading) takes no part, the other taking its nearer candidate; so a track that coasted far off does not push
        the other onto its worse one (needle-sim seed 31: a second track 90 mm / 49 deg off after 1.4 s, its costs
        915 / 866, outweighed the needle track's 1.7 / 8.8).  Otherwise (both within reach of a candidate, or both
        beyond) the cheaper pairing of the costs as they are."""
        sums = self._pairings(self._costs(poses, stamp), cap)
        if sums is None:
            return None
        return (0, 1) if sums[0] <= sums[1] else (1, 0)

    def _costs(self, poses: tuple[CirclePose, CirclePose], stamp: float) -> list[list[float] | None]:
        """Each track's costs for the two candidates (None: the track predicts nothing)."""
        return [None if q is None else [q.cost(p) for p in poses] for q in (t.predict(stamp) for t in self.tracks)]

    @staticmethod
    def _pairings(costs: list[list[float] | None], cap: float) -> tuple[float, float] | None:
        """The two pairings' summed ``costs`` (straight, swapped) as ``assign`` compares them; None with no track."""
        if costs[0] is None and costs[1] is None:
            return None
        c = [ck if ck is not None else [0.0, 0.0] for ck in costs]
        far = [min(ck) >= cap for ck in c]
        if far[0] != far[1]:
            c = [[0.0, 0.0] if far[k] else c[k] for k in (0, 1)]
        return c[0][0] + c[1][1], c[0][1] + c[1][0]

    def prior_evidence(self, poses: tuple[CirclePose, CirclePose], stamp: float, cap: float) -> np.ndarray:
        """The evidence this frame's image costs add to: each track's own, mixed with the other's by the chance that
        the pairing gave the tracks each other's branch.  The pairing's costs are squared normalised distances (-2 log
        likelihood), so the swapped pairing is ``exp(-margin / 2)`` as likely as the chosen one (``margin``: the two
        pairings' sums apart, ``assign``'s, at ``cap``); the image costs read as negative log-likelihoods, a track's
        evidence becomes ``-log((1 - p) exp(-own) + p exp(-other))``: the two tracks' gap is kept up to ~``margin /
        2``.  That matters at a face-on pass, where the two circles meet and which track leaves on the needle's branch
        is nearly a coin toss: the evidence a track gathered before belongs to the branch it was on, not to the one it
        leaves on (needle-sim seeds 79 / 109 / 43 free: the track that led by 10-135 left on the wrong branch at
        margins 2-20 and stayed 20-43 deg off for 1-13 frames until the image overturned its lead).  Only while both
        tracks are within ``cap`` of a candidate: with one beyond it (the other branch's track lost, both readings of a
        border arc near the needle's track) the small margin is the near track's choice between the two candidates,
        and mixed there a held-back seed's lead went to the lost track (a border arc then posed 67 deg off)."""
        costs = self._costs(poses, stamp)
        sums = self._pairings(costs, cap)
        if sums is None or not all(t.active for t in self.tracks):
            return self.evidence
        if any(ck is None or min(ck) >= cap for ck in costs):
            return self.evidence  # a track beyond reach (or past its coast): the margin is the near track's own choice
        half = abs(sums[0] - sums[1]) / 2.0
        log_p = -np.logaddexp(0.0, half)  # log of the swap's chance, 1 / (1 + exp(half))
        log_q = -np.logaddexp(0.0, -half)  # log of its complement
        e = self.evidence
        return -np.logaddexp(log_q - e, log_p - e[::-1])

    def update(self, poses: tuple[CirclePose, CirclePose], image_costs: np.ndarray, stamp: float,
               assignment: tuple[int, int] | None, *, restart: bool = False, cap: float | None = None) -> None:
        """Fuse this frame's two candidates (``assignment`` from ``assign``, None: start both tracks).
        ``restart``: the tracks had lost the needle (its poses were discarded); each starts again from its
        candidate, keeping the image evidence gathered so far.  ``cap``: the evidence is ``prior_evidence``'s at it
        (None, the default: the tracks' own)."""
        if assignment is None:
            self.reset()
            assignment = (0, 1)
        elif not restart and cap is not None:
            self.evidence = self.prior_evidence(poses, stamp, cap)
        for k, j in enumerate(assignment):
            if restart:
                self.tracks[k].reset()
            elif not self.tracks[k].active:  # a track that coasted out while the other held: restart, neutral
                self.tracks[k].reset()
                self.evidence[k] = self.evidence[1 - k]
            self.tracks[k].accept(poses[j], stamp)
        self.evidence = self.memory * self.evidence + np.asarray(image_costs, dtype=float)[list(assignment)]

    def hold(self, pose: CirclePose, stamp: float) -> None:
        """A cut arc: its pose leans on the prediction, so neither track is fed (fed back, the short arcs'
        poses drifted along the family of circles that fit them: measured 5-19 mm); both coast."""

    def measure(self, pose: CirclePose, stamp: float, covariance: np.ndarray, posterior: np.ndarray) -> None:
        """A pose measured without the ambiguity (a nearly edge-on needle: both circles of the closed form
        merge there) with its ``covariance`` and ``posterior`` (``PoseTrack.accept``): the needle's track fuses
        it, the other coasts (reset to neutral evidence instead, seed 7 picked the wrong circle after an edge-on
        pass: 18-26 deg off)."""
        best = self.best
        self.tracks[best].accept(pose, stamp, covariance=covariance, posterior=posterior)

    def partial(self, bounds, stamp: float, **limits) -> tuple[CirclePose, np.ndarray] | None:
        """A partial measurement (``PoseTrack.partial``) fused by the needle's track (the other coasts, as for
        ``measure``): the filtered circle and its covariance, or None when it lies off the track."""
        return self.tracks[self.best].partial(bounds, stamp, **limits)

    def expire(self, stamp: float) -> None:
        for t in self.tracks:
            t.expire(stamp)


def _truncated(a: float, b: float) -> tuple[float, float]:
    """Mean and variance of a standard normal truncated to [a, b] (``a`` may be -inf, ``b`` inf).  Written out:
    ``scipy.stats.truncnorm.stats`` gives the same to 1e-15 at ~1.3 ms a call (up to six a frame);
    ``tests/needle_ar/test_band_bounds.py`` checks the two agree."""
    pa = math.exp(-0.5 * a * a) / math.sqrt(2 * math.pi) if math.isfinite(a) else 0.0
    pb = math.exp(-0.5 * b * b) / math.sqrt(2 * math.pi) if math.isfinite(b) else 0.0
    z = float(ndtr(b) - ndtr(a))
    if z < 1e-12:  # (the caller's gate keeps the bound within reach)
        return (a if abs(a) < abs(b) else b), 1e-6
    ta = a * pa if math.isfinite(a) else 0.0
    tb = b * pb if math.isfinite(b) else 0.0
    mean = (pa - pb) / z
    return mean, max(1.0 + (ta - tb) / z - mean * mean, 1e-6)
