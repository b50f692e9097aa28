"""refine()'s hand-written Levenberg-Marquardt loop against scipy's least_squares (the oracle) minimising the
same residuals, written here independently from the core's single-circle conic and Sampson distances: on
random noisy arcs (several seeds, whole and cut, with and without a motion prior) both must reach the same
circle from the same start."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from surgapp.vision.circle_pose import CirclePose, circle_conic, conic_distances, normal_angle, plane_basis
from surgapp_needle_ar.refine import refine

K = np.array([[477.0, 0, 399.5], [0, 477.0, 299.5], [0, 0, 1]])
RADIUS = 0.0085
SIGMA_PX, SIGMA_M, SIGMA_RAD = 0.3, 0.002, math.radians(8.0)


def _case(seed: int):
    """A random circle 4-9 cm away, tilted up to 60 deg; an arc of 90-270 deg with 0.3 px noise; a start
    ~1 mm / ~4 deg off the truth; a prior ~1 mm / ~3 deg off it."""
    rng = np.random.default_rng(seed)
    centre = np.array([rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), rng.uniform(0.04, 0.09)])
    axis = np.array([*rng.normal(size=2), 0.0])
    normal = Rotation.from_rotvec(math.radians(rng.uniform(0, 60)) * axis / np.linalg.norm(axis)).apply([0, 0, -1.0])
    truth = CirclePose(centre, normal, RADIUS)
    start_deg = rng.uniform(0, 360)
    angles = np.radians(np.linspace(start_deg, start_deg + rng.uniform(90, 270), 40))
    P = truth.points(angles)
    px = P @ K.T
    px = px[:, :2] / px[:, 2:] + rng.normal(scale=SIGMA_PX, size=(len(P), 2))

    def near(pose_mm: float, deg: float) -> CirclePose:
        turn = Rotation.from_rotvec(math.radians(deg) * _unit(np.cross(normal, rng.normal(size=3))))
        return CirclePose(centre + pose_mm * 1e-3 * _unit(rng.normal(size=3)), turn.apply(normal), RADIUS)

    return truth, px, near(1.0, 4.0), near(1.0, 3.0)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _oracle(start: CirclePose, px: np.ndarray, prior: CirclePose | None, lateral: float):
    """scipy least_squares on refine's documented objective, parametrised the same way (centre, and the
    start normal turned by a rotation vector in its plane)."""
    n0 = _unit(start.normal)
    u0, v0 = plane_basis(n0)

    def unpack(x):
        return CirclePose(x[:3], Rotation.from_rotvec(x[3] * u0 + x[4] * v0).apply(n0), RADIUS)

    def fun(x):
        pose = unpack(x)
        r = conic_distances(circle_conic(pose, K), px) / SIGMA_PX
        if prior is None:
            return r
        pn = prior.normal if prior.normal @ n0 >= 0 else -prior.normal
        ray = _unit(prior.center)
        d = pose.center - prior.center
        along = d @ ray
        across = (d - along * ray)[:2] / lateral
        ang = np.cross(pn, pose.normal)
        return np.concatenate([r, [along / SIGMA_M], across / SIGMA_M, ang / SIGMA_RAD])

    x0 = np.concatenate([start.center, [0.0, 0.0]])
    sol = least_squares(fun, x0, method="lm", x_scale=[1e-3, 1e-3, 1e-3, 1e-2, 1e-2],
                        xtol=1e-14, ftol=1e-14, gtol=1e-14)
    assert sol.success
    return unpack(sol.x), float(sol.fun @ sol.fun), fun


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("with_prior", [False, True])
def test_refine_reaches_least_squares_minimum(seed, with_prior):
    truth, px, start, prior = _case(seed)
    prior = prior if with_prior else None
    lateral = 10.0 if with_prior and seed % 2 else 1.0
    want, want_cost, fun = _oracle(start, px, prior, lateral)
    got = refine(start, px, K, prior=prior, sigma_px=SIGMA_PX, sigma_m=SIGMA_M, sigma_rad=SIGMA_RAD,
                 lateral=lateral)
    # the oracle's objective at refine's answer (its normal expressed in the same parametrisation)
    n0 = _unit(start.normal)
    u0, v0 = plane_basis(n0)
    n = got.normal if got.normal @ n0 >= 0 else -got.normal
    rv = Rotation.align_vectors([n], [n0])[0].as_rotvec()
    got_cost = float(np.sum(fun(np.concatenate([got.center, [rv @ u0, rv @ v0]])) ** 2))
    start_cost = float(np.sum(fun(np.concatenate([start.center, [0.0, 0.0]])) ** 2))
    assert start_cost > 2 * want_cost  # the start is worth refining: a loop that stops early fails
    # measured (8 seeds x prior): cost within 1e-7 relative; centres within 2e-3 mm and normals 2e-3 deg
    # (most within 2e-4; the worst are cut arcs without a prior, along their flat depth-tilt direction)
    assert got_cost <= want_cost * (1 + 1e-6)
    assert np.linalg.norm(got.center - want.center) * 1e3 < 5e-3
    assert math.degrees(normal_angle(got.normal, want.normal)) < 5e-3


def test_batched_conics_and_distances_match_one_circle_at_a_time():
    """circle_conics / conic_distances on a batch (refine's Jacobian columns) give each circle's own conic
    (written out in the test) and distances, also for normals near the x axis (where the in-plane basis switches reference)."""
    from surgapp.vision.circle_pose import circle_conics
    rng = np.random.default_rng(11)
    normals = np.array([_unit(v) for v in rng.normal(size=(6, 3))] + [_unit([0.95, 0.1, -0.3])])
    centres = np.column_stack([rng.uniform(-0.01, 0.01, (7, 2)), rng.uniform(0.04, 0.09, 7)])
    px = rng.uniform(0, 800, (25, 2))
    batch = circle_conics(centres, normals, RADIUS, K)
    dists = conic_distances(batch, px)
    assert batch.shape == (7, 3, 3) and dists.shape == (7, 25)
    for c, n, C, d in zip(centres, normals, batch, dists):
        # the conic written out here: H^-T diag(1, 1, -1) H^-1, H = K [r u, r v, c] (any in-plane basis u, v)
        u, v = plane_basis(n)
        Hi = np.linalg.inv(K @ np.column_stack([RADIUS * u, RADIUS * v, c]))
        one = Hi.T @ np.diag([1.0, 1.0, -1.0]) @ Hi
        np.testing.assert_allclose(C, one, rtol=1e-9, atol=1e-12 * np.abs(one).max())
        np.testing.assert_allclose(d, conic_distances(one, px), rtol=1e-9, atol=1e-9)
    # a point on each circle is on its conic (closed form)
    on = np.array([CirclePose(c, n, RADIUS).points(np.array([0.7]))[0] for c, n in zip(centres, normals)]) @ K.T
    on = on[:, :2] / on[:, 2:]
    assert np.all(np.abs([conic_distances(C, p[None])[0] for C, p in zip(batch, on)]) < 1e-6)
