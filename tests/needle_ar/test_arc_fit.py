"""A border-cut arc read from the image alone (``arc_fit``: known radius and wire width, no ellipse, no prediction),
and the tracker re-acquiring a needle that re-enters the view after its track went stale (synthetic images drawn
by OpenCV's projection, independent of the tracker's model)."""

import math

import numpy as np

from surgapp.vision.calibration import CameraCalibration
from surgapp.vision.circle_pose import circle_poses, normal_angle
from surgapp_needle_ar import arc_fit
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar.edges import region_edge_image
from surgapp_needle_ar.ellipse import Lens, fit_centre_line, median
from surgapp_needle_ar.segmentation import Thresholds, segment
from surgapp_needle_ar.tracking import STALE_S, NeedleTracker
from tests.needle_ar.synthetic import DIST, K, SIZE, draw, needle_pose

NEEDLE = dis.NeedleGeometry(0.0085, 0.001, math.pi)
LENS = Lens(CameraCalibration(K=K, dist=DIST, size=SIZE))
# needles the image border cuts to 97-130 deg of seen arc (centre, tilt, tilt axis, spin; from a seeded draw of
# border poses), whose closed-form circles are 14-24 mm off
CASES = (((0.0058, 0.0240, 0.0389), 28.7, 124.6, 228.7), ((-0.0015, -0.0238, 0.0362), 58.5, 57.1, 144.8))


def _errors(pose, T):
    return 1e3 * np.linalg.norm(pose.center - T[:3, 3]), math.degrees(normal_angle(pose.normal, T[:3, 2]))


def test_a_border_cut_arc_is_read_from_the_image_alone():
    """The best-fitting reading lies within 1.5 mm / 5 deg of the truth, the other branch (the normal > 20 deg off)
    is read too, at a worse edge RMS (how much worse varies with the image noise: 1.3-1.7x here, so the tracker
    decides only on a clear margin and otherwise lets a track pick the branch), and both closed-form circles of
    the same centre line are more than 10 mm off."""
    for k, (c, tilt, axis, spin) in enumerate(CASES):
        T = needle_pose(np.array(c), tilt, axis, spin)
        image = draw(T, seed=k)
        seg = segment(image, Thresholds(), (0, 0, *SIZE))
        fit = fit_centre_line(LENS, seg.pixels)
        assert min(_errors(p, T)[0] for p in circle_poses(fit.ellipse, K, NEEDLE.radius)) > 10.0
        readings = arc_fit.readings(region_edge_image(image, seg.box), fit, LENS, NEEDLE, NEEDLE.wire / 2,
                                    median(fit.widths))
        mm, deg = _errors(readings[0].pose, T)
        assert mm < 1.5 and deg < 5.0, (k, mm, deg)
        mirror = [r for r in readings[1:] if _errors(r.pose, T)[1] > 20.0]
        assert mirror, [(r.rms_px, _errors(r.pose, T)) for r in readings]


def test_a_needle_re_entering_after_its_track_went_stale_is_posed_where_it_is_seen():
    """Whole arcs start a track, the needle leaves the view for 0.7 s (> ``STALE_S``) and re-enters at the border
    5 cm away as a ~100 deg arc: its stale prediction neither poses it nor gates it.  Once three frames agree
    (two of them decided by the image) the re-entering arc is measured, and the frames after it whose readings
    the image leaves undecided are posed on the branch the new track picks, reported as leaning on the track
    (note "branch from the track") and fed to the tracks without image evidence (the hypotheses' evidence gap
    only decays there; it grew by ``BORDER_COST`` a frame before review14 #1); every pose within 3 mm / 8 deg of the truth (the OpenCV-drawn wire's width
    through the lens is the mean of two directions' magnification, a few per cent off the tube's at the
    border: the poses' depth errors, 2-2.6 mm here, against 0.6-0.8 mm for the same arc drawn nearer the
    centre)."""
    c, tilt, axis, spin = CASES[0]
    fps = 30.0
    frames = [(0.0, 0.0, 0.039)] * 6 + [(0.2, 0.0, 0.039)] * 21 + [(c[0], c[1] - 0.0001 * k, c[2]) for k in range(8)]
    assert 21 / fps > STALE_S
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds(), fps=fps)
    out, gaps = [], []  # gaps: the hypotheses' evidence gap before and after each frame
    for k, centre in enumerate(frames):
        T = needle_pose(np.array(centre), tilt, axis, spin)
        image = draw(T, seed=k, ss=1 if centre[0] > 0.1 else 4)  # (out of view: the background alone)
        before = abs(float(np.diff(tracker.hypotheses.evidence)[0]))
        out.append((tracker.process(image, stamp=k / fps), T))
        gaps.append((before, abs(float(np.diff(tracker.hypotheses.evidence)[0]))))
    assert all(r.pose is not None for r, _ in out[1:6])  # the track
    assert all(r.note == "no green" for r, _ in out[6:27])
    reentry = out[27:]
    notes = [r.note for r, _ in reentry]
    posed = [(r, T) for r, T in reentry if r.pose is not None]
    assert len(posed) >= len(reentry) - 3, notes
    for r, T in posed:
        mm, deg = _errors(r.pose, T)
        assert mm < 3.0 and deg < 8.0, (r.note, mm, deg)
        assert r.predicted == ("branch from the track" in r.note), r.note
    assert not posed[0][0].predicted, notes  # the first pose after the re-entry is the image's
    # a branch the track picked is no image evidence: the gap between the hypotheses only decays (memory)
    memory = tracker.hypotheses.memory
    branch = [g for (r, _), g in zip(reentry, gaps[27:]) if "branch from the track" in r.note]
    assert branch, notes
    assert all(after <= memory * before + 1e-9 for before, after in branch), branch


def test_a_straight_wire_profile_reads_without_an_error():
    """Collinear axis points (a straight stub at the border) make some planes' normal equations singular: the
    family is still scored (finite or inf), not a LinAlgError out of a frame."""
    t = np.linspace(0.0, 1.0, 12)
    profile = arc_fit.WireProfile(points=np.column_stack([300 + 60 * t, 200 + 30 * t]), widths=np.full(12, 6.0))
    centres, normals, score = arc_fit.plane_family(profile, K, 0.0085, 0.0005)
    assert len(centres) == len(normals) == len(score) > 0
    assert not np.isnan(score).any()
