"""Steps 1-3 and the peer on synthetic data with known truth (no world): the numbers each step must reach."""

from __future__ import annotations

import numpy as np
import pytest

from surgapp.errors import PluginError
from surgapp.kinematics.dh import psm_nominal_table, psm_true_offsets
from surgapp.vision.errors import pose_error
from surgapp_dvrk_calib import peer, step1_camera_marker as s1, step2_kinematics as s2, step3_update as s3
from surgapp_dvrk_calib.frames import eq1, eq3, eq4
from surgapp_dvrk_calib.synthetic import PAPER_G_MDD, board_samples, noisy, pose, sweep_samples


@pytest.fixture
def arm():
    """A PSM with paper-sized offsets (wrist included) seen by a tracker 1.4 m away."""
    nominal = psm_nominal_table()
    return {"nominal": nominal, "true": nominal.with_offsets(psm_true_offsets("paper", seed=3)),
            "T_N_P": pose([0.4, -0.3, 2.0], [0.1, -0.2, 1.4]), "T_tip_Mt": pose([0.2, 0.0, 0.1], [0.0, 0.02, 0.03]),
            "T_P_Mp": pose([0.3, -0.2, 0.1], [0.08, 0.05, 0.12])}


def test_equations_agree_with_their_definitions():
    rng = np.random.default_rng(0)
    T_N_X, T_N_Y = pose(rng.normal(size=3), rng.normal(size=3)), pose(rng.normal(size=3), rng.normal(size=3))
    np.testing.assert_allclose(eq1(T_N_X, T_N_Y), np.linalg.inv(T_N_X) @ T_N_Y, atol=1e-12)
    A, B, C = (pose(rng.normal(size=3), rng.normal(size=3)) for _ in range(3))
    np.testing.assert_allclose(eq3(A, B, C), np.linalg.inv(A) @ B @ C, atol=1e-12)
    np.testing.assert_allclose(eq4(A, B, C), np.linalg.inv(A) @ B @ C, atol=1e-12)


def test_registry_lookup_is_eq3():
    from surgapp.frames import FrameRegistry
    from surgapp_dvrk_calib import frames as F

    rng = np.random.default_rng(1)
    T_N_Mc, T_N_Mp, T_Mc_C, T_Mp_P = (pose(rng.normal(size=3), rng.normal(size=3)) for _ in range(4))
    reg = FrameRegistry()
    reg.set_many([(F.N, F.MC, T_N_Mc), (F.N, F.MP, T_N_Mp)], stamp=1.0)
    F.set_camera_marker(reg, T_Mc_C)
    F.set_base_marker(reg, T_Mp_P)
    np.testing.assert_allclose(F.hand_eye(reg), eq3(T_Mp_P, eq1(T_N_Mp, T_N_Mc), T_Mc_C), atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1])
def test_step1_recovers_the_camera_marker_and_reports_outliers(seed):
    rng = np.random.default_rng(seed)
    T_Mc_C = pose([0.2, -0.1, 0.3], [0.0, 0.04, 0.25])
    samples = board_samples(rng, T_Mc_C, 300, outliers=5)
    r = s1.solve(samples, PAPER_G_MDD)
    e = pose_error(r.T_Mc_C, T_Mc_C)
    assert e.translation_mm < 0.3 and e.rotation_deg < 0.05, e
    assert set(range(5)) <= set(r.outliers) and len(r.outliers) <= 10
    # the closed-form mean of eq. 4 is dragged by the outliers; eq. 5 is not
    assert pose_error(r.closed_form_T_Mc_C, T_Mc_C).translation_mm > e.translation_mm


def test_step1_too_few_samples_names_the_count_and_the_motion():
    rng = np.random.default_rng(2)
    with pytest.raises(PluginError, match=r"4 usable board samples, at least 10 needed; move the board"):
        s1.solve(board_samples(rng, np.eye(4), 4), PAPER_G_MDD, dropped={"ambiguous pose": 3})


def _sweep(arm, rng, *, drop=()):
    return sweep_samples(rng, arm["true"], arm["T_N_P"], arm["T_tip_Mt"], arm["T_P_Mp"], drop=drop)


