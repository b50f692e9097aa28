"""The edge-on needle's pose (plugins/surgapp_needle_ar/edge_on.py) against an independent ground truth: a
180-degree tube of radius 0.5 mm about a circle of 8.5 mm, ray-cast here (sphere tracing the arc's distance
function, 3x3 rays per pixel), its plane turned 78 degrees from facing the camera (the image a thin band,
axis ratio 0.2).  From a prediction 1.5 mm / 3 deg off, the MAP fit must find the normal (the plane through
the camera and the band: well determined) within a fraction of a degree and the depth (weak: the wire's
width) within its own stated sigma; the covariance must say that the depth is the weak direction.  The
tracks' measurement noise built from that covariance must be what the pose filter reads back; the tracker
must pose a needle turning edge-on from its track and count those frames apart."""

from __future__ import annotations

import functools
import math
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp.vision.calibration import CameraCalibration
from surgapp.vision.circle_pose import CirclePose, normal_angle, plane_basis
from surgapp.vision.so3 import right_jacobian
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar.continuity import Prediction, PoseTrack
from surgapp_needle_ar.edge_on import edge_on_pose, unoccluded
from surgapp_needle_ar.edges import region_edge_image
from surgapp_needle_ar.ellipse import Lens
from surgapp_needle_ar.evaluation import Evaluation
from surgapp_needle_ar.segmentation import Thresholds, segment
from tests.needle_ar.synthetic import pixel_rays, sphere_trace
from surgapp_needle_ar.tracking import NeedleTracker

K = np.array([[477.0, 0, 399.5], [0, 477.0, 299.5], [0, 0, 1]])
SIZE = (800, 600)
LENS = Lens(CameraCalibration(K=K, dist=np.zeros(5), size=SIZE))
RADIUS, RHO = 0.0085, 0.0005
NEEDLE = dis.NeedleGeometry(RADIUS, 2 * RHO, math.pi)
WIRE_BGR, TISSUE_BGR = np.array([60.0, 170.0, 40.0]), np.array([45.0, 50.0, 150.0])


CENTER = (0.002, 0.001, 0.045)


def _truth(tilt_deg: float = 78.0, spin_deg: float = 0.0, center: tuple = CENTER) -> np.ndarray:
    """T_cam_needle: the needle's plane (its z the normal, the arc from +x through +y to -x; first turned
    ``spin_deg`` about its own normal) turned ``tilt_deg`` about the camera's x axis from facing it, at
    ``center`` (m; 45 mm away by default)."""
    T = np.eye(4)
    T[:3, :3] = (Rotation.from_euler("x", 180 - tilt_deg, degrees=True)
                 * Rotation.from_euler("z", spin_deg, degrees=True)).as_matrix()
    T[:3, 3] = center
    return T


@functools.lru_cache(maxsize=16)
def _image(tilt_deg: float = 78.0, ss: int = 3, spin_deg: float = 0.0, center: tuple = CENTER,
           noise_seed: int = 5) -> np.ndarray:
    """The ray-cast BGR image of the arc at ``_truth(tilt_deg, spin_deg, center)`` (read-only): each pixel's
    coverage from ss x ss rays over a plain tissue colour, one grey level of noise seeded ``noise_seed``; rays
    only near the arc."""
    T = _truth(tilt_deg, spin_deg, center)
    R, t = T[:3, :3], T[:3, 3]
    phi = np.linspace(0, math.pi, 181)
    arc = np.column_stack([RADIUS * np.cos(phi), RADIUS * np.sin(phi), 0 * phi]) @ R.T + t
    px = arc @ K.T
    px = px[:, :2] / px[:, 2:]
    band = np.zeros((SIZE[1], SIZE[0]), np.uint8)
    cv2.polylines(band, [np.round(px * 4).astype(np.int32)], False, 1, int(4 * (K[0, 0] * 2 * RHO / t[2] + 6)),
                  shift=2)
    ys, xs = np.nonzero(band)
    o, dn = -t @ R, pixel_rays(xs, ys, K, ss) @ R  # the camera centre and the rays in the needle frame
    ends = np.array([[RADIUS, 0.0, 0.0], [-RADIUS, 0.0, 0.0]])

    def distance(p: np.ndarray) -> np.ndarray:  # to the arc: a torus between the ends, spheres beyond
        ring = np.hypot(np.hypot(p[:, 0], p[:, 1]) - RADIUS, p[:, 2])
        cap = np.min(np.linalg.norm(p[:, None, :] - ends, axis=-1), axis=-1)
        return np.where(np.arctan2(p[:, 1], p[:, 0]) >= 0, ring, cap) - RHO

    hit = sphere_trace(o, dn, distance, np.full(len(dn), np.linalg.norm(t) - RADIUS - 2 * RHO),
                       np.linalg.norm(t) + RADIUS + 2 * RHO)
    cover = hit.reshape(len(xs), ss * ss).mean(axis=1)
    img = np.tile(TISSUE_BGR, (SIZE[1], SIZE[0], 1))
    img[ys, xs] = cover[:, None] * WIRE_BGR + (1 - cover[:, None]) * TISSUE_BGR
    img += np.random.default_rng(noise_seed).normal(scale=1.0, size=img.shape)
    out = np.clip(img, 0, 255).astype(np.uint8)
    out.flags.writeable = False
    return out


