"""The edge fit's evaluation written with fewer numpy calls against the forms it replaced (written out here as
oracles): ``_CircleFrame.image`` / ``homogeneous`` (the outline's pinhole image of a batch of pose changes),
``refine.prior_residuals`` (the motion prior's terms, after a caller's data residuals) and ``_lm``'s edge offsets
(a whole fit against ``_least_squares`` on the old offsets) and ``_outline_one`` (its frame on scalars), the same
values (to the bit on the project's build; within the last bits' rounding on another CPU's kernels:
``tests/rounding.py``) on seeded cases built like the fit's (a point and its forward-difference neighbours, the
tube's radius fixed or one a row, the frame's stacks reused across evaluations and rebuilt for other angles)."""

from __future__ import annotations

import math

import numpy as np

from surgapp.vision.circle_pose import CirclePose, cross3, norm3
from surgapp_needle_ar.continuity import Prediction
from surgapp_needle_ar.edges import _FD_STEP_WIDTH, _CircleFrame, _EdgeData, _least_squares, _lm, _outline_one
from surgapp_needle_ar.refine import FD_STEP, prior_residuals, prior_terms
from tests.rounding import assert_rounding_equal

K = np.array([[477.0, 0, 399.5], [0, 477.0, 299.5], [0, 0, 1]])


def _homogeneous_plain(frame: _CircleFrame, X: np.ndarray, R: np.ndarray, rho, angles: np.ndarray,
                       sign: np.ndarray) -> np.ndarray:
    """``_CircleFrame.homogeneous`` as it was: one (B, M) array a term, each coordinate on its own."""
    p = np.einsum("bji,bj->bi", R, np.dot(X[:, :3], frame.W))
    r = frame.radius
    full = (len(X), len(angles))
    c, s = np.cos(angles)[None, :], np.sin(angles)[None, :]
    c, s, rc, rs, sg = (np.ascontiguousarray(np.broadcast_to(v, full)) for v in (c, s, r * c, r * s, sign[None, :]))
    cu, cv, cn = (np.ascontiguousarray(np.broadcast_to(p[:, i:i + 1], full)) for i in range(3))
    pt = c * cv - s * cu
    cc = c * cu + s * cv
    D2 = np.add.reduce(p * p, axis=1, keepdims=True) + 2 * r * cc + r * r - pt * pt
    k2 = rho * rho / D2
    alpha = 1.0 - k2
    beta = k2 * pt
    gamma = sg * rho * np.sqrt(np.maximum(alpha, 0.0) / D2)
    h = np.empty(full + (3,))
    h[..., 0] = alpha * (cu + rc) - beta * s + gamma * c * cn
    h[..., 1] = alpha * (cv + rs) + beta * c + gamma * s * cn
    h[..., 2] = alpha * cn - gamma * (cc + r)
    return h @ np.transpose(frame.KW @ R, (0, 2, 1))


def _prior_plain(C: np.ndarray, N: np.ndarray, terms: tuple) -> np.ndarray:
    """``refine.prior_residuals`` as it was: one division a term, then one concatenation."""
    pc, pn, ray, s_m, s_rad, lateral = terms[:6]
    d = C - pc
    along = d @ ray
    across = (d - along[:, None] * ray)[:, :2] / lateral
    return np.concatenate([along[:, None] / s_m, across / s_m, cross3(pn, N) / s_rad], axis=1)


def _batch(rng: np.random.Generator, pose: CirclePose, free_width: bool) -> np.ndarray:
    """A point near ``pose`` and its forward-difference neighbours, as ``_least_squares`` evaluates them."""
    steps = _FD_STEP_WIDTH if free_width else _FD_STEP_WIDTH[:5]
    x = np.concatenate([pose.center, np.zeros(len(steps) - 3)])
    x = x + rng.normal(size=len(steps)) * 10.0 ** rng.uniform(-7, -2)
    D = np.zeros((len(steps) + 1, len(steps)))
    D.flat[len(steps)::len(steps) + 1] = steps
    return x + D


