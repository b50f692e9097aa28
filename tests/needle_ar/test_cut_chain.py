"""A cut arc leaning on the held pose is fitted with a prior whose normal is the held pose's and the last cut arc's
product of Gaussians (``NeedleTracker._chained``: each as uncertain as a fed pose plus the turn the needle's motion
allows since), not the held pose's normal at the capped 6-deg sigma, which goes stale as the needle turns through the
tissue and pulled the cut arcs' normals with it.  Truth: the synthetic needle (OpenCV-drawn,
``tests.needle_ar.synthetic``) 58 mm away, 12 deg from face-on: whole arcs, then 100-deg pieces for 40 frames (1.3 s)
while the plane turns 0.3 deg a frame (9 deg/s: needle-sim's suturing wobble turns the normal up to 6 deg x 2 pi x
|(0.21, 0.17) Hz| = 10.2 deg/s), so the held pose ends 12 deg off."""

import dataclasses
import math

import numpy as np

from surgapp.vision.calibration import CameraCalibration
from surgapp.vision.circle_pose import CirclePose, normal_angle
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar.continuity import FED_FLOOR_RAD, MOTION_SPEED_RAD, Prediction
from surgapp_needle_ar.ellipse import Lens
from surgapp_needle_ar.segmentation import Thresholds
from surgapp_needle_ar.tracking import NeedleTracker, _CutChain
from tests.needle_ar.synthetic import DIST, K, SIZE, draw, needle_pose

LENS = Lens(CameraCalibration(K=K, dist=DIST, size=SIZE))
NEEDLE = dis.NeedleGeometry(0.0085, 0.001, math.pi)
WHOLE, CUT, TURN_DEG = 8, 40, 0.3  # frames of whole arcs, of cut arcs; the plane's turn a cut frame


def _truth(k: int) -> np.ndarray:
    """The needle's pose at frame ``k``: 12 deg from face-on, turning ``TURN_DEG`` a frame once the arc is cut."""
    return needle_pose([0.004, -0.006, 0.058], 12.0 + TURN_DEG * max(0, k - WHOLE), 120.0)


def _image(k: int) -> np.ndarray:
    """Frame ``k``: the whole arc, then its middle 100 deg (the rest under the tissue)."""
    return draw(_truth(k), arc_deg=180.0 if k < WHOLE else 100.0, seed=k)


def test_cut_arcs_follow_the_turning_needle_not_the_stale_held_pose():
    """Every cut frame is posed leaning on the track within 2.5 deg / 1 mm of the truth (0.1-1.7 deg, 0.02-0.68 mm),
    the last 20 at medians within 1.5 deg / 0.4 mm (1.1 deg, 0.30 mm), though the held pose is 6-12 deg off by then.
    Before, the held pose's prior pulled them: 2.0-3.5 deg off over the last 20 (median 2.6 deg, 0.47 mm)."""
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    out = [tracker.process(_image(k), stamp=k / 30) for k in range(WHOLE + CUT)]
    assert out[WHOLE - 1].pose is not None and out[WHOLE - 1].note == ""
    centres, normals = [], []
    for k in range(WHOLE, WHOLE + CUT):
        r, T = out[k], _truth(k)
        assert r.pose is not None and r.note == "cut arc" and r.predicted, (k, r.note)
        centres.append(float(np.linalg.norm(r.pose.center - T[:3, 3])))
        normals.append(math.degrees(normal_angle(r.pose.normal, T[:3, 2])))
        assert centres[-1] < 0.001 and normals[-1] < 2.5, (k, centres[-1], normals[-1])
    assert float(np.median(normals[-20:])) < 1.5, normals[-20:]
    assert float(np.median(centres[-20:])) < 0.0004, centres[-20:]


