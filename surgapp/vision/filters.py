"""A pose Kalman filter on ``cv2.KalmanFilter``: translation and rotation vector with their velocities.

The state is ``[t, r, dt/dt, dr/dt]`` (constant velocity, white-acceleration process noise) as in paper 002
(eq. 3-8).  The rotation is filtered *relative to the last estimate*: ``R = R_anchor exp([r]x)``, and after
each step the anchor absorbs ``r``.  So the filtered rotation vector stays small and never crosses the
+-180 deg wrap where an absolute rotation vector jumps (the lag the paper's Fig. 7 shows at +-200 deg).

``step(T or None, stamp)`` is the whole loop: it predicts through dropouts for ``max_predict_s`` (status
``"predicting"``), then holds the last pose with status ``"lost"`` until a measurement comes back, when it
re-initialises (``"tracking"``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from surgapp.errors import ConfigError
from surgapp.vision.so3 import right_jacobian

STATUSES = ("tracking", "predicting", "lost", "waiting")
_EYE4 = np.eye(4)  # copied (np.eye's construction costs twice a copy, twice a filter step); shared, so read-only
_EYE4.flags.writeable = False
_POS, _VEL = np.arange(6), np.arange(6, 12)  # the state's pose and velocity entries (paired)


@dataclass(frozen=True)
class FilteredPose:
    """The filter's output at one stamp.  ``T`` is None only before the first measurement."""

    T: np.ndarray | None
    status: str  # tracking | predicting | lost | waiting
    since_measurement_s: float  # time since the last measurement (0 when this step had one)
    velocity: np.ndarray  # (6,) translation (m/s) and rotation (rad/s, anchor frame)