def _prior(T: np.ndarray, mm: float, deg: float, seed: int) -> Prediction:
    """A prediction of the truth ``mm`` / ``deg`` off in a seeded direction, 3 mm / 6 deg sigma."""
    rng = np.random.default_rng(seed)
    n = -T[:3, 2] if T[:3, 2] @ T[:3, 3] > 0 else T[:3, 2]
    axis = np.cross(n, rng.normal(size=3))
    n_off = Rotation.from_rotvec(math.radians(deg) * axis / np.linalg.norm(axis)).apply(n)
    off = rng.normal(size=3)
    c = T[:3, 3] + mm * 1e-3 * off / np.linalg.norm(off)
    return Prediction(CirclePose(c, n_off, RADIUS), 0.003, math.radians(6.0), 1 / 30)


@pytest.mark.parametrize("seed", [0, 3, 4])
def test_an_edge_on_needle_gets_its_normal_and_its_depth_within_the_stated_sigma(seed):
    """Seeds 0-3 measured (the prior's start only: one image): normal 0.05-0.08 deg off (stated 0.18), depth
    +0.10 to +0.13 mm off (stated 0.15 mm: here the band's length fixes it too), across the line of sight
    < 0.02 mm; the prediction was 1.5 mm / 3 deg off (16 px in the image).  Other images:
    ``test_over_tilts_poses_and_noise_the_errors_are_within_the_stated_sigma``."""
    T = _truth()
    image = _image()
    seg = segment(image, Thresholds())
    e = np.array([seg.box[2] - seg.box[0], seg.box[3] - seg.box[1]])
    assert e.min() < 0.35 * e.max()  # the image is a thin band: nearly edge-on
    prior = _prior(T, 1.5, 3.0, seed)
    eo = edge_on_pose(region_edge_image(image, seg.box), seg.pixels, seg.box, LENS, NEEDLE, prior, RHO)
    assert eo is not None
    normal_err = normal_angle(eo.pose.normal, T[:3, 2])
    assert math.degrees(normal_err) < 0.5 and normal_err < 3 * eo.sigma_normal_rad + math.radians(0.1), \
        (math.degrees(normal_err), math.degrees(eo.sigma_normal_rad))
    ray = T[:3, 3] / np.linalg.norm(T[:3, 3])
    d = eo.pose.center - T[:3, 3]
    depth_err = float(d @ ray)
    assert abs(depth_err) < 3 * eo.sigma_depth_m, (depth_err, eo.sigma_depth_m)
    assert np.linalg.norm(d - depth_err * ray) < 0.5e-3
    # the depth is the weak direction: its sigma is the centre's largest
    w, V = np.linalg.eigh(eo.covariance[:3, :3])
    assert abs(V[:, -1] @ ray) > 0.9 and eo.sigma_depth_m > 3 * math.sqrt(w[0])
    # better than the prediction it started from
    assert np.linalg.norm(d) < np.linalg.norm(prior.pose.center - T[:3, 3])


