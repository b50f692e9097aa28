"""A track's prediction states its uncertainty honestly: its truth lies within the stated covariance's 3 sigma in ~99 %
of predictions at every age, moving and held, while the capped sigmas (the gate's scale) do not.  Truth: the
simulator's free-hand script (``surgapp.sim.needle._free``, random phases), independent of the tracker; the track is
fed its poses with noise as large as whole arcs' in needle-sim (0.3 mm across, 0.8 mm along the line of sight,
1.5 deg), then coasts."""

import math

import numpy as np

from surgapp.sim.needle import _free
from surgapp.vision.circle_pose import CirclePose
from surgapp_needle_ar.band_pose import offset
from surgapp_needle_ar.continuity import PoseTrack

CHI2_5_3SIGMA = 18.2  # 5 dof, 99.73 %
FPS = 30.0
AGES = (1, 3, 6, 15, 30, 60)  # frames since the last fed pose


def _truth(t: float, phases: np.ndarray) -> CirclePose:
    """The needle's circle at ``t``, 45 mm in front of the camera, facing it."""
    anchor = np.diag([1.0, -1.0, -1.0])  # its normal toward the camera
    T = _free(t, phases)
    R = anchor @ T[:3, :3]
    return CirclePose(anchor @ T[:3, 3] + [0.0, 0.0, 0.045], R[:, 2], 0.0085)


def _noisy(pose: CirclePose, rng: np.random.Generator) -> CirclePose:
    ray = pose.center / np.linalg.norm(pose.center)
    c = pose.center + rng.normal(0, 3e-4, 3) + ray * rng.normal(0, 8e-4)
    n = pose.normal + rng.normal(0, math.radians(1.5), 3)
    return CirclePose(c, n / np.linalg.norm(n), pose.radius)


def _distances(fed: int):
    """Per (moving, age): the squared distances of the truth from the prediction, in the stated covariance and in the
    capped isotropic sigmas."""
    out = {}
    for seed in range(24):
        rng = np.random.default_rng(seed)
        phases = rng.uniform(0, 2 * np.pi, 8)
        t0 = rng.uniform(0, 20)
        track = PoseTrack()
        for k in range(fed):
            track.accept(_noisy(_truth(t0 + k / FPS, phases), rng), t0 + k / FPS)
        last = t0 + (fed - 1) / FPS
        for moving in (True, False):
            for age in AGES:
                stamp = last + age / FPS
                pred = track.predict(stamp, moving=moving)
                truth = _truth(stamp, phases)
                e = offset(pred, truth)
                capped = float(e[:3] @ e[:3]) / pred.sigma_m ** 2 + float(e[3:] @ e[3:]) / pred.sigma_rad ** 2
                out.setdefault((moving, age), []).append((pred.mahalanobis(truth), capped))
    return out


def test_the_stated_covariance_holds_its_truth_at_every_age():
    for fed in (2, 45):  # a young track (its velocity unknown) and an established one
        d = _distances(fed)
        for (moving, age), v in d.items():
            stated = np.array([x[0] for x in v])
            assert np.mean(stated < CHI2_5_3SIGMA) >= 23 / 24, (fed, moving, age, np.sort(stated)[-3:])
        allv = np.array([x[0] for v in d.values() for x in v])
        assert np.mean(allv < CHI2_5_3SIGMA) >= 0.985, fed


def test_the_capped_sigmas_do_not_and_the_covariance_still_informs():
    d = _distances(45)
    capped_late = np.array([x[1] for (moving, age), v in d.items() if age >= 30 for x in v])
    assert np.mean(capped_late < CHI2_5_3SIGMA) < 0.7  # the gate's scale is no statement of the error
    # informative one frame on: the centre's largest 1-sigma within a few mm, the normal's within 10 deg
    rng = np.random.default_rng(0)
    phases = rng.uniform(0, 2 * np.pi, 8)
    track = PoseTrack()
    for k in range(45):
        track.accept(_noisy(_truth(k / FPS, phases), rng), k / FPS)
    C = track.predict(45 / FPS).covariance
    assert math.sqrt(max(np.linalg.eigvalsh(C[:3, :3]))) < 3e-3
    assert math.degrees(math.sqrt(max(np.linalg.eigvalsh(C[3:, 3:])))) < 10.0
