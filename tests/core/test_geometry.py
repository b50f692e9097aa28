"""surgapp.geometry against closed forms, OpenCV as an oracle, and hypothesis properties."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from surgapp import geometry as g
from surgapp.geometry import FrameError

PROPS = settings(derandomize=True, database=None, max_examples=60, deadline=None)


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def random_T(rng):
    return g.make_T(Rotation.random(random_state=rng), rng.normal(size=3))


# hypothesis strategies: a rotation from a quaternion drawn on the sphere, a translation in a 2 m box
quats = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 0.1)
vecs = st.lists(st.floats(-2, 2, allow_nan=False), min_size=3, max_size=3)
poses = st.builds(lambda q, t: g.T_from_quat_t(q, t), quats, vecs)


def test_make_T_and_apply_closed_form():
    T = g.make_T(rot_z(math.pi / 2), [1, 2, 3])
    np.testing.assert_allclose(g.apply(T, [1, 0, 0]), [1, 3, 3], atol=1e-15)
    np.testing.assert_array_equal(g.make_T(), np.eye(4))
    np.testing.assert_allclose(g.make_T(Rotation.from_euler("z", 90, degrees=True))[:3, :3], rot_z(math.pi / 2),
                               atol=1e-15)


def test_invert_matches_general_inverse_and_batches():
    rng = np.random.default_rng(3)
    Ts = np.stack([random_T(rng) for _ in range(5)])
    np.testing.assert_allclose(g.invert(Ts), np.linalg.inv(Ts), atol=1e-12)
    np.testing.assert_allclose(g.invert(Ts[0]), np.linalg.inv(Ts[0]), atol=1e-12)


def test_compose_order():
    A = g.make_T(rot_z(0.3), [1, 0, 0])
    B = g.make_T(None, [0, 2, 0])
    np.testing.assert_allclose(g.compose(A, B), A @ B)
    np.testing.assert_array_equal(g.compose(), np.eye(4))
    # T_a_c = T_a_b T_b_c: a point in c goes to a
    np.testing.assert_allclose(g.apply(g.compose(A, B), [0, 0, 0]), g.apply(A, [0, 2, 0]))


def test_rvec_tvec_round_trip_against_opencv():
    rng = np.random.default_rng(5)
    for _ in range(10):
        rvec, tvec = rng.normal(size=3), rng.normal(size=3)
        T = g.T_from_rvec_tvec(rvec.reshape(3, 1), tvec.reshape(1, 3))
        R_cv, _ = cv2.Rodrigues(rvec)
        np.testing.assert_allclose(T[:3, :3], R_cv, atol=1e-12)
        r2, t2 = g.rvec_tvec_from_T(T)
        R2, _ = cv2.Rodrigues(r2)
        np.testing.assert_allclose(R2, R_cv, atol=1e-12)
        np.testing.assert_allclose(t2, tvec)
        assert r2.shape == (3,) and t2.shape == (3,)


def test_rvec_bad_input():
    with pytest.raises(FrameError, match="3 numbers"):
        g.T_from_rvec_tvec([1, 2], [0, 0, 0])
    with pytest.raises(FrameError, match="NaN"):
        g.T_from_rvec_tvec([np.nan, 0, 0], [0, 0, 0])


def test_many_rvecs_tvecs_at_once_against_opencv():
    """OpenCV's per-view (rvec (3, 1), tvec (3, 1)) lists, as calibrateCamera returns them."""
    rng = np.random.default_rng(6)
    rvecs, tvecs = [rng.normal(size=(3, 1)) for _ in range(7)], [rng.normal(size=(3, 1)) for _ in range(7)]
    T = g.Ts_from_rvecs_tvecs(rvecs, tvecs)
    assert T.shape == (7, 4, 4)
    for Tk, r, t in zip(T, rvecs, tvecs):
        np.testing.assert_allclose(Tk[:3, :3], cv2.Rodrigues(r)[0], atol=1e-12)
        np.testing.assert_allclose(Tk[:3, 3], t.ravel())
        np.testing.assert_array_equal(Tk[3], [0, 0, 0, 1])
    with pytest.raises(FrameError, match="2 rotation vectors but 1 translations"):
        g.Ts_from_rvecs_tvecs(rvecs[:2], tvecs[:1])
    with pytest.raises(FrameError, match="NaN"):
        g.Ts_from_rvecs_tvecs([[np.nan, 0, 0]], [[0, 0, 0]])


def test_rotation_error_closed_form():
    assert g.rotation_error_deg(rot_z(0.0), rot_z(math.radians(37))) == pytest.approx(37, abs=1e-9)
    assert g.rotation_error_deg(np.eye(3), rot_z(math.pi)) == pytest.approx(180, abs=1e-9)
    assert g.rotation_error_deg(np.eye(3), np.eye(3)) == 0.0
    # clipping: a trace that rounds above 3 must not produce NaN
    R = np.eye(3) * (1 + 1e-15)
    assert g.rotation_error_deg(R, R) == 0.0
    # 4x4 inputs and batches
    A = np.stack([g.make_T(rot_z(a)) for a in (0.1, 0.2)])
    np.testing.assert_allclose(g.rotation_error_deg(A, np.eye(4)), np.degrees([0.1, 0.2]), atol=1e-9)