def test_the_outlines_image_in_stacks_is_the_plain_form():
    rng = np.random.default_rng(19)
    for case in range(300):
        n = rng.normal(size=3) * [0.4, 0.4, 1.0]
        pose = CirclePose(rng.normal(size=3) * [0.01, 0.01, 0.004] + [0, 0, rng.uniform(0.03, 0.12)], n / norm3(n),
                          0.0085)
        frame = _CircleFrame(pose, np.array([1.0, 0.0, 0.0]), K)
        free_width = bool(case % 2)
        for _ in range(2):  # two angle sets a frame: its stacks rebuilt for the second, reused across evaluations
            m = int(rng.integers(5, 41))
            angles = np.sort(rng.uniform(-math.pi, math.pi, m))
            angles, sign = np.tile(angles, 2), np.repeat([1.0, -1.0], m)
            for _ in range(3):
                X = _batch(rng, pose, free_width)
                rho = 0.0005 * np.exp(X[:, 5:6]) if free_width else 0.0005
                R = frame.turn(X)
                want = _homogeneous_plain(frame, X, R, rho, angles, sign)
                assert_rounding_equal(frame.homogeneous(X, R, rho, angles, sign), np.ascontiguousarray(want))
                rows = frame.image(X, R, rho, angles, sign)
                assert all(rows[i].flags.c_contiguous for i in range(3))
                assert np.transpose(rows, (1, 2, 0)).tobytes() == want.tobytes()


def test_the_pixels_of_one_pose_are_the_plain_forms():
    rng = np.random.default_rng(23)
    for _ in range(200):
        n = rng.normal(size=3) * [0.5, 0.5, 1.0]
        pose = CirclePose(np.array([0.0, 0.0, 0.06]) + rng.normal(size=3) * 0.01, n / norm3(n), 0.0085)
        frame = _CircleFrame(pose, np.array([0.0, 1.0, 0.0]), K)
        m = int(rng.integers(5, 60))
        angles, sign = rng.uniform(-math.pi, math.pi, m), np.where(rng.random(m) < 0.5, 1.0, -1.0)
        X = np.append(pose.center, [0.0, 0.0])[None]
        h = _homogeneous_plain(frame, X, frame.turn(X), 0.0005, angles, sign)
        assert_rounding_equal(frame.pixels(X, 0.0005, angles, sign), (h[..., :2] / h[..., 2:3]))


def test_the_priors_terms_after_a_head_are_the_plain_forms():
    rng = np.random.default_rng(29)
    for _ in range(500):
        n = rng.normal(size=3)
        prior = CirclePose(rng.normal(size=3) * 0.01 + [0, 0, 0.06], n / norm3(n), 0.0085)
        n0 = rng.normal(size=3)
        terms = prior_terms(prior, n0 / norm3(n0), 10.0 ** rng.uniform(-4, -2), 10.0 ** rng.uniform(-2, -0.5),
                            float(rng.uniform(0.5, 3.0)))
        B = int(rng.integers(1, 8))
        C = rng.normal(size=(B, 3)) * 0.01 + [0, 0, 0.06]
        N = rng.normal(size=(B, 3))
        N /= np.linalg.norm(N, axis=1, keepdims=True)
        head = rng.normal(size=(B, int(rng.integers(1, 90)))) * 10.0 ** rng.uniform(-3, 3)
        head[0, 0] = 1e3  # (the value an evaluation without an image gets)
        want = _prior_plain(C, N, terms)
        assert_rounding_equal(prior_residuals(C, N, terms), want)
        assert_rounding_equal(prior_residuals(C, N, terms, head=head), np.concatenate([head, want], axis=1))


def _lm_plain(pose: CirclePose, data: _EdgeData, rho: float, ref: np.ndarray, prior, free_width: bool) -> tuple:
    """``edges._lm`` as it was (sigma 0.5 px, lateral 1, 4 iterations, outliers looked for): its offsets from the
    plain outline, each coordinate on its own, and the prior's terms by the plain form."""
    frame = _CircleFrame(pose, ref, K)
    terms = None if prior is None else prior_terms(prior.pose, frame.W[:, 2], prior.sigma_m, prior.sigma_rad, 1.0)
    mx, my = data.m[:, 0], data.m[:, 1]
    Em = np.add.reduce(data.E * data.m, axis=1)

    def residuals(X: np.ndarray) -> np.ndarray:
        R = frame.turn(X)
        h = _homogeneous_plain(frame, X, R, rho * np.exp(X[:, 5:6]) if free_width else rho, data.angles, data.sign)
        r = (Em - (h[..., 0] * mx + h[..., 1] * my) / h[..., 2]) * (1.0 / 0.5)
        if not (min(X[:, 2].tolist()) > 1e-4 and np.isfinite(r).all()):
            r = np.where((X[:, 2:3] > 1e-4) & np.isfinite(r), r, 1e3)
        return r if terms is None else np.concatenate([r, _prior_plain(X[:, :3], frame.normals(R), terms)], axis=1)

    x0 = np.concatenate([pose.center, [0.0, 0.0, 0.0] if free_width else [0.0, 0.0]])
    x, r, keep, _ = _least_squares(residuals, x0, _FD_STEP_WIDTH if free_width else FD_STEP, 4, len(data.E), 0.6)
    return x, r[: len(data.E)] * 0.5, keep


