"""A suturing needle seen in two pieces (an arc and its tip out of the tissue, the wire between them under it): the
centre line's span runs across the break, so the arc looks whole; posed by the closed form from its pieces it is
millimetres off (needle-sim seed 47's suturing).  The break wider than the gripper's jaws leave makes it a cut arc,
posed from the track; the jaws' own break keeps a whole arc whole (synthetic images drawn by OpenCV's projection,
independent of the tracker's model)."""

import math

import numpy as np

from surgapp.vision.calibration import CameraCalibration
from surgapp.vision.circle_pose import normal_angle
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar.ellipse import Lens
from surgapp_needle_ar.tracking import NeedleTracker
from surgapp_needle_ar.segmentation import Thresholds
from tests.needle_ar.synthetic import DIST, K, SIZE, draw, needle_pose


def _pieces(T, pieces, seed):
    """The needle at ``T`` showing only the arcs ``pieces`` ((from, to) deg of its 180 deg, 0 at its middle): each
    piece drawn by ``synthetic.draw`` (the needle spun so the drawn arc covers it), the images' greener pixels kept."""
    out = None
    for k, (a0, a1) in enumerate(pieces):
        spin = np.eye(4)
        c = math.radians((a0 + a1) / 2)
        spin[:2, :2] = [[math.cos(c), -math.sin(c)], [math.sin(c), math.cos(c)]]
        img = draw(T @ spin, arc_deg=a1 - a0, seed=seed + 100 * k)
        out = img if out is None else np.where((img[..., 1:2] > out[..., 1:2]), img, out)
    return out


def _run(late_pieces, tilt, z, frames=(10, 6)):
    """A track on the whole arc for ``frames[0]`` frames, then ``frames[1]`` frames showing ``late_pieces``; the
    later frames' results and truths."""
    tracker = NeedleTracker("ours", Lens(CameraCalibration(K=K, dist=DIST, size=SIZE)), SIZE,
                            dis.NeedleGeometry(0.0085, 0.001, math.pi, grasp=1 / 3), Thresholds())
    out = []
    for k in range(sum(frames)):
        T = needle_pose(np.array([0.003, 0.002 + 0.00005 * k, z]), tilt, 30.0, 10.0 + 0.2 * k)
        late = k >= frames[0]
        image = _pieces(T, late_pieces, seed=k) if late else draw(T, seed=k)
        r = tracker.process(image, stamp=k / 30)
        if late:
            out.append((r, T))
    return out


def test_an_arc_in_two_pieces_is_a_cut_arc_posed_from_the_track():
    """A 60 deg arc (its tail's 20 deg in the tissue) and the 10 deg tip, 90 deg of wire hidden between them (span
    160 deg; seed 47's: 160-167 deg, 72-78 deg seen): each frame a cut arc posed from the whole arcs' track, its
    centre within 1 mm and its normal within 3 deg of the truth (0.05-0.62 mm; posed as a whole arc by the closed
    form of its pieces: 0.2-2.5 mm, 0.5-4.2 deg).  (At 55 deg of tilt, 60 mm away, one frame in six still reads
    >= 90 deg seen on its misfitted ellipse: not asserted here, said in MEASUREMENTS.md.)"""
    for tilt, z in ((30.0, 0.045), (40.0, 0.05)):
        for r, T in _run([(-70.0, -10.0), (80.0, 90.0)], tilt, z):
            assert r.pose is not None and r.predicted and r.note.startswith("cut arc"), r.note
            assert np.linalg.norm(r.pose.center - T[:3, 3]) < 0.001, (r.note, r.pose.center - T[:3, 3])
            assert math.degrees(normal_angle(r.pose.normal, T[:3, 2])) < 3.0, r.note


def test_the_jaws_break_keeps_a_whole_arc_measured():
    """The gripper's jaws hide 2.6 mm of wire (17.5 deg) at a third of the arc: still a whole arc, measured by the
    image (not predicted), within 1 mm and 2 deg of the truth (0.02-0.53 mm, 0.0-0.4 deg)."""
    for tilt, z in ((40.0, 0.05), (55.0, 0.06)):
        for r, T in _run([(-90.0, -38.75), (-21.25, 90.0)], tilt, z):
            assert r.pose is not None and not r.predicted, r.note
            assert np.linalg.norm(r.pose.center - T[:3, 3]) < 0.001, (r.note, r.pose.center - T[:3, 3])
            assert math.degrees(normal_angle(r.pose.normal, T[:3, 2])) < 2.0, r.note
