"""``Evaluation.add``'s Mahalanobis distance of a pose's error in its stated covariance (``d2``): closed-form cases
against the simulator-style truth (a pose 1 mm off along x with a 1 mm sigma: d2 = 1), and a singular covariance
leaving ``d2`` nan instead of raising (it ended a whole replay)."""

import math
from types import SimpleNamespace

import numpy as np

from surgapp.vision.circle_pose import CirclePose
from surgapp_needle_ar.evaluation import Evaluation


def _add(ev, C):
    T = np.eye(4)
    T[:3, 3] = (0.0, 0.0, 0.05)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # the plane facing the camera (normal -z)
    pose = CirclePose(np.array([0.001, 0.0, 0.05]), np.array([0.0, 0.0, -1.0]), 0.0085)
    result = SimpleNamespace(state="tracked", ms=1.0, choice=None, pose=pose, note="", predicted=False, edge_on=True,
                             source="edge fit", covariance=C)
    return ev.add(sequence="s", frame=0, stamp=0.0, method="ours", result=result,
                  truth=SimpleNamespace(T_cam_needle=T, visible_fraction=1.0))


def test_d2_is_the_squared_error_over_the_stated_variance():
    C = np.diag([1e-6, 1e-6, 1e-6, 1e-4, 1e-4])  # 1 mm, 0.57 deg
    assert math.isclose(_add(Evaluation(), C)["d2"], 1.0, rel_tol=1e-9)


def test_a_singular_stated_covariance_leaves_d2_nan():
    row = _add(Evaluation(), np.zeros((5, 5)))
    assert math.isnan(row["d2"]) and math.isclose(row["center_mm"], 1.0)
