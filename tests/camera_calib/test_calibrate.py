"""surgapp.vision.calibrate and coverage against views projected from a known camera (OpenCV as the model)."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp.errors import ConfigError
from surgapp.vision.calibrate import calibrate_views, intrinsic_std_devs, outlier_views, reprojections, usable_view
from surgapp.vision.coverage import ViewSelector

K_TRUE = np.array([[610.0, 0, 318.2], [0, 607.5, 243.9], [0, 0, 1]])
SIZE = (640, 480)


def board(cols=9, rows=6, s=0.025):
    i, j = np.meshgrid(np.arange(cols), np.arange(rows))
    return np.stack([i.ravel() * s, j.ravel() * s, np.zeros(i.size)], axis=1)


def views(rng, n, dist, *, fisheye=False, max_tilt=40.0, noise=0.1):
    obj = board()
    centre = obj.mean(axis=0)
    objs, imgs, Ts = [], [], []
    while len(objs) < n:
        tilt = np.radians(rng.uniform(0, max_tilt)) * rng.choice([-1, 1], size=2)
        R = Rotation.from_euler("xyz", [tilt[0], tilt[1], rng.uniform(-0.4, 0.4)]).as_matrix()
        z = rng.uniform(0.35, 0.6)
        t = np.array([rng.uniform(-0.12, 0.12) * z / 0.45, rng.uniform(-0.08, 0.08) * z / 0.45, z]) - R @ centre
        rvec = cv2.Rodrigues(R)[0]
        if fisheye:
            img = cv2.fisheye.projectPoints(obj.reshape(-1, 1, 3), rvec, t.reshape(3, 1), K_TRUE, dist)[0]
        else:
            img = cv2.projectPoints(obj, rvec, t, K_TRUE, dist)[0]
        img = img.reshape(-1, 2) + rng.normal(scale=noise, size=(len(obj), 2))
        inside = (img[:, 0] > 0) & (img[:, 0] < SIZE[0] - 1) & (img[:, 1] > 0) & (img[:, 1] < SIZE[1] - 1)
        if inside.all():
            objs.append(obj)
            imgs.append(img)
    return objs, imgs


@pytest.mark.parametrize("model,dist", [("pinhole", np.array([-0.2, 0.1, 0.001, -0.0005, 0.0])),
                                        ("rational", np.array([-0.2, 0.1, 0.001, -0.0005, 0.0, 0.01, 0.0, 0.0])),
                                        ("fisheye", np.array([0.05, -0.02, 0.01, -0.003]))])
@pytest.mark.parametrize("seed", [1, 4])
def test_recovers_K_within_tolerance(model, dist, seed):
    rng = np.random.default_rng(seed)
    objs, imgs = views(rng, 25, dist, fisheye=model == "fisheye")
    out = calibrate_views(objs, imgs, SIZE, model=model)
    K = out.final.K
    assert abs(K[0, 0] / K_TRUE[0, 0] - 1) < 0.003 and abs(K[1, 1] / K_TRUE[1, 1] - 1) < 0.003
    assert np.hypot(*(K[:2, 2] - K_TRUE[:2, 2])) < 2.5
    if out.final.std_intrinsics:  # the error is what the reported standard deviations say it may be
        std = out.final.std_intrinsics
        assert abs(K[0, 2] - K_TRUE[0, 2]) < 4 * std["cx"] and abs(K[0, 0] - K_TRUE[0, 0]) < 4 * std["fx"]
    assert 0.05 < out.final.rms_px < 0.2  # consistent with the 0.1 px per axis noise (RMS of 2D error ~0.14)
    assert out.rejected == () and len(out.passes) == 1
    assert out.final.dist.size == {"pinhole": 5, "rational": 8, "fisheye": 4}[model]
    if model != "fisheye":
        assert 0 < out.final.std_intrinsics["fx"] < 2.0
    # re-projections of a used view reproduce its image points to the noise level
    p = reprojections(out.final, model, objs[0], 0)
    assert np.sqrt(np.mean(np.sum((p - imgs[0]) ** 2, axis=1))) < 0.3


@pytest.mark.parametrize("seed", [2, 5])
def test_pinhole_std_devs_and_per_view_errors_are_calibrateCameraExtended_s(seed):
    """calibrate_views' pinhole pass reports what OpenCV's calibrateCameraExtended reports (the oracle), also
    with views of different point counts (a partial board)."""
    rng = np.random.default_rng(seed)
    objs, imgs = views(rng, 14, np.array([-0.2, 0.1, 0.001, -0.0005, 0.01]), noise=0.2)
    objs[3], imgs[3] = objs[3][:30], imgs[3][:30]
    o, i = [x.astype(np.float32) for x in objs], [x.astype(np.float32) for x in imgs]
    rms, K, dist, rv, tv, std, _, per_view = cv2.calibrateCameraExtended(o, i, SIZE, None, None)
    out = calibrate_views(objs, imgs, SIZE).final
    assert np.allclose(out.K, K, rtol=1e-9) and out.rms_px == pytest.approx(rms, rel=1e-9)
    ours = [out.std_intrinsics[k] for k in ("fx", "fy", "cx", "cy")] + out.std_intrinsics["dist"]
    assert np.allclose(ours, std.ravel()[:9], rtol=1e-4)
    assert np.allclose(out.per_view_rms_px, per_view.ravel(), rtol=1e-4)
    s, e = intrinsic_std_devs(o, i, K, dist.ravel(), rv, tv)
    assert np.allclose(s, std.ravel()[:9], rtol=1e-4) and np.allclose(e, per_view.ravel(), rtol=1e-4)


def test_outlier_view_is_removed_and_both_passes_kept():
    rng = np.random.default_rng(7)
    dist = np.array([-0.2, 0.1, 0, 0, 0])
    objs, imgs = views(rng, 15, dist)
    imgs[3] = imgs[3] + rng.normal(scale=2.5, size=imgs[3].shape)  # a blurred / mis-detected view
    out = calibrate_views(objs, imgs, SIZE)
    assert out.rejected == (3,)
    assert len(out.passes) == 2 and 3 in out.passes[0].views and 3 not in out.final.views
    assert out.final.rms_px < out.passes[0].rms_px / 2
    assert abs(out.final.K[0, 0] / K_TRUE[0, 0] - 1) < 0.003


def test_outlier_rule_needs_both_ratio_and_excess():
    assert outlier_views([0.1, 0.1, 0.1, 0.35], 3.0, 0.2) == [3]
    assert outlier_views([0.01, 0.01, 0.01, 0.05], 3.0, 0.2) == []  # 5x the median but only 0.04 px above


def test_fronto_parallel_set_warns_with_the_focal_std():
    rng = np.random.default_rng(2)
    objs, imgs = views(rng, 12, np.zeros(5), max_tilt=3.0)
    out = calibrate_views(objs, imgs, SIZE)
    assert out.warnings and "fronto-parallel" in out.warnings[0] and "std dev of fx" in out.warnings[0]


def test_too_few_or_collinear_views_are_bad_input():
    rng = np.random.default_rng(3)
    objs, imgs = views(rng, 5, np.zeros(5))
    with pytest.raises(ConfigError, match="only 5 usable board views"):
        calibrate_views(objs, imgs, SIZE)
    assert not usable_view(board()[:9])  # one row of corners: a line
    assert usable_view(board())


def test_view_selector_takes_still_new_views_only():
    sel = ViewSelector(SIZE)
    rng = np.random.default_rng(0)
    obj = board()
    T = np.eye(4)
    T[:3, 3] = [-0.1, -0.06, 0.45]
    img = cv2.projectPoints(obj, np.zeros(3), T[:3, 3], K_TRUE, None)[0].reshape(-1, 2)
    ids = np.arange(len(obj))
    assert sel.offer(ids, img, T).reason == "board moving"  # first sight: no previous frame to compare with
    d = sel.offer(ids, img + rng.normal(scale=0.05, size=img.shape), T)
    assert d.taken and d.new_cells > 0
    again = sel.offer(ids, img + rng.normal(scale=0.05, size=img.shape), T)
    assert not again.taken and again.reason == "adds no coverage"
    moved = img + 5.0
    assert sel.offer(ids, moved, T).reason == "board moving"
    T2 = T.copy()
    T2[:3, :3] = Rotation.from_euler("x", 30, degrees=True).as_matrix()
    img2 = cv2.projectPoints(obj, cv2.Rodrigues(T2[:3, :3])[0], T2[:3, 3], K_TRUE, None)[0].reshape(-1, 2)
    sel.offer(ids, img2, T2)
    assert sel.offer(ids, img2, T2).taken  # tilted: a new bin
    assert 0 < sel.coverage < 1
