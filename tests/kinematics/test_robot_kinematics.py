"""Robot kinematics against independent ground truth: the dVRK PSM model written out here from
dvrk.md, closed-form RCM geometry, pybullet's own link states, and IK round trips."""

from __future__ import annotations

import math
import re

import numpy as np
import pybullet as p
import pytest
from scipy.spatial.transform import Rotation

from surgapp.errors import MotionRefused
from surgapp.kinematics.dh import PAPER_004_OFFSETS, psm_nominal_table, psm_true_offsets, psm_urdf
from surgapp.kinematics.panda import PandaKinematics
from surgapp.kinematics.psm import PsmKinematics

# --- an independent dVRK PSM model (dvrk.md table, modified DH as four elementary motions) -----------

DVRK_PSM = [  # alpha, a, theta offset, d offset, kind
    (math.pi / 2, 0.0, math.pi / 2, 0.0, "R"),
    (-math.pi / 2, 0.0, -math.pi / 2, 0.0, "R"),
    (math.pi / 2, 0.0, 0.0, -0.4318, "P"),
    (0.0, 0.0, 0.0, 0.4162, "R"),
    (-math.pi / 2, 0.0, -math.pi / 2, 0.0, "R"),
    (-math.pi / 2, 0.0091, -math.pi / 2, 0.0, "R"),
]
DVRK_TIP = np.array([[0, -1, 0], [0, 0, 1], [-1, 0, 0]], dtype=float)