# (tilt deg, spin about the normal deg, centre m, noise seed): other images than the one above
CASES = [(74.0, -10.0, (0.003, 0.0, 0.038), 15), (76.0, 20.0, (-0.004, 0.003, 0.040), 11),
         (83.0, 10.0, (0.0, 0.004, 0.048), 13), (78.0, 0.0, CENTER, 14)]


def _edge_on(case, seed: int, mm: float = 1.5, deg: float = 3.0, sigma_m: float = 0.003):
    tilt, spin, center, noise = case
    T = _truth(tilt, spin, center)
    image = _image(tilt, 3, spin, center, noise)
    seg = segment(image, Thresholds())
    prior = _prior(T, mm, deg, seed)
    prior = Prediction(prior.pose, sigma_m, prior.sigma_rad, prior.age_s)
    return T, edge_on_pose(region_edge_image(image, seg.box), seg.pixels, seg.box, LENS, NEEDLE, prior, RHO)


def test_over_tilts_poses_and_noise_the_errors_are_within_the_stated_sigma():
    """Four more images (tilts 74-83 deg, spun about the normal, 38-48 mm away, other noise), two prior starts
    each: every error within 3 of its stated sigmas, and on average within 1 (measured: normal 0.01-0.12 deg
    at a stated 0.16-0.20, depth -0.05 to +0.13 mm at 0.11-0.21: mean |error| / sigma 0.2 and 0.5).  The depth
    is biased farther on most images (+0.05 to +0.13 mm), not centred on the truth."""
    z_n, z_d = [], []
    for case in CASES:
        for seed in (0, 1):
            T, eo = _edge_on(case, seed)
            assert eo is not None and eo.depth_from_image, case
            ray = T[:3, 3] / np.linalg.norm(T[:3, 3])
            d = eo.pose.center - T[:3, 3]
            z_n.append(normal_angle(eo.pose.normal, T[:3, 2]) / eo.sigma_normal_rad)
            z_d.append(abs(float(d @ ray)) / eo.sigma_depth_m)
            assert np.linalg.norm(d - (d @ ray) * ray) < 0.2e-3, case
    assert max(z_n) < 3 and max(z_d) < 3, (z_n, z_d)
    assert np.mean(z_n) < 1 and np.mean(z_d) < 1, (np.mean(z_n), np.mean(z_d))


@pytest.mark.xfail(strict=True, reason="the covariance is overconfident here (review T2, not fixed): tilt 80 deg, "
                   "52 mm away, spun -25 deg: depth 2.5 mm off at a stated 0.24 mm, normal 0.75 deg at 0.17")
def test_an_image_where_the_stated_sigma_is_too_small():
    T, eo = _edge_on((80.0, -25.0, (0.006, -0.002, 0.052), 12), 0)
    ray = T[:3, 3] / np.linalg.norm(T[:3, 3])
    assert eo is None or abs(float((eo.pose.center - T[:3, 3]) @ ray)) < 3 * eo.sigma_depth_m


def test_the_image_alone_decides_the_gate_and_whether_the_depth_is_measured():
    """The image-only covariance does not depend on the prior (so a tight prior cannot pass the normal's gate
    for the image), the posterior does; a prediction tighter in depth than the image (0.05 mm against the
    image's ~0.15) makes the depth the prior's: ``depth_from_image`` False (a caller reports it predicted)."""
    case = CASES[3]
    _, loose = _edge_on(case, 0, 0.0, 0.0, sigma_m=0.003)
    _, tight = _edge_on(case, 0, 0.0, 0.0, sigma_m=0.00005)
    assert loose.depth_from_image and not tight.depth_from_image
    assert math.isclose(loose.image_sigma_normal_rad, tight.image_sigma_normal_rad, rel_tol=0.05)
    assert tight.sigma_depth_m < 0.6 * tight.image_sigma_depth_m  # the posterior carries the tight prior
    assert tight.image_sigma_depth_m > 2 * 0.00005


