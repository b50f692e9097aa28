"""Dataset configuration errors and bad input: clear messages naming the problem, nothing skipped."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from surgapp.errors import ConfigError
from surgapp.session.sweep import unit_seed
from surgapp_glenoid.datasets import DATASETS, Dataset, resolve_datasets
from surgapp_glenoid.experiment import (BatchSpec, ErrorSources, SceneSpec, View, as_tuple, camera_model,
                                        sample_batch, target_model_for)
from surgapp_glenoid.quality import QualityModelError, QualityPredictor
from surgapp_glenoid.target_model import TargetModelError
from surgapp_glenoid.workspace import T_A_cam


def test_builtin_datasets_use_four_distinct_photos_and_get_harder():
    assert list(DATASETS) == ["A", "B", "C", "D", "E"]
    assert len({d.target for d in DATASETS.values()}) >= 4
    e, a = DATASETS["E"], DATASETS["A"]
    assert e.haze_alpha > a.haze_alpha and e.occluder_probability > a.occluder_probability
    assert e.motion_blur_px[1] > a.motion_blur_px[1] and e.glare_strength > a.glare_strength


def test_unknown_dataset_names_the_nearest():
    with pytest.raises(ConfigError, match=r"unknown dataset 'a'.*valid: A, B, C, D, E"):
        resolve_datasets(["a"])
    with pytest.raises(ConfigError, match="user_target"):
        resolve_datasets(["U"])
    with pytest.raises(ConfigError, match="at least one"):
        resolve_datasets([])


def test_overrides_are_checked_by_field_name_and_range():
    d = resolve_datasets(["B"], {"B": {"haze_alpha": 0.1}})[0]
    assert d.haze_alpha == 0.1 and d.target == DATASETS["B"].target
    with pytest.raises(ConfigError, match=r"unknown field .haze_alpa.*did you mean 'haze_alpha'"):
        resolve_datasets(["B"], {"B": {"haze_alpa": 0.1}})
    with pytest.raises(ConfigError, match="haze_alpha must be in"):
        resolve_datasets(["B"], {"B": {"haze_alpha": 1.5}})
    with pytest.raises(ConfigError, match="low <= high"):
        Dataset("Z", "skimage:ihc", gain=(1.2, 0.8))
    with pytest.raises(ConfigError, match="no such dataset"):
        resolve_datasets(["A"], {"Q": {"haze_alpha": 0.1}})


def test_user_target_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        resolve_datasets(["U"], user_target=str(tmp_path / "nope.png"))


def test_unreadable_and_featureless_target_images(tmp_path):
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not an image")
    ds = resolve_datasets(["U"], user_target=str(bad))[0]
    with pytest.raises(TargetModelError, match="cannot read"):
        target_model_for(ds, "SIFT")
    plain = tmp_path / "plain.png"
    cv2.imwrite(str(plain), np.full((200, 200, 3), 128, np.uint8))
    ds = resolve_datasets(["U"], user_target=str(plain))[0]
    with pytest.raises(TargetModelError, match=r"gave only 0 distinct SIFT feature.*20 are needed"):
        target_model_for(ds, "SIFT")


def test_svm_model_from_another_feature_layout(tmp_path):
    rng = np.random.default_rng(0)
    X, y = rng.normal(size=(40, 2)), np.r_[np.zeros(20), np.ones(20)].astype(int)
    path = tmp_path / "svm.json"
    QualityPredictor(feature_names=("f1_inliers", "f3_reproj_px")).fit(X, y).save(path)
    from surgapp_glenoid.factors import FACTOR_NAMES
    with pytest.raises(QualityModelError, match="trained on features"):
        QualityPredictor.load(path, feature_names=FACTOR_NAMES)


SIM = {"renderer": "auto", "bodies": []}


def _clean(name: str = "A") -> Dataset:
    return DATASETS[name].with_changes(dict(glare_strength=0.0, glare_spots=(0, 0), gain=(1, 1), haze_alpha=0.0,
                                            haze_coverage=0.0, fluid_patches=0, occluder_probability=0.0,
                                            blur_sigma_px=(0, 0), motion_blur_px=(0, 0), noise_sigma=(0, 0),
                                            jpeg_quality=(100, 100)))


def _spec(ds, errors, views, frames=1, configs=("SIFT-SQPnP",)):
    K = np.array([[615.0, 0, 322.5], [0, 613.0, 236.8], [0, 0, 1]])
    cam = camera_model((640, 480), K, [-0.1, 0.05, 0, 0, 0], errors, seed=3)
    T_wt = np.eye(4)
    T_wt[:3, 3] = [0.5, 0.0, 0.0]
    scene = SceneSpec(json.dumps(SIM), "glenoid_target", as_tuple(T_wt), ds, target_sag_mm=errors.target_sag_mm)
    return BatchSpec(scene, cam, errors, configs,
                     tuple(View(0, i, 0, None if T is None else as_tuple(T_wt @ T)) for i, T in enumerate(views)),
                     frames)


def test_clean_render_with_every_error_source_off_matches_simulation_truth():
    """The whole chain (world, target frame conventions, K -> render, pipeline) against the simulator's pose."""
    errors = ErrorSources(calibration="exact", lens_distortion=False, ground_truth="truth", target_sag_mm=0.0,
                          motion_blur=False)
    views = [T_A_cam(0, 0, 0.4), T_A_cam(10, -5, 0.5), None]
    res = sample_batch(_spec(_clean(), errors, views), unit_seed(1, "clean"))
    ok = [r for r in res.records if r.ok]
    assert len(ok) == 2
    for r, d in zip(res.records, res.details):
        assert r.err_rot_deg < 0.5 and r.err_trans_mm < 1.0  # vs the simulator (ground_truth = truth)
        assert d.err_trans_mm_truth == pytest.approx(r.err_trans_mm)
    unreachable = [r for r in res.records if not r.reachable]
    assert len(unreachable) == 1 and not unreachable[0].ok and res.views[2].reason == "unreachable" and not res.views[2].reachable
    for v in res.views[:2]:  # the ArUco grid agrees with the simulator when the calibration is exact
        assert v.gt_err_trans_mm < 0.8 and v.gt_err_rot_deg < 0.3


