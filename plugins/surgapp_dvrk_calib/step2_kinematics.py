"""Step 2 (paper 004 IV-C): the PSM's real joint axes, its base frame P, g_MpP and an identified DH table.

With a marker Mt on the tooltip (at the adapter's machined offset g_tipMt) the PSM runs joint sweeps while
the tracker watches Mt and the base marker Mp:

* J1 and J2 arcs with the instrument inserted -> least-squares circles -> axes omega_1, omega_2 (centre and
  normal; the normal follows the right-hand rule of increasing q);
* at four insertions, J4/J5 sweeps -> small spheres -> a line through their centres -> omega_3;
* the paper's base frame P from the three axes (rotation: the nominal axis directions onto the measured
  ones; origin: the point closest to the three axes, the RCM), g_MpP by eq. 1.

Beyond the paper, the whole chain is then identified by nonlinear least squares on every sweep sample
(Mt's position and orientation): g_NP and the DH offsets of joints 2-6, the wrist included (its offsets
are what the paper's 3.2 degrees come from), starting from the geometric P and the nominal table.  Joint
1's row stays nominal: it only fixes where P is, so its offsets are the same thing as g_NP.  The
identified table is what the robot then uses for FK and IK.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from surgapp.errors import PluginError
from surgapp.geometry import invert, mean_T
from surgapp.kinematics.dh import DHTable
from surgapp.kinematics.fits import fit_circle_3d, fit_line_3d, fit_sphere
from surgapp.kinematics.fk import dh_arrays, dh_fk_batch

from surgapp_dvrk_calib import frames as F

#: The DH fields identified per joint (1-based).  Joint 1: none (its offsets are g_NP's).  Joint 3's theta
#: and joint 4's d are left out: with alpha_4 = a_4 = 0 the insertion and roll axes coincide, so only
#: theta_3 + theta_4 and d_3 + d_4 are observable; joint 4 carries the theta sum, joint 3 the d sum.
IDENTIFIED: dict[int, tuple[str, ...]] = {2: ("alpha", "a", "theta", "d"), 3: ("alpha", "a", "d"), 4: ("theta",),
                                          5: ("alpha", "a", "theta", "d"), 6: ("alpha", "a", "theta", "d")}
#: Rotation residual weight (m per rad): the tracker's position noise over its orientation noise.
ROTATION_WEIGHT = 0.05
#: Weight of the (tiny) prior pulling each offset to 0: settles directions the sweeps do not excite.
PRIOR_WEIGHT = 0.01


@dataclass(frozen=True)
class Stop:
    """One commanded joint vector of a sweep (the robot's 7 joints: 6 DH + jaw)."""

    sweep: str  # "J1", "J2", "sphere_0".., "J6", "random"
    q: np.ndarray


@dataclass(frozen=True)
class SweepSample:
    sweep: str
    q: np.ndarray  # the joints the robot reported (6 DH joints)
    T_N_Mt: np.ndarray
    T_N_Mp: np.ndarray | None


@dataclass(frozen=True)
class Axis:
    point: np.ndarray  # in N
    direction: np.ndarray  # unit, in N
    fit_rms_mm: float
    kind: str  # "circle" | "line"

    def as_dict(self) -> dict:
        return {"point_m": self.point.tolist(), "direction": self.direction.tolist(),
                "fit_rms_mm": self.fit_rms_mm, "kind": self.kind}


@dataclass(frozen=True)
class Step2Result:
    T_N_P: np.ndarray  # identified (least squares)
    T_N_P_geometric: np.ndarray  # the paper's, from the fitted axes
    T_N_Mp: np.ndarray  # mean of the base marker's readings during the sweeps
    T_Mp_P: np.ndarray
    table: DHTable  # identified
    offsets: dict[int, dict[str, float]]  # identified - nominal
    axes: dict[str, Axis]
    axis_angles_deg: dict[str, float]  # between the fitted axes (ideal 90)
    axis_distances_mm: dict[str, float]  # between the fitted axes (ideal 0)
    residual_position_mm: float  # RMS over the samples, identified model
    residual_rotation_deg: float
    nominal_residual_position_mm: float  # the same with the geometric P and the nominal table
    samples: int
    dropped: dict = field(default_factory=dict)

    def summary(self) -> dict:
        return {"samples": self.samples, "dropped": dict(self.dropped),
                "residual_position_mm": self.residual_position_mm,
                "residual_rotation_deg": self.residual_rotation_deg,
                "nominal_residual_position_mm": self.nominal_residual_position_mm,
                "axes": {k: a.as_dict() for k, a in self.axes.items()},
                "axis_angles_deg": self.axis_angles_deg, "axis_distances_mm": self.axis_distances_mm}


# --- the sweep plan -------------------------------------------------------------------------------------

def plan_sweeps(limits: np.ndarray, *, insertion: float = 0.15, insertions: tuple[float, ...] = (0.08, 0.12, 0.16, 0.20),
                arc_points: int = 25, wrist_grid: int = 5, random_poses: int = 30, margin: float = 0.9,
                seed: int = 0) -> list[Stop]:
    """The sweeps, clipped to ``margin`` x the joint limits (7 joints: 6 DH + jaw; the jaw stays closed).

    J1 and J2 arcs at ``insertion`` (at q3 = 0 the tip sits near the RCM and the arc has no radius), J4 x J5
    grids at each of ``insertions`` (the spheres), a J6 sweep for the wrist yaw and ``random_poses`` seeded
    random poses that excite the joints together (beyond the paper: they tie the sweeps' axes together).
    """
    lim = np.asarray(limits, float)
    mid = (lim[:, 0] + lim[:, 1]) / 2
    lo, hi = mid + margin * (lim[:, 0] - mid), mid + margin * (lim[:, 1] - mid)
    rad = math.radians

    def q(**joints: float) -> np.ndarray:
        v = np.zeros(len(lim))
        for k, val in joints.items():
            v[int(k[1:]) - 1] = val
        return np.clip(v, lo, hi)

    stops = [Stop("J1", q(j1=a, j3=insertion)) for a in np.linspace(max(lo[0], -rad(70)), min(hi[0], rad(70)), arc_points)]
    stops += [Stop("J2", q(j2=a, j3=insertion)) for a in np.linspace(max(lo[1], -rad(45)), min(hi[1], rad(45)), arc_points)]
    for k, ins in enumerate(insertions):
        for roll in np.linspace(max(lo[3], -rad(90)), min(hi[3], rad(90)), wrist_grid):
            for pitch in np.linspace(max(lo[4], -rad(60)), min(hi[4], rad(60)), wrist_grid):
                stops.append(Stop(f"sphere_{k}", q(j3=ins, j4=roll, j5=pitch)))
    stops += [Stop("J6", q(j3=insertion, j6=a)) for a in np.linspace(max(lo[5], -rad(60)), min(hi[5], rad(60)), arc_points)]
    rng = np.random.default_rng(seed)
    for _ in range(random_poses):
        v = rng.uniform(lo, hi)
        v[2] = rng.uniform(max(lo[2], 0.06), min(hi[2], 0.22))
        if len(v) > 6:
            v[6:] = 0.0
        stops.append(Stop("random", v))
    return stops


def collect(ctx: Any, stops: list[Stop], *, robot_role: str = "psm", tracker_role: str = "tracker",
            frames_per_stop: int = 1, max_drop_fraction: float = 0.3, speed: float = 0.5,
            confirm: Any = None) -> tuple[list[SweepSample], dict]:
    """Move through the stops; at each, read the tracker ``frames_per_stop`` times and keep Mt (and Mp).

    A reading without Mt is dropped and counted per sweep; when a sweep loses more than
    ``max_drop_fraction`` of its readings it stops with a PluginError naming the sweep and the reason.
    ``confirm`` (``confirm.SweepRequest -> bool``, None: nothing to ask) is asked before each sweep moves;
    a refusal stops the run there.
    """
    robot, tracker = ctx.device(robot_role), ctx.device(tracker_role)
    out: list[SweepSample] = []
    dropped: dict[str, int] = {}
    per_sweep: dict[str, int] = {}
    for s in stops:
        per_sweep[s.sweep] = per_sweep.get(s.sweep, 0) + frames_per_stop
    ctx.progress.total(len(stops))
    for i, stop in enumerate(stops):
        ctx.check_cancelled()
        if confirm is not None and (i == 0 or stops[i - 1].sweep != stop.sweep):
            ask_before_moving(robot, stop.sweep, [s.q for s in _run_of(stops, i)], confirm)
        robot.move_joints(stop.q, speed=speed)
        q = np.asarray(robot.joint_positions(), float)[:6]
        for _ in range(frames_per_stop):
            sample = tracker.read()
            mt, mp = sample.tools.get(F.MT), sample.tools.get(F.MP)
            if mt is None or not mt.visible:
                key = f"{stop.sweep}: Mt not visible"
                dropped[key] = dropped.get(key, 0) + 1
                lost = sum(v for k, v in dropped.items() if k.startswith(f"{stop.sweep}:"))
                if lost > max_drop_fraction * per_sweep[stop.sweep]:
                    raise PluginError(f"step 2: sweep {stop.sweep} lost the tooltip marker Mt in {lost} of its "
                                      f"{per_sweep[stop.sweep]} readings (more than {max_drop_fraction:.0%}); "
                                      f"turn the tracker or the marker so Mt stays in view over the whole sweep")
                continue
            out.append(SweepSample(stop.sweep, q, np.asarray(mt.T_tracker_tool, float),
                                   np.asarray(mp.T_tracker_tool, float) if mp is not None and mp.visible else None))
        ctx.progress.advance()
    return out, dropped


def _run_of(stops: list[Stop], i: int) -> list[Stop]:
    """The consecutive stops of the sweep starting at ``i``."""
    j = i
    while j < len(stops) and stops[j].sweep == stops[i].sweep:
        j += 1
    return stops[i:j]


def ask_before_moving(robot: Any, name: str, qs: list, confirm: Any) -> None:
    """Show the motion (each moving joint's range from the arm's joints now) and stop unless confirmed."""
    from surgapp_dvrk_calib.confirm import sweep_request

    kinds = list(getattr(getattr(robot, "guard", None), "kinds", ["revolute"] * len(robot.joint_names)))
    request = sweep_request(name, qs, robot.joint_positions(), list(robot.joint_names), kinds)
    if not confirm(request):
        raise PluginError(f"step 2: {request.describe()} was not confirmed by the operator; the arm did not "
                          f"move for it (run again and confirm, or leave step 2 to a saved params.calibration_file)")


# --- identification -----------------------------------------------------------------------------------

def identify(samples: list[SweepSample], nominal: DHTable, T_tip_Mt: np.ndarray, *,
             dropped: dict | None = None) -> Step2Result:
    """The geometric axes and P (the paper), then the least-squares chain (g_NP + DH offsets)."""
    _check_enough(samples)
    axes = fitted_axes(samples)
    T_N_P0 = base_from_axes(axes, nominal)
    mp = [s.T_N_Mp for s in samples if s.T_N_Mp is not None]
    if not mp:
        raise PluginError("step 2: the base marker Mp was never visible during the sweeps; g_MpP needs it: turn "
                          "the tracker so it sees the marker on the PSM base")
    T_N_Mp = mean_T(mp)
    Q = np.array([s.q[:6] for s in samples])
    M = np.array([s.T_N_Mt for s in samples])
    T_N_P, offsets, table = chain_least_squares(Q, M, nominal, T_tip_Mt, T_N_P0)
    pos, rot = _residuals(T_N_P, table, Q, M, T_tip_Mt)
    pos0, _ = _residuals(T_N_P0, nominal, Q, M, T_tip_Mt)
    names = list(axes)
    angles, dists = {}, {}
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            a, b = axes[names[i]], axes[names[j]]
            key = f"{names[i]}-{names[j]}"
            angles[key] = math.degrees(math.acos(min(1.0, abs(float(a.direction @ b.direction)))))
            dists[key] = 1000 * _line_distance(a, b)
    return Step2Result(
        T_N_P=T_N_P, T_N_P_geometric=T_N_P0, T_N_Mp=T_N_Mp, T_Mp_P=invert(T_N_Mp) @ T_N_P, table=table,
        offsets=offsets, axes=axes, axis_angles_deg=angles, axis_distances_mm=dists,
        residual_position_mm=1000 * _rms(pos), residual_rotation_deg=math.degrees(_rms(rot)),
        nominal_residual_position_mm=1000 * _rms(pos0), samples=len(samples), dropped=dict(dropped or {}))


def _check_enough(samples: list[SweepSample]) -> None:
    counts: dict[str, int] = {}
    for s in samples:
        counts[s.sweep] = counts.get(s.sweep, 0) + 1
    need = {"J1": (5, "a J1 arc"), "J2": (5, "a J2 arc")}
    for sweep, (n, what) in need.items():
        if counts.get(sweep, 0) < n:
            raise PluginError(f"step 2: {counts.get(sweep, 0)} usable samples of sweep {sweep}, at least {n} needed: "
                              f"add {what} with the instrument inserted, in view of the tracker")
    spheres = [k for k, v in counts.items() if k.startswith("sphere_") and v >= 6]
    if len(spheres) < 2:
        raise PluginError(f"step 2: {len(spheres)} wrist spheres with >= 6 usable samples, at least 2 needed (the paper "
                          f"uses 4): add J4/J5 sweeps at more insertions, in view of the tracker")


def fitted_axes(samples: list[SweepSample]) -> dict[str, Axis]:
    """omega_1, omega_2 (circles) and omega_3 (the line through the wrist spheres' centres), in N."""
    def positions(sweep: str) -> tuple[np.ndarray, np.ndarray]:
        picked = [s for s in samples if s.sweep == sweep]
        return np.array([s.q for s in picked]), np.array([s.T_N_Mt[:3, 3] for s in picked])

    out = {}
    for k, name in ((0, "J1"), (1, "J2")):
        Q, P = positions(name)
        order = np.argsort(Q[:, k])
        c = fit_circle_3d(P[order], ordered=True)
        out[f"omega_{k + 1}"] = Axis(c.centre, c.normal, 1000 * c.rms, "circle")
    centres, insertion = [], []
    for sweep in sorted({s.sweep for s in samples if s.sweep.startswith("sphere_")}):
        Q, P = positions(sweep)
        if len(P) >= 6:
            centres.append(fit_sphere(P).centre)
            insertion.append(float(np.median(Q[:, 2])))
    order = np.argsort(insertion)
    line = fit_line_3d(np.array(centres)[order], ordered=True)
    out["omega_3"] = Axis(line.point, line.direction, 1000 * line.rms, "line")
    return out


def nominal_axes(table: DHTable) -> list[tuple[np.ndarray, np.ndarray]]:
    """(point, direction) in P of joints 1, 2 (rotation axes) and 3 (insertion direction) at q = 0."""
    frames = table.frames(np.zeros(table.n))
    return [(frames[i][:3, 3], frames[i][:3, 2]) for i in range(3)]


def base_from_axes(axes: dict[str, Axis], nominal: DHTable) -> np.ndarray:
    """g_NP: the rotation taking the nominal axis directions onto the fitted ones (least squares), the
    origin at the point closest to the three fitted axes (the RCM, where the nominal axes meet)."""
    nom = nominal_axes(nominal)
    meas = [axes["omega_1"], axes["omega_2"], axes["omega_3"]]
    R = Rotation.align_vectors(np.array([a.direction for a in meas]), np.array([d for _, d in nom]))[0].as_matrix()
    # least-squares point closest to three lines: sum (I - d d^T) (x - p) = 0
    A, b = np.zeros((3, 3)), np.zeros(3)
    for a in meas:
        Pm = np.eye(3) - np.outer(a.direction, a.direction)
        A += Pm
        b += Pm @ a.point
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.linalg.solve(A, b)
    return T


def chain_least_squares(Q: np.ndarray, M: np.ndarray, nominal: DHTable, T_tip_Mt: np.ndarray,
                        T_N_P0: np.ndarray) -> tuple[np.ndarray, dict[int, dict[str, float]], DHTable]:
    """g_NP and the IDENTIFIED DH offsets minimising Mt's pose residuals over all samples."""
    alpha0, a0, theta0, d0, prismatic = dh_arrays(nominal)
    base = {"alpha": alpha0, "a": a0, "theta": theta0, "d": d0}
    slots = [(j, f) for j, fields in IDENTIFIED.items() for f in fields]
    T_last = nominal.T_last_tip @ T_tip_Mt
    M_inv_R = np.transpose(M[:, :3, :3], (0, 2, 1))

    def unpack(x: np.ndarray) -> tuple[np.ndarray, dict]:
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix() @ T_N_P0[:3, :3]
        T[:3, 3] = T_N_P0[:3, 3] + x[3:6]
        par = {k: v.copy() for k, v in base.items()}
        for (j, f), v in zip(slots, x[6:]):
            par[f][j - 1] += v
        return T, par

    def fun(x: np.ndarray) -> np.ndarray:
        T, par = unpack(x)
        G = T @ dh_fk_batch(par["alpha"], par["a"], par["theta"], par["d"], prismatic, Q, T_last)
        dp = G[:, :3, 3] - M[:, :3, 3]
        E = M_inv_R @ G[:, :3, :3]  # small rotations: the axis-angle vector is the antisymmetric part
        dR = 0.5 * np.stack([E[:, 2, 1] - E[:, 1, 2], E[:, 0, 2] - E[:, 2, 0], E[:, 1, 0] - E[:, 0, 1]], axis=1)
        return np.concatenate([dp.ravel(), ROTATION_WEIGHT * dR.ravel(), PRIOR_WEIGHT * x[6:]])

    res = least_squares(fun, np.zeros(6 + len(slots)), x_scale=np.full(6 + len(slots), 1e-3), method="lm")
    T_N_P, _ = unpack(res.x)
    offsets: dict[int, dict[str, float]] = {}
    for (j, f), v in zip(slots, res.x[6:]):
        offsets.setdefault(j, {})[f] = float(v)
    return T_N_P, offsets, nominal.with_offsets(offsets)


def _residuals(T_N_P: np.ndarray, table: DHTable, Q: np.ndarray, M: np.ndarray,
               T_tip_Mt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    G = T_N_P @ dh_fk_batch(*dh_arrays(table), Q, table.T_last_tip @ T_tip_Mt)
    dp = np.linalg.norm(G[:, :3, 3] - M[:, :3, 3], axis=1)
    dR = Rotation.from_matrix(np.transpose(M[:, :3, :3], (0, 2, 1)) @ G[:, :3, :3]).magnitude()
    return dp, dR


def _rms(v: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(v)))) if len(v) else float("nan")


def _line_distance(a: Axis, b: Axis) -> float:
    n = np.cross(a.direction, b.direction)
    if np.linalg.norm(n) < 1e-9:
        d = b.point - a.point
        return float(np.linalg.norm(d - (d @ a.direction) * a.direction))
    return float(abs((b.point - a.point) @ n) / np.linalg.norm(n))