def test_the_image_only_estimate_fused_with_the_prediction_gives_back_the_map_pose():
    """``image_estimate``: the image-only pose fused (information form, linear) with the prediction's terms
    returns the MAP centre; it lies on the far side of the MAP from the prediction (the prior's pull out)."""
    case = CASES[1]
    T, eo = _edge_on(case, 0, 1.5, 3.0, sigma_m=0.001)
    from surgapp_needle_ar.edge_on import LOOSE
    I_img = np.linalg.inv(eo.image_covariance) - np.diag(1.0 / LOOSE ** 2)
    I_pri = np.linalg.inv(eo.covariance) - I_img
    # centres only (the normals are tied to the MAP's basis): the fused centre's offset from the MAP is ~0
    dx_img = np.concatenate([eo.image_pose.center - eo.pose.center, np.zeros(2)])
    n0 = eo.pose.normal
    u0, v0 = plane_basis(n0)
    pn = _prior(T, 1.5, 3.0, 0).pose
    w = (pn.normal if pn.normal @ n0 >= 0 else -pn.normal)
    w = w - (w @ n0) * n0
    dx_pre = np.concatenate([pn.center - eo.pose.center, [-(w @ v0), w @ u0]])
    a = eo.image_pose.normal - (eo.image_pose.normal @ n0) * n0
    dx_img[3:] = [-(a @ v0), a @ u0]
    fused = np.linalg.solve(I_img + I_pri, I_img @ dx_img + I_pri @ dx_pre)
    assert np.linalg.norm(fused[:3]) < 0.05 * np.linalg.norm(dx_pre[:3]) + 1e-6, (fused, dx_pre)


def test_an_edge_on_pose_does_not_keep_a_track_alive_and_a_weak_one_resets_its_sigmas():
    """``PoseTrack``: after a whole arc, edge-on poses alone end the track ``coast_s`` later (they lean on the
    prediction); a weak pose after an edge-on one predicts with the configured noise, not the edge-on's."""
    track = PoseTrack(coast_s=0.5)
    n = np.array([0.0, 0.0, -1.0])
    track.accept(CirclePose(np.array([0.0, 0.0, 0.045]), n, RADIUS), 0.0)
    C = np.diag([1e-6, 1e-6, 4e-6, 1e-4, 1e-4])
    alive = []
    for k in range(1, 30):
        track.accept(CirclePose(np.array([0.0, 0.0, 0.045]), n, RADIUS), k / 30, covariance=C, posterior=C)
        alive.append(track.predict((k + 1) / 30) is not None)
    assert alive == [(k + 1) / 30 <= 0.5 + 1e-9 for k in range(1, 30)], alive
    track = PoseTrack()
    track.accept(CirclePose(np.array([0.0, 0.0, 0.045]), n, RADIUS), 0.0)
    track.accept(CirclePose(np.array([0.0, 0.0, 0.045]), n, RADIUS), 1 / 30, covariance=C, posterior=C)
    inflated = track.predict(2 / 30).sigma_m
    track.accept(CirclePose(np.array([0.0, 0.0, 0.045]), n, RADIUS), 2 / 30, weak=True)
    assert track.predict(3 / 30).sigma_m < 0.8 * inflated


def test_the_tracker_poses_the_needle_turning_edge_on_and_counts_it_apart():
    """The needle turning from 60 to 86 deg away from facing the camera, 2 deg a frame: the whole arcs are
    tracked, the last frames (axis ratio 0.13-0.12: the degenerate state) are posed by the edge-on fit from the
    track, flagged ``edge_on`` with a covariance, within 1 mm / 0.5 deg of the truth (measured 0.58 and 0.15
    mm, 0.26 and 0.03 deg; a track started at 50 or 56 deg: 0.25-0.72 mm), and counted apart by
    ``Evaluation`` (edge_on_pct; accuracy.edge_on)."""
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    ev = Evaluation()
    results = []
    for k, tilt in enumerate(range(60, 87, 2)):
        T = _truth(float(tilt))
        r = tracker.process(np.ascontiguousarray(_image(float(tilt))), stamp=k / 30)
        ev.add(sequence="free", frame=k, stamp=k / 30, method="ours", result=r,
               truth=SimpleNamespace(T_cam_needle=T, visible_fraction=1.0))
        results.append((r, T))
    assert all(r.pose is not None and not r.edge_on for r, _ in results[:5])
    edge_on = [(r, T) for r, T in results if r.edge_on and r.pose is not None]
    assert len(edge_on) >= 2
    for r, T in edge_on:
        assert r.covariance is not None and r.covariance.shape == (5, 5) and not r.predicted
        assert np.linalg.norm(r.pose.center - T[:3, 3]) < 1e-3 and normal_angle(r.pose.normal, T[:3, 2]) < math.radians(0.5)
    tk = ev.tracking("ours", "free")
    assert math.isclose(tk["edge_on_pct"], 100 * len(edge_on) / len(results))
    assert ev.accuracy("ours", "free")["edge_on"]["frames"] == len(edge_on)