def _rot(axis: str, angle: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler(axis, angle).as_matrix()
    return T


def _trans(axis: int, dist: float) -> np.ndarray:
    T = np.eye(4)
    T[axis, 3] = dist
    return T


def dvrk_frames(q) -> list[np.ndarray]:
    """T_base_i for the six joints and the tip: Rx(alpha) Tx(a) Rz(theta) Tz(d) per joint."""
    T, out = np.eye(4), []
    for (alpha, a, theta, d, kind), qi in zip(DVRK_PSM, q):
        theta, d = (theta + qi, d) if kind == "R" else (theta, d + qi)
        T = T @ _rot("x", alpha) @ _trans(0, a) @ _rot("z", theta) @ _trans(2, d)
        out.append(T)
    tip = np.eye(4)
    tip[:3, :3] = DVRK_TIP
    out.append(T @ tip)
    return out


def random_psm_q(rng, n):
    lim = psm_nominal_table().limits
    return rng.uniform(lim[:, 0], lim[:, 1], size=(n, 6))


def pose_err(T, T_ref):
    return (float(np.linalg.norm(T[:3, 3] - T_ref[:3, 3])),
            float(np.degrees(Rotation.from_matrix(T_ref[:3, :3].T @ T[:3, :3]).magnitude())))


# --- PSM: nominal model ------------------------------------------------------------------------------

def test_psm_nominal_frames_match_the_dvrk_model():
    table = psm_nominal_table()
    for q in random_psm_q(np.random.default_rng(11), 200):
        for mine, ref in zip(table.frames(q), dvrk_frames(q)):
            np.testing.assert_allclose(mine, ref, atol=1e-12)


def test_psm_tip_follows_the_rcm_closed_form():
    """With the wrist straight the tip lies on the shaft line through the RCM, at
    q3 - l_RCC + tool length + pitch-to-yaw along u = (sin q1 cos q2, -sin q2, -cos q1 cos q2),
    whatever the roll."""
    kin = PsmKinematics()
    rng = np.random.default_rng(3)
    for q in random_psm_q(rng, 100):
        q[4:] = 0.0
        q1, q2, q3 = q[:3]
        u = np.array([math.sin(q1) * math.cos(q2), -math.sin(q2), -math.cos(q1) * math.cos(q2)])
        expected = (q3 - 0.4318 + 0.4162 + 0.0091) * u
        np.testing.assert_allclose(kin.fk(q)[:3, 3], expected, atol=1e-12)


def test_psm_remote_centre_stays_on_the_shaft():
    """The shaft (frames 3 and 4) always passes through the base origin: the RCM does not move."""
    table = psm_nominal_table()
    for q in random_psm_q(np.random.default_rng(5), 100):
        F = table.frames(q)
        a, b = F[2][:3, 3], F[3][:3, 3]
        direction = (b - a) / np.linalg.norm(b - a)
        dist = np.linalg.norm(np.cross(direction, -a))  # distance of the origin from the shaft line
        assert dist < 1e-12


# --- PSM: true vs nominal ------------------------------------------------------------------------------

def test_true_table_carries_exactly_the_configured_offsets():
    nominal = psm_nominal_table()
    offsets = psm_true_offsets("paper", seed=7)
    true = nominal.with_offsets(offsets)
    diff = true.offsets_from(nominal)
    for j in (2, 3):
        for field, value in PAPER_004_OFFSETS[j].items():
            assert diff[j][field] == pytest.approx(value, abs=1e-15)
    assert set(diff) == {2, 3, 4, 5, 6}
    for seed in range(20):  # every seed: wrist offsets of the advertised size (0.03 rad, alpha 0.01 rad)
        wrist = psm_true_offsets("paper", seed=seed)
        for j in (4, 5, 6):
            assert 0.015 <= abs(wrist[j]["theta"]) <= 0.045, (seed, j)
            assert j == 4 or 0.005 <= abs(wrist[j]["alpha"]) <= 0.015, (seed, j)
    # seeded: the same seed gives the same table, another seed another wrist
    assert psm_true_offsets("paper", seed=7) == offsets
    assert psm_true_offsets("paper", seed=8)[4] != offsets[4]
    assert psm_true_offsets("none") == {}
    scaled = psm_true_offsets("paper", seed=7, scale=2.0)
    assert scaled[2]["a"] == pytest.approx(2 * PAPER_004_OFFSETS[2]["a"])


def test_an_insertion_offset_shifts_the_tip_along_the_shaft_by_that_amount():
    nominal = psm_nominal_table()
    true = nominal.with_offsets({3: {"d": -0.00741}})
    kin = PsmKinematics(nominal, true)
    for q in random_psm_q(np.random.default_rng(2), 50):
        shaft = nominal.frames(q)[2][:3, 2]  # z of frame 3 = the insertion axis
        delta = kin.fk(q, "true")[:3, 3] - kin.fk(q, "nominal")[:3, 3]
        np.testing.assert_allclose(delta, -0.00741 * shaft, atol=1e-12)


def test_paper_offsets_give_millimetre_scale_tip_errors():
    """dvrk.md's simulation of paper 004 saw 14 mm RMS tip error with the nominal DH table over the
    inserted workspace; the paper's offsets placed in our table must give that, not merely "some mm"."""
    nominal = psm_nominal_table()
    kin = PsmKinematics(nominal, nominal.with_offsets(psm_true_offsets("paper", seed=0)))
    q = random_psm_q(np.random.default_rng(0), 200)
    q[:, 2] = np.random.default_rng(1).uniform(0.08, 0.22, size=200)
    errs = [np.linalg.norm(kin.fk(x, "true")[:3, 3] - kin.fk(x, "nominal")[:3, 3]) for x in q]
    assert 0.011 < float(np.sqrt(np.mean(np.square(errs)))) < 0.018


# --- pybullet agrees with our FK -------------------------------------------------------------------

def _link_states(client, body, q_by_joint_index):
    for i, v in q_by_joint_index.items():
        p.resetJointState(body, i, v, physicsClientId=client)
    out = {}
    for i in range(p.getNumJoints(body, physicsClientId=client)):
        name = p.getJointInfo(body, i, physicsClientId=client)[12].decode()
        s = p.getLinkState(body, i, computeForwardKinematics=True, physicsClientId=client)
        T = np.eye(4)
        T[:3, :3] = np.array(p.getMatrixFromQuaternion(s[5])).reshape(3, 3)
        T[:3, 3] = s[4]
        out[name] = T
    return out


@pytest.fixture(scope="module")
def shared_client():
    # one client for the module, never disconnected: recycled client ids upset the SimWorld's EGL pool
    return p.connect(p.DIRECT)


@pytest.fixture
def client(shared_client):
    p.resetSimulation(physicsClientId=shared_client)
    return shared_client


@pytest.mark.parametrize("model", ["nominal", "true"])
def test_psm_urdf_link_states_match_dh_fk(client, tmp_path, model):
    nominal = psm_nominal_table()
    kin = PsmKinematics(nominal, nominal.with_offsets(psm_true_offsets("random", seed=4)))
    text, links, joints = psm_urdf(kin.table(model), "psm_")
    path = tmp_path / "psm.urdf"
    path.write_text(text)
    T_world_base = np.eye(4)
    T_world_base[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 0.9]).as_matrix()
    T_world_base[:3, 3] = [0.4, -0.1, 0.6]
    pos = T_world_base[:3, 3].tolist()
    quat = Rotation.from_matrix(T_world_base[:3, :3]).as_quat().tolist()
    body = p.loadURDF(str(path), pos, quat, useFixedBase=True, physicsClientId=client)
    index = {p.getJointInfo(body, i, physicsClientId=client)[1].decode(): i
             for i in range(p.getNumJoints(body, physicsClientId=client))}
    rng = np.random.default_rng(9)
    for q in random_psm_q(rng, 30):
        jaw = rng.uniform(0.0, 1.0)
        values = {index[f"psm_{n}_joint"]: v for n, v in zip(nominal.names, q)}
        values[index["psm_jaw_left_joint"]] = values[index["psm_jaw_right_joint"]] = jaw / 2
        states = _link_states(client, body, values)
        mine = kin.frames(np.append(q, jaw), model)
        for link, T in mine.items():
            np.testing.assert_allclose(states[f"psm_{link}"], T_world_base @ T, atol=1e-6, err_msg=link)