def test_an_edge_fit_is_the_fit_on_the_plain_offsets():
    rng = np.random.default_rng(31)
    for case in range(60):
        n = rng.normal(size=3) * [0.3, 0.3, 1.0]
        n = -n / norm3(n) if n[2] > 0 else n / norm3(n)
        truth = CirclePose(np.array([0.0, 0.0, rng.uniform(0.04, 0.1)]) + rng.normal(size=3) * 0.005, n, 0.0085)
        ref = np.array([1.0, 0.0, 0.0])
        m = int(rng.integers(10, 41))
        angles = np.sort(rng.uniform(0.0, rng.uniform(1.0, 2 * math.pi), m))
        angles, sign = np.tile(angles, 2), np.repeat([1.0, -1.0], m)
        X = np.append(truth.center, [0.0, 0.0])[None]
        E = _CircleFrame(truth, ref, K).pixels(X, 0.0005, angles, sign)[0] + rng.normal(size=(2 * m, 2)) * 0.3
        E[rng.random(2 * m) < 0.05] += 4.0  # (outliers, for the rejection)
        start = CirclePose(truth.center + rng.normal(size=3) * 0.0005, truth.normal, truth.radius)
        data = _EdgeData(E, sign, angles).with_normals(start, 0.0005, ref, K)
        free_width = bool(case % 2)
        prior = None if case % 3 else Prediction(truth, 0.002, math.radians(8.0), 0.1)
        got = _lm(start, data, K, 0.0005, ref, 4, prior, 0.5, 1.0, free_width, reject=True)
        x, r, keep = _lm_plain(start, data, 0.0005, ref, prior, free_width)
        assert_rounding_equal(got[0].center, x[:3])
        assert_rounding_equal(got[1], r)
        assert got[3].tobytes() == keep.tobytes()
        assert got[2] == (0.0005 * math.exp(x[5]) if free_width else 0.0005)


def _outline_one_plain(pose: CirclePose, rho: float, angles: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``edges._outline_one`` as it was: its frame by numpy's operations on the 3-vectors."""
    n0 = np.asarray(pose.normal, dtype=float)
    n0 = n0 / math.sqrt(np.dot(n0, n0))
    u0 = ref - np.dot(ref, n0) * n0
    u0 = u0 / math.sqrt(np.dot(u0, u0))
    W = np.empty((3, 3))
    W[:, 0], W[:, 1], W[:, 2] = u0, cross3(n0, u0), n0
    cu, cv, cn = np.dot(pose.center, W).tolist()
    r = pose.radius
    n = len(angles)
    c, s = np.cos(angles), np.sin(angles)
    pt = c * cv - s * cu
    cc = c * cu + s * cv
    D2 = (cu * cu + cv * cv + cn * cn + r * r) + 2 * r * cc - pt * pt
    k2 = rho * rho / D2
    alpha = 1.0 - k2
    beta = k2 * pt
    g = rho * np.sqrt(np.maximum(alpha, 0.0) / D2)
    base, off = np.empty((3, n)), np.empty((3, n))
    base[0] = alpha * (cu + r * c) - beta * s
    base[1] = alpha * (cv + r * s) + beta * c
    base[2] = alpha * cn
    off[0], off[1], off[2] = c * cn, s * cn, -(cc + r)
    off *= g
    out = np.empty((2 * n, 3))
    out[:n], out[n:] = (base + off).T, (base - off).T
    return np.dot(out, W.T)


def test_one_circles_outline_is_the_plain_form():
    rng = np.random.default_rng(37)
    for _ in range(2000):
        n = rng.normal(size=3) * 10.0 ** rng.uniform(-1, 1)  # (normals of any length, references in the plane or not)
        ref = rng.normal(size=3) if rng.uniform() < 0.5 else np.cross(n, rng.normal(size=3))
        pose = CirclePose(rng.normal(size=3) * 0.01 + [0, 0, rng.uniform(0.03, 0.12)], n, 0.0085)
        angles = rng.uniform(-math.pi, math.pi, int(rng.integers(5, 41)))
        want = _outline_one_plain(pose, 0.0005, angles, ref)
        assert_rounding_equal(_outline_one(pose, 0.0005, angles, ref), want)
