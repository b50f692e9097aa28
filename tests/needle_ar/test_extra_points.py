"""The paper's optional extra points, in the simulation: a coloured ring on the needle and the gripper's grasp
at one third of the arc each pick the true circle of the two (the simulator's pose as the truth)."""

import math

import numpy as np
import pytest

from surgapp.sim.world import SimWorld, look_at
from surgapp.vision.calibration import CameraCalibration
from surgapp.vision.circle_pose import circle_poses, normal_angle
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar.ellipse import Lens, fit_centre_line
from surgapp_needle_ar.segmentation import Thresholds, ring_point, segment

K = np.array([[477.0, 0, 399.5], [0, 477.0, 299.5], [0, 0, 1]])
LENS = Lens(CameraCalibration(K=K, dist=np.zeros(5), size=(800, 600)))
NEEDLE = dis.NeedleGeometry(0.0085, 0.001, math.pi, grasp=1 / 3, ring=0.5)


@pytest.fixture(scope="module")
def world():
    w = SimWorld.from_config({"renderer": "auto", "background": [0.5, 0.1, 0.1], "bodies": [
        {"name": "needle", "kind": "needle", "ring": 0.5}]}, seed=2)
    yield w
    w.close()


@pytest.mark.parametrize("rpy", [(40, 10, 0), (-35, 20, 60), (30, -30, 150), (50, 0, -100)])
def test_ring_and_grasp_pick_the_true_circle(world, rpy):
    from surgapp.sim.world import pose_T
    world.set_body_pose("needle", pose_T([0, 0, 0], list(rpy)))
    world.set_body_pose("needle_gripper", pose_T([0, 0, 0], list(rpy)))
    T_wc = look_at([0.004, -0.006, 0.045], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    img = world.render(T_wc, K, (800, 600))
    T = np.linalg.inv(T_wc) @ world.body_pose("needle")
    seg = segment(img, Thresholds())
    fit = fit_centre_line(LENS, seg.pixels)
    poses = circle_poses(fit.ellipse, K, NEEDLE.radius)
    errs = [normal_angle(p.normal, T[:3, 2]) for p in poses]
    true = int(np.argmin(errs))
    assert math.degrees(errs[true]) < 3 and math.degrees(normal_angle(poses[0].normal, poses[1].normal)) > 15
    ring = ring_point(img, seg, (200.0, 260.0), LENS)
    grasp = dis.grasp_gap(fit)
    assert ring is not None and grasp is not None
    # each lies where the model puts it (a fraction of the arc from the ends) on the true circle, not the other
    for px, f in ((ring, NEEDLE.ring), (grasp, NEEDLE.grasp)):
        costs = [dis.extra_point_cost(fit, p, K, NEEDLE, px, f) for p in poses]
        assert int(np.argmin(costs)) == true
        assert costs[true] < 0.5 * costs[1 - true]