def test_a_guess_is_refused_where_the_band_is_not_on_the_predicted_circle():
    """A prediction 8 mm beside the band (its circle's image off the mask): no pose rather than the prior's."""
    T = _truth()
    image = _image()
    seg = segment(image, Thresholds())
    prior = _prior(T, 0.0, 0.0, 0)
    far = Prediction(CirclePose(prior.pose.center + [0.0, 0.008, 0.0], prior.pose.normal, RADIUS), 0.003,
                     math.radians(6.0), 1 / 30)
    assert edge_on_pose(region_edge_image(image, seg.box), seg.pixels, seg.box, LENS, NEEDLE, far, RHO) is None


def test_the_fold_hides_the_far_leg_behind_the_near_one():
    """Seen exactly side-on (the plane through the camera centre), a half circle from its far point through
    its side to its near point folds over itself in the image: its far leg's angles (and the turn's) are hidden
    behind the near leg, the near leg's are not; the same half circle turned 60 degrees toward the camera hides
    nothing."""
    n = np.array([0.0, 1.0, 0.0])  # the plane x-z: it contains the camera centre
    side = CirclePose(np.array([0.0, 0.0, 0.045]), n, RADIUS)
    u, v = plane_basis(n)
    assert np.allclose(u, [1, 0, 0]) and np.allclose(v, [0, 0, -1])  # angle a: (r cos a, 0, 0.045 - r sin a)
    ang = np.linspace(-math.pi / 2 + 0.1, math.pi / 2 - 0.1, 60)
    hidden = ~unoccluded(ang, side, K, RHO)
    # the far leg (a < 0: deeper) and the turn (the tube folds within a wire's width there), not the near leg
    assert hidden[ang < -0.3].mean() > 0.8 and not hidden[ang > 0.5].any()
    turned = CirclePose(side.center, Rotation.from_euler("x", 60, degrees=True).apply(n), RADIUS)
    assert unoccluded(ang, turned, K, RHO).all()


def test_a_circle_covariance_becomes_the_filters_measurement_noise():
    """``PoseTrack``'s conversion of a circle pose's 5x5 covariance to the filter's rvec/tvec noise: read
    back through the filter's own transform (rvec errors -> rotations about the anchor's axes) it is the
    normal's covariance about the plane's u, v axes, the configured noise about the normal, and the centre's."""
    track = PoseTrack()
    rng = np.random.default_rng(3)
    A = rng.normal(size=(5, 5))
    C5 = A @ A.T * 1e-6
    pose = CirclePose(np.array([0.01, -0.005, 0.05]), np.array([0.3, -0.2, -0.93]) / np.linalg.norm([0.3, -0.2, -0.93]),
                      RADIUS)
    R = track._rotation(pose.normal)
    C6 = track._filter_covariance(pose, R, C5)
    Ra = right_jacobian(cv2.Rodrigues(R)[0][:, 0]).T  # as PoseKalmanFilter._correct, about the camera's axes
    rot_cam = Ra @ C6[:3, :3] @ Ra.T
    u, v = plane_basis(pose.normal)
    B = np.column_stack([u, v, pose.normal / np.linalg.norm(pose.normal)])
    rot_plane = B.T @ rot_cam @ B
    np.testing.assert_allclose(rot_plane[:2, :2], C5[3:, 3:], rtol=1e-9, atol=1e-15)
    assert math.isclose(rot_plane[2, 2], track.meas_sigma_rad ** 2, rel_tol=1e-9)
    np.testing.assert_allclose(C6[3:, 3:], C5[:3, :3])
    np.testing.assert_allclose((B.T @ (Ra @ C6[:3, 3:]))[:2], C5[3:, :3], rtol=1e-9, atol=1e-15)
