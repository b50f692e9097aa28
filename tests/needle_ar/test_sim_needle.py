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



def test_the_free_motion_bounds_hold_the_script_and_are_reached():
    """``needle.FREE_BOUNDS`` (computed from ``_free``'s terms) against the script itself, by central differences at
    random moments and phases: no speed, acceleration, turn or turn acceleration of the centre / normal beyond them, and
    the largest seen within 3 % of each (the bounds are reached, not loose)."""
    rng = np.random.default_rng(0)
    seen = np.zeros(4)
    h = 1e-3
    for _ in range(4000):
        p, t = rng.uniform(0, 2 * np.pi, 8), rng.uniform(0, 30)
        T = [needle._free(t + k * h, p) for k in (-1, 0, 1)]
        c, n = [x[:3, 3] for x in T], [x[:3, 2] for x in T]
        v, a = (c[2] - c[0]) / (2 * h), (c[2] - 2 * c[1] + c[0]) / h ** 2
        dn, ddn = (n[2] - n[0]) / (2 * h), (n[2] - 2 * n[1] + n[0]) / h ** 2
        got = [np.linalg.norm(v), np.linalg.norm(a), np.linalg.norm(np.cross(n[1], dn)),
               np.linalg.norm(np.cross(n[1], ddn))]
        seen = np.maximum(seen, got)
    b = needle.FREE_BOUNDS
    bounds = np.array([b.speed_m, b.accel_m, b.turn_rad, b.turn_accel_rad])
    assert np.all(seen <= bounds * (1 + 1e-4)), (seen, bounds)
    assert np.all(seen >= 0.97 * bounds), (seen, bounds)