def test_the_chained_prior_is_the_two_normals_product_of_gaussians():
    """``_chained`` in closed form: after a cut arc posed on the same held pose, the prior's normal is the
    inverse-variance mean of the held normal (``FED_FLOOR_RAD`` and ``MOTION_SPEED_RAD`` times the prediction's age)
    and the last arc's (the same, times the time since that arc), its sigma the fused one, no looser than the held
    prediction's; the centre and its sigma stay the held prediction's.  With no chain, another track, another held
    pose or an older stamp the held prediction is the prior unchanged."""
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    held_normal = np.array([0.0, math.sin(0.2), -math.cos(0.2)])
    held = CirclePose(np.array([0.004, -0.006, 0.058]), held_normal, 0.0085)
    pred = Prediction(held, 0.002, math.radians(6.3), 0.8, held=True, track=1)
    arc_normal = np.array([math.sin(0.1), 0.0, -math.cos(0.1)])  # the last cut arc, 0.1 s before
    tracker._chain = _CutChain(1, tuple(held.center.tolist()), tuple((-arc_normal).tolist()), 2.0)  # (sign-free)
    got = tracker._chained(pred, 2.1)
    w_held = 1.0 / (FED_FLOOR_RAD ** 2 + (MOTION_SPEED_RAD * 0.8) ** 2)
    w_arc = 1.0 / (FED_FLOOR_RAD ** 2 + (MOTION_SPEED_RAD * 0.1) ** 2)
    mean = w_held * held_normal + w_arc * arc_normal
    assert np.allclose(got.pose.normal, mean / np.linalg.norm(mean), atol=1e-12)
    assert math.isclose(got.sigma_rad, 1.0 / math.sqrt(w_held + w_arc), rel_tol=1e-12)
    assert got.sigma_rad < pred.sigma_rad  # (the fused sigma, tighter than the held 6.3 deg here)
    assert np.array_equal(got.pose.center, held.center) and got.sigma_m == pred.sigma_m and got.track == 1
    loose = dataclasses.replace(pred, sigma_rad=math.radians(1.0))  # a held prediction tighter than the fusion
    assert tracker._chained(loose, 2.1).sigma_rad == loose.sigma_rad
    for other in (dataclasses.replace(pred, track=0),
                  dataclasses.replace(pred, pose=dataclasses.replace(held, center=held.center + 1e-4))):
        assert tracker._chained(other, 2.1) is other
    assert tracker._chained(pred, 2.0) is pred
    tracker._chain = None
    assert tracker._chained(pred, 2.1) is pred


def test_an_arc_the_border_cuts_is_not_chained_and_ends_the_chain(monkeypatch):
    """Only a tissue-cut arc chains: an arc the image border cuts, leaning on the track right after tissue-cut ones,
    is fitted with the held prediction itself as prior and leaves no chain (chained, needle-sim free motion's needle
    leaving the view had a border arc 21 deg off pass the gate).  The drawn sequence above; one cut frame is called
    cut by the border (``_cut`` stubbed, its edges undecided), and the prior each cut frame's fit gets is recorded."""
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    border_frame = WHOLE + 5
    priors: dict[int, str] = {}
    frame = {"k": 0}
    cut, cut_on_edges = tracker._cut, tracker._cut_on_edges

    def classify(fit, seg):
        return "cut by the border" if frame["k"] == border_frame else cut(fit, seg)

    def border_poses(*args, **kwargs):
        return None  # the border arc's edges decide nothing: it leans on the track

    def spy(start, fit, seg, pred, prior=None):  # the held prediction itself, or a chained prior
        priors[frame["k"]] = "held" if prior is None or prior is pred else "chained"
        return cut_on_edges(start, fit, seg, pred, prior)

    monkeypatch.setattr(tracker, "_cut", classify)
    monkeypatch.setattr(tracker, "_border_poses", border_poses)
    monkeypatch.setattr(tracker, "_cut_on_edges", spy)
    for k in range(border_frame + 3):
        frame["k"] = k
        tracker.process(_image(k), stamp=k / 30)
    assert [priors.get(k) for k in range(WHOLE, border_frame + 3)] == \
        ["held"] + ["chained"] * 4 + ["held"] + ["held", "chained"]  # the border arc; then the chain starts again