def test_panda_fk_matches_pybullet_link_states(client):
    kin = PandaKinematics()
    body = p.loadURDF(str(kin.urdf_path), useFixedBase=True, physicsClientId=client)
    index = {p.getJointInfo(body, i, physicsClientId=client)[1].decode(): i
             for i in range(p.getNumJoints(body, physicsClientId=client))}
    rng = np.random.default_rng(21)
    try:
        for _ in range(40):
            q = rng.uniform(kin.limits[:, 0], kin.limits[:, 1])
            values = {index[n]: v for n, v in kin.joint_map(q).items()}
            states = _link_states(client, body, values)
            mine = kin.fk(q)
            assert set(states) <= set(mine)
            for link, T in states.items():
                np.testing.assert_allclose(mine[link], T, atol=1e-6, err_msg=link)
    finally:
        kin.close()


# --- IK round trips and refusals -----------------------------------------------------------------------

@pytest.mark.parametrize("model", ["nominal", "true"])
def test_psm_ik_round_trip(model):
    nominal = psm_nominal_table()
    kin = PsmKinematics(nominal, nominal.with_offsets(psm_true_offsets("paper", seed=1)), seed=1)
    rng = np.random.default_rng(13)
    lim = nominal.limits
    solved = 0
    for _ in range(40):
        q = rng.uniform(lim[:, 0] * 0.9, lim[:, 1] * 0.9)
        q[2] = rng.uniform(0.03, 0.22)
        T = kin.fk(q, model)
        q_ik = kin.ik(T, model)
        assert np.all(q_ik >= lim[:, 0] - 1e-12) and np.all(q_ik <= lim[:, 1] + 1e-12)
        mm, deg = pose_err(kin.fk(q_ik, model), T)
        assert mm < 1e-4 and deg < 0.01, (mm, deg)
        solved += 1
    assert solved == 40


