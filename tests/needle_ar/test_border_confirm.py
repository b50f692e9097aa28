"""A border-cut arc with no track: the confirmation's chains of agreeing poses (a misfit between agreeing frames
starts its own chain and breaks no other) and the wire's profile measured before any edge fit is paid for (poses
from a known trajectory; an image drawn by OpenCV's projection, independent of the tracker's model)."""

import math

import numpy as np

from surgapp.vision.calibration import CameraCalibration
from surgapp.vision.circle_pose import CirclePose, circle_poses
from surgapp_needle_ar import arc_fit, tracking
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar.edges import edge_pose, region_edge_image
from surgapp_needle_ar.ellipse import Lens, fit_centre_line, median
from surgapp_needle_ar.segmentation import Thresholds, segment
from surgapp_needle_ar.tracking import CONFIRM_DEG, CONFIRM_FRAMES, CONFIRM_MM, NeedleTracker
from tests.needle_ar.synthetic import DIST, K, SIZE, draw, needle_pose

NEEDLE = dis.NeedleGeometry(0.0085, 0.001, math.pi)
LENS = Lens(CameraCalibration(K=K, dist=DIST, size=SIZE))
FPS = 30.0


def _truth(k: int) -> CirclePose:
    """Frame ``k`` of a needle moving 1.5 mm and 1 deg a frame (needle-sim's free motion: up to 1.76 mm)."""
    a = math.radians(30.0 + k)
    return CirclePose(np.array([0.01 + 0.0015 * k, 0.0, 0.045]), np.array([math.sin(a), 0.0, -math.cos(a)]),
                      NEEDLE.radius)


def _misfit(k: int) -> CirclePose:
    """A border reading of frame ``k`` decided wrong: 3.2 mm and 13 deg off (needle-sim seed 29's frame 94)."""
    t = _truth(k)
    a = math.radians(30.0 + k + 13.0)
    return CirclePose(t.center + np.array([0.0, 0.0032, 0.0]), np.array([math.sin(a), 0.0, -math.cos(a)]),
                      NEEDLE.radius)


def test_a_misfit_between_agreeing_border_frames_restarts_no_confirmation():
    """Seed 29's re-entry: a pose the image decided, a misfit (decided too), three frames whose branch the chain
    picked, a decided one: the right poses confirm at the sixth frame (the misfit had restarted the one chain, and
    the needle, 3 mm on over the undecided frames, no longer agreed with the pose before it).  Not confirmed: the
    image showing the right circle and a consistent misfit in turn (two chains of decided poses), and a chain with
    one pose the image decided."""
    assert not TrackerAgree.agree(_truth(0), _misfit(1)) and not TrackerAgree.agree(_truth(0), _truth(2))
    assert CONFIRM_FRAMES == 3
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds(), fps=FPS)
    frames = [(_truth(0), True), (_misfit(1), True), (_truth(2), False), (_truth(3), False), (_truth(4), False),
              (_truth(5), True)]
    out = [tracker._confirmed(k / FPS, p, d) for k, (p, d) in enumerate(frames)]
    assert out == [False] * 5 + [True], out
    tracker.reset()
    out = [tracker._confirmed(k / FPS, _misfit(k) if k % 2 else _truth(k), True) for k in range(8)]
    assert not any(out), out
    tracker.reset()
    out = [tracker._confirmed(k / FPS, _truth(k), k == 0) for k in range(4)]
    assert not any(out), out


class TrackerAgree:
    """``NeedleTracker._agree`` by its own thresholds (``CONFIRM_MM`` / ``CONFIRM_DEG``)."""

    @staticmethod
    def agree(a: CirclePose, b: CirclePose) -> bool:
        return np.linalg.norm(a.center - b.center) <= CONFIRM_MM / 1e3 and \
            math.degrees(math.acos(min(1.0, abs(float(a.normal @ b.normal))))) <= CONFIRM_DEG


def test_a_border_arc_whose_wire_profile_is_not_measured_costs_no_edge_fit(monkeypatch):
    """A 287 deg ellipse fitted to a stub of wire the top border cuts (both closed-form circles 84 mm off, inside the
    working range): the wire's two edges are not found across its centre line (``arc_fit.wire_profile`` None).  The
    edge fit started at the true pose would find the wire (it converges), but neither closed form's does, and the
    readings need the profile: the tracker reads the arc as undecided without spending an edge fit on it (before:
    both closed forms' fits, the same outcome)."""
    T = needle_pose(np.array([-0.01809, -0.03869, 0.05162]), 48.7, 127.4, 231.1)
    image = draw(T, seed=388)
    seg = segment(image, Thresholds(), (0, 0, *SIZE))
    fit = fit_centre_line(LENS, seg.pixels)
    green = region_edge_image(image, seg.box)
    assert arc_fit.wire_profile(green, LENS, fit, median(fit.widths)) is None
    closed = circle_poses(fit.ellipse, K, NEEDLE.radius)
    assert all(0.015 <= p.center[2] <= 0.12 and np.linalg.norm(p.center - T[:3, 3]) > 0.05 for p in closed)
    assert all(edge_pose(green, fit, p, LENS, NEEDLE) is None for p in closed)
    n = T[:3, 2] if T[:3, 2] @ T[:3, 3] < 0 else -T[:3, 2]
    assert edge_pose(green, fit, CirclePose(T[:3, 3], n, NEEDLE.radius), LENS, NEEDLE) is not None
    calls = []

    def counted(*args, **kwargs):
        calls.append(1)
        return edge_pose(*args, **kwargs)
    monkeypatch.setattr(tracking, "edge_pose", counted)
    monkeypatch.setattr(arc_fit, "edge_pose", counted)
    result = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds(), fps=FPS).process(image, stamp=0.0)
    assert result.pose is None and result.note.startswith("cut by the border"), result.note
    assert calls == []
