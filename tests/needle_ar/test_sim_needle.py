"""The simulated needle, gripper and organ: the truth of what the camera sees, and the rendered image
agreeing with the needle's projected centre line (OpenCV projection as the oracle)."""

import cv2
import numpy as np
import pytest

from surgapp.errors import ConfigError
from surgapp.sim import needle
from surgapp.sim.world import SimWorld, look_at, pose_T

K = np.array([[477.0, 0, 399.5], [0, 477.0, 299.5], [0, 0, 1]])
DIST = np.zeros(5)


@pytest.fixture(scope="module")
def world():
    table = {"renderer": "auto", "bodies": [
        {"name": "organ", "kind": "organ", "size": [0.12, 0.1], "relief": 0.003, "grid": 16},
        {"name": "needle", "kind": "needle", "xyz": [0.0, 0.0, 0.02]}]}
    w = SimWorld.from_config(table, seed=1)
    yield w
    w.close()


def test_visible_share_counts_the_jaws_and_the_tissue(world):
    T_cam = look_at([0.0, 0.0, 0.065], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    t = needle.needle_truth(world, "needle", T_cam, K, DIST, (800, 600))
    assert t.in_image.all()
    # the jaws hide about 2.6 mm of the 26.7 mm wire
    assert 0.82 < t.visible_fraction < 0.95
    under = pose_T([0.0, 0.0, -0.012])  # the whole circle below the surface
    t2 = needle.needle_truth(world, "needle", T_cam, K, DIST, (800, 600), T_world_needle=under)
    assert t2.visible_fraction == 0.0


def test_rendered_wire_lies_on_the_projected_centre_line(world):
    T_cam = look_at([0.0, -0.01, 0.062], [0.0, 0.0, 0.02], up=(0.0, 1.0, 0.0))
    img = world.render(T_cam, K, (800, 600))
    b, g, r = (img[..., k].astype(int) for k in range(3))
    ys, xs = np.nonzero((g > r + 40) & (g > b + 30))
    assert len(xs) > 500
    t = needle.needle_truth(world, "needle", T_cam, K, DIST, (800, 600))
    line = cv2.projectPoints(t.points_cam, np.zeros(3), np.zeros(3), K, DIST)[0].reshape(-1, 2)
    dense = np.vstack([np.linspace(a, c, 10) for a, c in zip(line[:-1], line[1:])])
    d = np.min(np.linalg.norm(np.column_stack([xs, ys])[:, None, :] - dense[None], axis=2), axis=1)
    half_width = K[0, 0] * 0.0005 / t.points_cam[:, 2].min()
    assert np.percentile(d, 99) < half_width + 1.5


def test_bad_needle_parameters():
    for body, match in (({"radius": -0.001}, "radius"), ({"arc": 0}, "arc"), ({"wire": 0.01}, "wire")):
        with pytest.raises(ConfigError, match=match):
            SimWorld.from_config({"renderer": "tiny", "bodies": [{"name": "n", "kind": "needle", **body}]})
    with pytest.raises(ConfigError, match="script"):
        SimWorld.from_config({"renderer": "tiny", "bodies": [{"name": "n", "kind": "needle",
                                                              "script": [{"kind": "dance", "duration": 1}]}]})