def test_rotation_error_matches_scipy_magnitude():
    rng = np.random.default_rng(11)
    a, b = Rotation.random(20, random_state=rng), Rotation.random(20, random_state=rng)
    expected = np.degrees((a.inv() * b).magnitude())
    np.testing.assert_allclose(g.rotation_error_deg(a.as_matrix(), b.as_matrix()), expected, atol=1e-5)


def test_translation_error():
    assert g.translation_error([0, 0, 0], [3, 4, 0]) == pytest.approx(5)
    assert g.translation_error(g.make_T(t=[1, 1, 1]), g.make_T(t=[1, 1, 2])) == pytest.approx(1)
    with pytest.raises(FrameError):
        g.translation_error([1, 2], [1, 2])


def test_validate_T_errors_name_the_problem():
    ok = g.make_T(rot_z(0.2), [1, 2, 3])
    np.testing.assert_array_equal(g.validate_T(ok), ok)
    with pytest.raises(FrameError, match="4x4"):
        g.validate_T(np.eye(3), "T_cam_tool")
    with pytest.raises(FrameError, match="T_cam_tool contains NaN"):
        bad = ok.copy(); bad[0, 3] = np.nan
        g.validate_T(bad, "T_cam_tool")
    with pytest.raises(FrameError, match="not orthonormal"):
        g.validate_T(np.diag([1000.0, 1000.0, 1000.0, 1.0]))
    with pytest.raises(FrameError, match="reflection"):
        g.validate_T(np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(FrameError, match="bottom row"):
        bad = ok.copy(); bad[3, 0] = 0.5
        g.validate_T(bad)
    with pytest.raises(FrameError, match="numeric"):
        g.validate_T("hello")
    assert issubclass(FrameError, ValueError)
    # float32 round-off is accepted
    g.validate_T(ok.astype(np.float32))


def test_umeyama_recovers_rigid_and_similarity():
    rng = np.random.default_rng(7)
    T = random_T(rng)
    P = rng.uniform(-0.1, 0.1, size=(50, 3))
    Q = g.apply(T, P)
    np.testing.assert_allclose(g.umeyama(P, Q), T, atol=1e-10)
    fit = g.umeyama_fit(P, 2.5 * Q, scale=True)
    assert fit.scale == pytest.approx(2.5)
    np.testing.assert_allclose(fit.R, T[:3, :3], atol=1e-10)
    assert fit.rms < 1e-12
    # noise: the rms equals the residual of the fitted transform
    Qn = Q + rng.normal(scale=1e-3, size=Q.shape)
    fit = g.umeyama_fit(P, Qn)
    resid = Qn - g.apply(fit.T, P)
    assert fit.rms == pytest.approx(np.sqrt(np.mean(np.sum(resid ** 2, axis=1))))
    assert g.rotation_error_deg(fit.R, T[:3, :3]) < 1.0


def test_umeyama_matches_closed_form_svd():
    """Independent oracle: Umeyama's SVD formula written out here."""
    rng = np.random.default_rng(8)
    P = rng.normal(size=(30, 3))
    Q = g.apply(random_T(rng), P) * 1.7 + rng.normal(scale=0.05, size=(30, 3))
    mp, mq = P.mean(0), Q.mean(0)
    U, D, Vt = np.linalg.svd((Q - mq).T @ (P - mp) / len(P))
    S = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    R = U @ S @ Vt
    s = np.trace(np.diag(D) @ S) / np.mean(np.sum((P - mp) ** 2, 1))
    fit = g.umeyama_fit(P, Q, scale=True)
    np.testing.assert_allclose(fit.R, R, atol=1e-9)
    assert fit.scale == pytest.approx(s)
    np.testing.assert_allclose(fit.t, mq - s * R @ mp, atol=1e-9)


def test_umeyama_bad_input():
    with pytest.raises(FrameError, match="at least 3"):
        g.umeyama(np.zeros((2, 3)), np.zeros((2, 3)))
    line = np.outer(np.arange(5.0), [1, 0, 0])
    with pytest.raises(FrameError, match="collinear"):
        g.umeyama(line, line)
    with pytest.raises(FrameError, match="corresponding"):
        g.umeyama(np.zeros((4, 3)), np.zeros((5, 3)))


def test_mean_rotation_closed_form():
    # symmetric spread about a known rotation: the chordal mean is that rotation
    base = Rotation.from_euler("xyz", [0.3, -0.2, 1.0])
    deltas = Rotation.from_rotvec([[0.1, 0, 0], [-0.1, 0, 0], [0, 0.2, 0], [0, -0.2, 0]])
    Rs = (base * deltas).as_matrix()
    np.testing.assert_allclose(g.mean_rotation(Rs), base.as_matrix(), atol=1e-12)
    # two rotations about z: the mean is the half angle
    np.testing.assert_allclose(g.mean_rotation(np.stack([rot_z(0.0), rot_z(0.8)])), rot_z(0.4), atol=1e-12)
    Ts = np.stack([g.make_T(R, [i, 0, 0]) for i, R in enumerate(Rs)])
    M = g.mean_T(Ts)
    np.testing.assert_allclose(M[:3, :3], base.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(M[:3, 3], [1.5, 0, 0])
    with pytest.raises(FrameError):
        g.mean_rotation(np.zeros((0, 3, 3)))


def test_interpolate_closed_form():
    T0 = g.make_T(rot_z(0.0), [0, 0, 0])
    T1 = g.make_T(rot_z(1.0), [2, 0, 0])
    M = g.interpolate(T0, T1, 0.25)
    np.testing.assert_allclose(M, g.make_T(rot_z(0.25), [0.5, 0, 0]), atol=1e-12)
    # shortest arc: from +170 deg to -170 deg passes through 180, not 0
    M = g.interpolate(g.make_T(rot_z(math.radians(170))), g.make_T(rot_z(math.radians(-170))), 0.5)
    assert g.rotation_error_deg(M, rot_z(math.pi)) < 1e-6


def test_slerp_quat_matches_scipy_slerp():
    from scipy.spatial.transform import Slerp
    rng = np.random.default_rng(2)
    r = Rotation.random(2, random_state=rng)
    ts = np.linspace(0, 1, 11)
    ref = Slerp([0, 1], r)(ts).as_matrix()
    q = g.slerp_quat(np.tile(r[0].as_quat(), (11, 1)), np.tile(r[1].as_quat(), (11, 1)), ts)
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), ref, atol=1e-10)
    # nearly identical quaternions fall back to lerp without NaN
    q0 = np.array([0, 0, 0, 1.0]); q1 = Rotation.from_rotvec([1e-12, 0, 0]).as_quat()
    assert np.isfinite(g.slerp_quat(q0, q1, 0.5)).all()