@pytest.mark.parametrize("seed", [0, 1])
def test_psm_ik_over_the_whole_joint_range(seed):
    """Every target made by FK of a joint sample in the limits (insertion near 0 included) is solved."""
    kin = PsmKinematics(seed=seed)
    rng = np.random.default_rng(100 + seed)
    lim = kin.nominal.limits
    for q in rng.uniform(lim[:, 0], lim[:, 1], size=(60, 6)):
        T = kin.fk(q)
        mm, deg = pose_err(kin.fk(kin.ik(T)), T)
        assert mm < 1e-3 and deg < 0.5


def test_panda_ik_round_trip_respects_limits():
    kin = PandaKinematics(seed=2)
    rng = np.random.default_rng(17)
    lo, hi = kin.limits[:, 0], kin.limits[:, 1]
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    try:
        for _ in range(25):
            q = rng.uniform(mid - 0.85 * half, mid + 0.85 * half)
            for link in ("panda_hand", "panda_grasptarget"):
                T = kin.fk(q)[link]
                q_ik = kin.ik(T, link)
                assert np.all(q_ik >= lo) and np.all(q_ik <= hi)
                mm, deg = pose_err(kin.fk(q_ik)[link], T)
                assert mm < 1e-3 and deg < 0.5, (link, mm, deg)
    finally:
        kin.close()


def test_psm_unreachable_targets_say_why():
    kin = PsmKinematics()
    T = kin.fk([0.1, 0.1, 0.1, 0, 0, 0])
    deep = T.copy()
    deep[:3, 3] *= 0.45 / np.linalg.norm(T[:3, 3])  # 0.45 m from the RCM: needs > 0.24 m insertion
    with pytest.raises(MotionRefused) as err:
        kin.ik(deep)
    assert re.search(r"insertion = 4\d\d\.\d mm, outside \[0\.0 mm, 240\.0 mm\]", str(err.value)), str(err.value)
    side = kin.fk([0.0, 0.0, 0.15, 0, 0, 0])
    side[:3, 3] = [0.0, 0.15, -0.05]  # needs ~72 deg of outer pitch, beyond its 53 deg
    with pytest.raises(MotionRefused) as err:
        kin.ik(side)
    assert "outer_pitch" in str(err.value) and "deg" in str(err.value)


def test_panda_unreachable_targets_say_why():
    kin = PandaKinematics(restarts=2)
    try:
        far = np.eye(4)
        far[:3, 3] = [1.5, 0.0, 0.4]
        with pytest.raises(MotionRefused, match=r"from the shoulder, \d+ mm beyond the farthest panda_hand"):
            kin.ik(far, "panda_hand")
        # 0.917 m above the shoulder: inside the triangle-inequality bound (1.04 m) but farther than
        # the stretched arm (~0.85 m), so the solver must fail and report its residual
        high = np.eye(4)
        high[:3, 3] = [0.0, 0.0, 1.25]
        with pytest.raises(MotionRefused, match=r"best residual \d+\.\d+ mm / \d+\.\d+ deg after 3 starts"):
            kin.ik(high, "panda_hand")
    finally:
        kin.close()


def test_batched_dh_fk_equals_the_table_fk_row_by_row():
    from surgapp.kinematics.fk import dh_arrays, dh_fk_batch

    table = psm_nominal_table().with_offsets(psm_true_offsets("random", seed=3))
    Q = random_psm_q(np.random.default_rng(4), 50)
    batch = dh_fk_batch(*dh_arrays(table), Q, table.T_last_tip)
    for q, T in zip(Q, batch):
        np.testing.assert_allclose(T, table.fk(q), atol=1e-12)
    # and the nominal batch matches the independent model written out above
    nominal = psm_nominal_table()
    for q, T in zip(Q, dh_fk_batch(*dh_arrays(nominal), Q, nominal.T_last_tip)):
        np.testing.assert_allclose(T, dvrk_frames(q)[-1], atol=1e-12)