def test_step2_identifies_base_and_kinematics(arm):
    rng = np.random.default_rng(5)
    r = s2.identify(_sweep(arm, rng), arm["nominal"], arm["T_tip_Mt"])
    assert pose_error(r.T_N_P, arm["T_N_P"]).translation_mm < 0.3
    assert pose_error(r.T_N_P, arm["T_N_P"]).rotation_deg < 0.15  # 205 readings at 0.29 deg noise each
    # the paper's geometric base is mm-level off; the identified chain predicts the true arm to ~0.1 mm
    assert pose_error(r.T_N_P_geometric, arm["T_N_P"]).translation_mm > 1.0
    Q = np.random.default_rng(6).uniform(0.8 * arm["nominal"].limits[:, 0], 0.8 * arm["nominal"].limits[:, 1], (200, 6))
    Q[:, 2] = np.random.default_rng(7).uniform(0.06, 0.22, 200)
    err = [pose_error(r.T_N_P @ r.table.fk(q), arm["T_N_P"] @ arm["true"].fk(q)) for q in Q]
    assert np.sqrt(np.mean([e.translation_mm ** 2 for e in err])) < 0.2
    assert np.mean([e.rotation_deg for e in err]) < 0.1
    for j, fields in {2: ("alpha", "a", "theta", "d"), 3: ("alpha", "a", "d")}.items():  # where the paper's sit
        for f in fields:
            true = arm["true"].offsets_from(arm["nominal"])[j][f]
            assert r.offsets[j][f] == pytest.approx(true, abs=0.15 * abs(true) + 2e-4), (j, f)
    assert pose_error(r.T_Mp_P, np.linalg.inv(arm["T_P_Mp"])).translation_mm < 0.3
    # the fitted axes show the arm's imperfection: omega_1 and omega_2 miss each other by mm
    assert r.axis_distances_mm["omega_1-omega_2"] > 2.0


def test_step2_missing_sweep_names_the_motion_to_add(arm):
    rng = np.random.default_rng(8)
    with pytest.raises(PluginError, match="sweep J2.*add a J2 arc with the instrument inserted"):
        s2.identify(_sweep(arm, rng, drop=("J2",)), arm["nominal"], arm["T_tip_Mt"])


def test_peer_recovers_the_base_on_nominal_data_and_errs_on_the_true_arm(arm):
    rng = np.random.default_rng(9)
    samples = _sweep(arm, rng)
    Q = np.array([s.q for s in samples])
    exact = np.array([arm["T_N_P"] @ arm["nominal"].fk(q) @ arm["T_tip_Mt"] for q in Q])
    for name, T in peer.base_in_tracker(Q, exact, arm["nominal"], max_samples=40).items():
        if name != "handeye_daniilidis":  # OpenCV's Daniilidis is mm-off even on exact data
            assert pose_error(T, arm["T_N_P"]).translation_mm < 1e-3, name
    real = peer.base_in_tracker(Q, np.array([s.T_N_Mt for s in samples]), arm["nominal"], max_samples=40)
    assert min(pose_error(T, arm["T_N_P"]).translation_mm for T in real.values()) > 1.0


class _Tracker:
    def __init__(self, rng, truth, visible):
        self.rng, self.truth, self.visible, self.k = rng, truth, visible, 0

    def read(self):
        from surgapp.devices.base import ToolSample, TrackerSample

        self.k += 1
        ok = self.visible(self.k)
        return TrackerSample(self.k * 0.05, {m: ToolSample(noisy(self.rng, T) if ok else None)
                                             for m, T in self.truth.items()})


def test_step3_snapshot_averages_and_counts_drops(arm):
    rng = np.random.default_rng(10)
    truth = {"Mc": pose([0.1, 2.5, 0.2], [0.2, 0.1, 1.3]), "Mp": arm["T_N_P"] @ arm["T_P_Mp"]}
    one = s3.snapshot(_Tracker(rng, truth, lambda k: True), 1)
    many = s3.snapshot(_Tracker(rng, truth, lambda k: k % 4 != 0), 100)
    assert many.frames == 100 and many.dropped == 33
    assert pose_error(many.T_N_Mc, truth["Mc"]).translation_mm < 0.1
    assert pose_error(many.T_N_Mc, truth["Mc"]).rotation_deg < pose_error(one.T_N_Mc, truth["Mc"]).rotation_deg + 0.05
    with pytest.raises(PluginError, match="saw the camera marker Mc and the base marker Mp together in none"):
        s3.snapshot(_Tracker(rng, truth, lambda k: False), 5)