def test_units_are_deterministic_per_seed():
    errors = ErrorSources()
    spec = _spec(DATASETS["C"], errors, [T_A_cam(5, 5, 0.45)], frames=2)
    a = sample_batch(spec, unit_seed(4, "u"))
    b = sample_batch(spec, unit_seed(4, "u"))
    c = sample_batch(spec, unit_seed(5, "u"))
    assert a.records == b.records
    assert a.views[0].images == b.views[0].images
    assert a.records != c.records or a.views[0].images != c.views[0].images


def test_lamp_mirrored_onto_one_approach_glares_that_approach_only():
    """The highlight sits at the lamp's mirror point: centred for the chosen direction at every distance,
    off centre for the others (independent geometry: reflect the camera through the target plane)."""
    from surgapp_glenoid.effects import lamp_mirror_point
    ds = DATASETS["C"].with_lamp_mirroring(10.0, -10.0)
    lamp = np.asarray(ds.lamp_position_m)
    assert np.linalg.norm(lamp) == pytest.approx(np.linalg.norm(DATASETS["C"].lamp_position_m))
    for d in (0.60, 0.45, 0.35):
        cam = T_A_cam(10.0, -10.0, d)[:3, 3]
        assert np.linalg.norm(lamp_mirror_point(lamp, cam)) < 1e-9
        # angle of incidence equals angle of reflection at the target centre: lamp and camera mirror each other
        assert np.allclose(lamp / np.linalg.norm(lamp), cam * [-1, -1, 1] / np.linalg.norm(cam))
        for other in ((0.0, 0.0), (-10.0, 10.0)):
            off = np.linalg.norm(lamp_mirror_point(lamp, T_A_cam(*other, d)[:3, 3]))
            assert off > 0.04  # metres: the highlight has moved toward the target's edge


@pytest.mark.parametrize("direction,distance", [((0.0, 0.0), 0.6), ((10.0, 10.0), 0.6), ((10.0, 10.0), 0.35),
                                                ((-10.0, -10.0), 0.45)])
def test_wound_edge_hides_the_target_beyond_its_parallax_line(direction, distance):
    """Closed form: a target point p (z = 0) is hidden when the ray from the camera c to p crosses the
    margin's plane z = H beyond the edge, i.e. when n.p > (e - H n.c / c_z) / (1 - H / c_z)."""
    from surgapp_glenoid.effects import wound_edge_mask
    H, e, az = 0.18, 0.01, 30.0
    ds = DATASETS["A"].with_changes(dict(wound_edge_height_m=H, wound_edge_offset_m=e, wound_edge_azimuth_deg=az))
    K = np.array([[615.0, 0, 322.5], [0, 613.0, 236.8], [0, 0, 1]])
    T_A_c = T_A_cam(*direction, distance)
    T_c_A = np.linalg.inv(T_A_c)
    cover, _ = wound_edge_mask(ds, K, T_c_A, (640, 480))
    n = np.array([np.cos(np.deg2rad(az)), np.sin(np.deg2rad(az))])
    c = T_A_c[:3, 3]
    bound = (e - H * (n @ c[:2]) / c[2]) / (1 - H / c[2])
    along = np.array([-n[1], n[0]])
    checked = 0
    for s in np.linspace(-0.05, 0.05, 5):
        for side, want in ((-0.01, 0.0), (0.01, 1.0)):
            p = (bound + side) * n + s * along
            cam = T_c_A[:3, :3] @ np.append(p, 0.0) + T_c_A[:3, 3]
            u, v = (K @ cam)[:2] / cam[2]
            if 2 <= u < 638 and 2 <= v < 478:
                assert cover[int(round(v)), int(round(u))] == pytest.approx(want, abs=0.05)
                checked += 1
    assert checked >= 4


