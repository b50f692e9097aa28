"""A band pose (the edge-on band's silhouette alone, several mm uncertain) is shown and published as such: a plane
square of its own colour in the AR view, its sigma in the status, its kind in the registry's hybrid edge, and no
navigation aid drawn from it."""

from types import SimpleNamespace

import numpy as np
import pytest

from surgapp.frames import FrameRegistry
from surgapp.sim.world import pose_T
from surgapp.vision.circle_pose import CirclePose
from surgapp_needle_ar import cues, runner
from surgapp_needle_ar.hybrid import HybridTracking


def _result(source: str, predicted: bool = False, covariance=None):
    pose = CirclePose(np.array([0.002, -0.001, 0.05]), np.array([0.0, 0.6, 0.8]), 0.0085)
    return SimpleNamespace(pose=pose, fit=None, source=source, predicted=predicted, covariance=covariance)


def _plane_colour(result) -> tuple:
    items = cues.visuals("camera", "needle_ours", lens=None, result=result, line_cam=None, status={}, level="ok")
    (plane,) = [i for i in items if getattr(i, "key", "") == "needle_ar/plane"]
    return plane.color


def test_band_measured_and_predicted_poses_are_drawn_apart():
    band, measured, predicted = (_plane_colour(_result("band")), _plane_colour(_result("measured")),
                                 _plane_colour(_result("predicted", predicted=True)))
    assert measured == cues.MEASURED_RGB
    assert len({band, measured, predicted}) == 3


def test_sigma_is_the_largest_centre_standard_deviation():
    rng = np.random.default_rng(7)
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    C = np.zeros((5, 5))
    C[:3, :3] = Q @ np.diag([1e-6, 4e-6, 9e-6]) @ Q.T  # 1, 2 and 3 mm along rotated axes
    C[3:, 3:] = np.eye(2) * 1e-4
    assert cues.sigma_mm(_result("band", covariance=C)) == pytest.approx(3.0, rel=1e-9)
    assert cues.sigma_mm(_result("measured")) is None


def test_hybrid_edge_carries_the_band_kind():
    frames = FrameRegistry(clock=lambda: 0.0)
    frames.set("world", "polaris", np.eye(4), static=True)
    frames.set("polaris", "scope", pose_T([0.0, 0.0, 1.0], [0, 0, 0]), stamp=0.0)
    hybrid = HybridTracking(frames, tracker_frame="polaris", tool="scope", camera_frame="camera",
                            T_tool_camera=np.eye(4), max_age_s=0.1)
    hybrid.update(0.0, pose_T([0.0, 0.0, 0.05], [10, 0, 0]), meta={"kind": "band", "sigma_mm": 5.2})
    (edge,) = [e for e in frames.edges() if e.child == hybrid.needle_frame]
    assert edge.meta["kind"] == "band" and edge.meta["sigma_mm"] == 5.2


def test_no_navigation_aid_from_a_band_pose():
    class Aid:  # the aid must not be asked for a band pose
        def update(self, *args):
            raise AssertionError("the navigation aid ran")

    frames = FrameRegistry(clock=lambda: 0.0)
    frames.set("organ", "camera", pose_T([0.0, 0.0, 0.1], [180, 0, 0]), static=True)
    hybrid = SimpleNamespace(frames=frames, camera="camera")  # the camera is placed in the mesh's frame
    frame = SimpleNamespace(stamp=0.0)
    assert runner._aid_step(Aid(), hybrid, {"mesh_frame": "organ"}, frame, _result("band"), None, None) == (None, None)
    with pytest.raises(AssertionError, match="navigation aid ran"):  # a measured pose does reach the aid
        runner._aid_step(Aid(), hybrid, {"mesh_frame": "organ"}, frame, _result("measured"), None, None)