class PoseKalmanFilter:
    """Constant-velocity Kalman filter of a 6-DOF pose (``T_a_b`` 4x4, metres)."""

    def __init__(self, *, accel_sigma_m: float = 2.0, angular_accel_sigma_rad: float = 20.0,
                 meas_sigma_m: float = 3e-4, meas_sigma_rad: float = 3e-3, max_predict_s: float = 0.3) -> None:
        for name, v in (("accel_sigma_m", accel_sigma_m), ("angular_accel_sigma_rad", angular_accel_sigma_rad),
                        ("meas_sigma_m", meas_sigma_m), ("meas_sigma_rad", meas_sigma_rad)):
            if not (v > 0 and np.isfinite(v)):
                raise ConfigError(f"PoseKalmanFilter.{name}: expected a positive number, got {v!r}")
        if not max_predict_s >= 0:
            raise ConfigError(f"PoseKalmanFilter.max_predict_s: expected >= 0 s, got {max_predict_s!r}")
        self.q = np.array([accel_sigma_m] * 3 + [angular_accel_sigma_rad] * 3)
        self.r = np.array([meas_sigma_m] * 3 + [meas_sigma_rad] * 3)
        self.max_predict_s = float(max_predict_s)
        self.kf = cv2.KalmanFilter(12, 6, 0, cv2.CV_64F)
        self.kf.measurementMatrix = np.hstack([np.eye(6), np.zeros((6, 6))])
        self._dt: float | None = None  # the dt the transition and process noise matrices were set for
        self._q_set: np.ndarray | None = None  # ... and the q (a caller may change q between frames)
        self._R_set: tuple[np.ndarray, np.ndarray] | None = None  # the r the measurement noise was built for, and it
        self.anchor: np.ndarray | None = None  # rotation the state's r is relative to
        self.stamp: float | None = None
        self.last_measurement: float | None = None
        self.T: np.ndarray | None = None

    # ------------------------------------------------------------------ the loop

    def step(self, T_measured: np.ndarray | None, stamp: float,
             measurement_covariance: np.ndarray | None = None) -> FilteredPose:
        """Advance to ``stamp`` and fuse ``T_measured`` (None: no detection this frame).

        ``measurement_covariance`` (6x6, rvec then tvec order as ``surgapp.vision.pnp.pose_covariance``)
        replaces the configured measurement noise for this step."""
        if T_measured is not None:
            T_measured = np.asarray(T_measured, dtype=float)
            if self.T is None or self.status_at(stamp) == "lost":
                self.reset(T_measured, stamp)
                return self._out("tracking", stamp)
            self._predict(stamp, pose=False)  # (the correction's re-anchored pose is the one kept)
            self._correct(T_measured, measurement_covariance)
            self.last_measurement = stamp
            return self._out("tracking", stamp)
        status = self.status_at(stamp)
        if status == "predicting":
            self._predict(stamp)
        return self._out(status, stamp)

    def status_at(self, stamp: float) -> str:
        if self.T is None:
            return "waiting"
        return "predicting" if stamp - self.last_measurement <= self.max_predict_s + 1e-9 else "lost"

    def reset(self, T: np.ndarray, stamp: float) -> None:
        """Start from pose ``T`` at rest."""
        self.anchor = T[:3, :3].copy()
        state = np.zeros((12, 1))
        state[:3, 0] = T[:3, 3]
        self.kf.statePost = state
        P = np.diag(np.concatenate([self.r ** 2, (10 * self.r) ** 2]))
        self.kf.errorCovPost = P
        self.stamp = self.last_measurement = float(stamp)
        self.T = T.copy()

    # ------------------------------------------------------------------ Kalman steps

    def _predict(self, stamp: float, *, pose: bool = True) -> None:
        """Advance the state to ``stamp``; ``pose``: set ``T`` from it (not when a correction follows at once and sets
        it again)."""
        dt = max(float(stamp) - self.stamp, 0.0)
        # a steady frame rate repeats dt (to rounding: stamps k / fps): the matrices are set once (~0.1 ms a frame)
        if (self._dt is None or abs(dt - self._dt) > 1e-9 * max(dt, 1e-3)
                or self._q_set is None or self._q_set.tobytes() != self.q.tobytes()):
            A = np.eye(12)
            A[_POS, _VEL] = dt
            self.kf.transitionMatrix = A
            q2 = self.q ** 2
            Q = np.diag(np.concatenate([q2 * dt ** 4 / 4, q2 * dt ** 2]) + 1e-15)
            Q[_POS, _VEL] = Q[_VEL, _POS] = q2 * dt ** 3 / 2
            self.kf.processNoiseCov = Q
            self._dt, self._q_set = dt, self.q.copy()
        # predict() copies its prediction into statePost and errorCovPost itself (OpenCV's KalmanFilter::predict), so
        # the prediction is the current estimate (dropouts chain) without setting them again from Python
        state = self.kf.predict()
        self.stamp = float(stamp)
        self._reanchor(state, pose=pose)

    def _correct(self, T: np.ndarray, covariance: np.ndarray | None) -> None:
        # (``ndarray.dot``: ``@``'s BLAS call and bits, without the matmul ufunc's or ``np.dot``'s dispatch)
        z = np.concatenate((T[:3, 3], _rotvec(self.anchor.T.dot(T[:3, :3])))).reshape(6, 1)
        if covariance is not None:
            C = np.asarray(covariance, dtype=float)
            R = np.zeros((6, 6))
            R[:3, :3], R[3:, 3:] = C[3:, 3:], C[:3, :3]
            R[:3, 3:], R[3:, :3] = C[3:, :3], C[:3, 3:]
            # rvec errors -> rotation errors about the camera axes (left Jacobian) -> about the anchor's axes
            Ra = np.eye(6)
            rvec = _rotvec(T[:3, :3])
            Ra[3:, 3:] = self.anchor.T @ right_jacobian(rvec).T
            R = Ra @ R @ Ra.T
            self.kf.measurementNoiseCov = R + 1e-15 * np.eye(6)
        else:  # the configured noise: the same matrix every step while ``r`` is unchanged
            if self._R_set is None or self._R_set[0].tobytes() != self.r.tobytes():
                self._R_set = (self.r.copy(), np.diag(self.r ** 2) + 1e-15 * np.eye(6))
            self.kf.measurementNoiseCov = self._R_set[1]
        # correct() starts from statePre and errorCovPre: the re-anchored state (``_reanchor`` changed statePost; a
        # copy, so that correct() does not write into the buffer it reads); errorCovPre is still the prediction's,
        # equal to errorCovPost (``_predict`` always runs first)
        self.kf.statePre = self.kf.statePost.copy()
        self._reanchor(self.kf.correct(z))

    def _reanchor(self, state: np.ndarray, *, pose: bool = True) -> None:
        """Fold the state's rotation into the anchor so that the filtered rotation vector stays near zero
        (``state``: the filter's statePost, as predict() / correct() return it); ``pose``: set ``T`` from it."""
        s = np.array(state, dtype=float)  # (a copy: the filter's own buffers are not written into)
        self.anchor = self.anchor.dot(cv2.Rodrigues(s[3:6, 0])[0])
        s[3:6, 0] = 0.0
        self.kf.statePost = s
        if not pose:
            return
        T = _EYE4.copy()
        T[:3, :3] = self.anchor
        T[:3, 3] = s[:3, 0]
        self.T = T

    def _out(self, status: str, stamp: float) -> FilteredPose:
        since = 0.0 if self.last_measurement is None else max(float(stamp) - self.last_measurement, 0.0)
        velocity = self.kf.statePost[6:, 0].copy() if self.T is not None else np.zeros(6)
        return FilteredPose(None if self.T is None else self.T.copy(), status, since, velocity)


def _rotvec(R: np.ndarray) -> np.ndarray:
    """The rotation vector (3,) of a rotation matrix (``cv2.Rodrigues``: ~10x cheaper per call than scipy's
    ``Rotation``, which cost ~0.4 ms per step in the needle tracker's two filters)."""
    return cv2.Rodrigues(np.ascontiguousarray(R, dtype=np.float64))[0][:, 0]