def test_wound_edge_is_kept_by_lighting_only_and_checked():
    ds = DATASETS["B"]
    assert ds.wound_edge_height_m > 0
    assert ds.lighting_only().wound_edge_height_m == ds.wound_edge_height_m  # fixed anatomy, not obscuration
    with pytest.raises(ConfigError, match="wound_edge_height_m"):
        ds.with_changes({"wound_edge_height_m": 0.5})
    with pytest.raises(ConfigError, match="wound_edge_offset_m"):
        ds.with_changes({"wound_edge_offset_m": 0.5})


def test_wound_edge_makes_the_tissue_side_approach_see_less_target():
    """Parallax: the oblique approach on the tissue's side has most of the target hidden, the opposite one
    little of it, and from straight above the edge (offset 0) hides half of it."""
    from surgapp_glenoid.effects import wound_edge_mask
    ds = _clean().with_changes(dict(wound_edge_height_m=0.18, wound_edge_offset_m=0.0, wound_edge_azimuth_deg=0.0))
    K = np.array([[615.0, 0, 322.5], [0, 613.0, 236.8], [0, 0, 1]])
    w = ds.width_m / 2
    grid = np.stack(np.meshgrid(np.linspace(-w, w, 41), np.linspace(-w, w, 41)), -1).reshape(-1, 2)

    def hidden_share(direction):
        T_c_A = np.linalg.inv(T_A_cam(*direction, 0.5))
        cover, _ = wound_edge_mask(ds, K, T_c_A, (640, 480))
        cam = grid @ T_c_A[:3, :2].T + T_c_A[:3, 3]
        uv = np.round((cam @ K.T)[:, :2] / cam[:, 2:3]).astype(int)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 480)
        return float(np.mean(cover[uv[inside, 1], uv[inside, 0]] > 0.5))

    assert hidden_share((0.0, 0.0)) == pytest.approx(0.5, abs=0.05)
    assert hidden_share((0.0, 10.0)) > 0.7 > 0.3 > hidden_share((0.0, -10.0))  # phi > 0 puts the camera at +x


def test_wound_edge_leaves_a_narrow_strip_of_inliers_from_the_tissue_side():
    """Through the whole render + pipeline: from the approach leaning over the tissue the inliers lie in a
    narrow strip (small f2, fewer of them) while the opposite approach sees most of the target."""
    errors = ErrorSources(calibration="exact", lens_distortion=False, ground_truth="truth", target_sag_mm=0.0,
                          motion_blur=False)
    ds = _clean().with_changes(dict(wound_edge_height_m=0.18, wound_edge_offset_m=0.0, wound_edge_azimuth_deg=0.0))
    res = sample_batch(_spec(ds, errors, [T_A_cam(0.0, 10.0, 0.45), T_A_cam(0.0, -10.0, 0.45)]), unit_seed(2, "w"))
    over, clear = res.records
    assert clear.ok and clear.accurate and over.ok
    assert over.f1 < 0.5 * clear.f1 and over.f2 < 0.5 * clear.f2  # measured: 76 vs 345 inliers, f2 10 vs 39 mm


def test_wound_edge_outline_lies_on_the_edge_line_at_its_height():
    from surgapp_glenoid.effects import wound_edge_outline
    ds = DATASETS["A"].with_changes(dict(wound_edge_offset_m=0.02, wound_edge_azimuth_deg=90.0))
    pts = wound_edge_outline(ds, reach_m=0.1)
    assert np.allclose(pts[:, 2], ds.wound_edge_height_m)
    assert np.allclose(pts[:2, 1], 0.02) and np.allclose(pts[2:4, 1], 0.12)  # azimuth 90 deg: the tissue lies at +y
    assert np.allclose(pts[0], pts[-1])