# ------------------------------------------------------------------------------------- properties

@PROPS
@given(poses, poses, poses)
def test_prop_compose_associative_and_rigid(A, B, C):
    np.testing.assert_allclose(g.compose(g.compose(A, B), C), g.compose(A, g.compose(B, C)), atol=1e-9)
    g.validate_T(g.compose(A, B, C))


@PROPS
@given(poses, poses)
def test_prop_inverse(A, B):
    np.testing.assert_allclose(g.compose(A, g.invert(A)), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(g.invert(g.compose(A, B)), g.compose(g.invert(B), g.invert(A)), atol=1e-9)


@PROPS
@given(poses, poses, st.floats(0, 1))
def test_prop_interpolation_endpoints_midpoint_and_geodesic(A, B, a):
    np.testing.assert_allclose(g.interpolate(A, B, 0.0), A, atol=1e-9)
    np.testing.assert_allclose(g.interpolate(A, B, 1.0), B, atol=1e-9)
    M = g.interpolate(A, B, 0.5)
    # midpoint: equal rotation distance to both ends, and the translation midpoint
    total = g.rotation_error_deg(A, B)
    assert g.rotation_error_deg(A, M) == pytest.approx(total / 2, abs=1e-5)
    assert g.rotation_error_deg(M, B) == pytest.approx(total / 2, abs=1e-5)
    np.testing.assert_allclose(M[:3, 3], (A[:3, 3] + B[:3, 3]) / 2, atol=1e-12)
    # along the geodesic the angle from A grows linearly with alpha
    assert g.rotation_error_deg(A, g.interpolate(A, B, a)) == pytest.approx(a * total, abs=1e-4)


@PROPS
@given(poses)
def test_prop_rvec_round_trip(A):
    r, t = g.rvec_tvec_from_T(A)
    np.testing.assert_allclose(g.T_from_rvec_tvec(r, t), A, atol=1e-9)


def test_quat_from_R_all_branches_against_scipy():
    # half turns about each axis and a diagonal exercise every branch of Shepperd's method
    rots = Rotation.from_rotvec(np.pi * np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0] / np.sqrt(2),
                                                  [0, 0, 0], [0.1, 0.2, 0.3]]))
    rots = Rotation.concatenate([rots, Rotation.random(200, random_state=np.random.default_rng(9))])
    for R in rots:
        q = np.array(g.quat_from_R(R.as_matrix()))
        np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), R.as_matrix(), atol=1e-12)
        assert abs(np.linalg.norm(q) - 1) < 1e-14
    np.testing.assert_allclose(g.R_from_quat(rots.as_quat()), rots.as_matrix(), atol=1e-12)


@pytest.mark.parametrize("bad", [np.ones((3, 3)), np.diag([1.0, 1.0, -1.0]), np.full((3, 3), np.nan), 2 * np.eye(3)])
def test_rotation_error_refuses_what_is_not_a_rotation(bad):
    with pytest.raises(FrameError, match="not a rotation|NaN"):
        g.rotation_error_deg(bad, np.eye(3))
    with pytest.raises(FrameError):
        g.rotation_error_deg(np.eye(4), np.stack([np.eye(3), bad]))
