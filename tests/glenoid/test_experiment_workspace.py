"""Workspace sampling geometry against closed form: distances, 5-degree spacing, camera aimed at the target."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from surgapp.errors import ConfigError, MotionRefused
from surgapp.geometry import make_T, rotation_error_deg
from surgapp_glenoid.workspace import SamplingGrid, approach_frame, plan_reach, positions


def test_paper_grid_counts_and_layers():
    spec = SamplingGrid()
    assert spec.distances == SamplingGrid.layers(0.35, 0.60, 0.05)
    pos = positions(spec)
    assert len(pos) == 6 * 7 * 7 == 294
    assert len({p.key for p in pos}) == 294
    assert np.allclose(spec.angles(), [-15, -10, -5, 0, 5, 10, 15])


def test_every_camera_is_on_its_sphere_and_looks_at_the_target():
    for p in positions(SamplingGrid()):
        T = p.T()
        assert np.linalg.norm(T[:3, 3]) == pytest.approx(p.distance, abs=1e-12)
        z_cam = T[:3, 2]  # optical axis
        assert np.allclose(z_cam, -T[:3, 3] / p.distance, atol=1e-12)  # aimed at the origin
        assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)


def test_centre_position_looks_straight_down_and_neighbours_are_5_degrees_apart():
    spec = SamplingGrid()
    pos = {(p.layer, p.row, p.col): p for p in positions(spec)}
    centre = pos[(5, 3, 3)].T()
    assert np.allclose(centre[:3, 3], [0, 0, 0.60])
    assert np.allclose(centre[:3, :3], np.diag([1, -1, -1]))
    for (li, r, c) in itertools.product(range(6), range(7), range(7)):
        here = pos[(li, r, c)].T()[:3, :3]
        for dr, dc in ((1, 0), (0, 1)):
            if r + dr < 7 and c + dc < 7:
                there = pos[(li, r + dr, c + dc)].T()[:3, :3]
                assert rotation_error_deg(there, here) == pytest.approx(5.0, abs=1e-9)


def test_theta_is_about_base_x_and_phi_about_base_y():
    pos = {(p.row, p.col): p for p in positions(SamplingGrid(distances=(0.5,)))}
    # theta = +15 deg (row 6, col 3) rotates the position about x: y = -d sin(theta), z = d cos(theta)
    t = pos[(6, 3)].T()[:3, 3]
    assert np.allclose(t, [0, -0.5 * np.sin(np.radians(15)), 0.5 * np.cos(np.radians(15))])
    # phi = +15 deg (row 3, col 6) rotates about y: x = d sin(phi)
    t = pos[(3, 6)].T()[:3, 3]
    assert np.allclose(t, [0.5 * np.sin(np.radians(15)), 0, 0.5 * np.cos(np.radians(15))])


def test_approach_frame_is_at_target_centre_with_base_axes():
    T_base_target = make_T(np.diag([1.0, -1.0, -1.0]), [0.5, 0.1, 0.02])
    T = approach_frame(T_base_target, np.array([0.06, 0.04, 0.0]))
    assert np.allclose(T[:3, :3], np.eye(3))
    assert np.allclose(T[:3, 3], [0.56, 0.06, 0.02])


def test_bad_grid_specs():
    with pytest.raises(ConfigError, match="distances"):
        SamplingGrid(distances=())
    with pytest.raises(ConfigError, match="grid"):
        SamplingGrid(grid=0)
    with pytest.raises(ConfigError, match="frames per position"):
        SamplingGrid(frames_per_position=0)
    with pytest.raises(ConfigError, match="80 deg"):
        SamplingGrid(grid=41, step_deg=5)


class _ToyRobot:
    """Reaches any tool pose within a ball around the base; FK returns exactly what IK was asked."""

    tool_link = "flange"

    def __init__(self, radius: float) -> None:
        self.radius = radius
        self._asked: dict[tuple, np.ndarray] = {}

    def ik(self, T):
        if np.linalg.norm(T[:3, 3]) > self.radius:
            raise MotionRefused(f"target {np.linalg.norm(T[:3, 3]):.3f} m from the base is beyond reach")
        q = tuple(np.round(T[:3, 3], 9)) + (len(self._asked),)
        self._asked[q] = T
        return np.array(q)

    def fk(self, q):
        return {"flange": self._asked[tuple(q)]}


def test_plan_reach_keeps_unreachable_positions_with_the_reason():
    T_tool_cam = make_T(np.eye(3), [0, 0, 0.1])
    items = positions(SamplingGrid(distances=(0.35, 0.60), grid=3))
    T_base_A = make_T(np.eye(3), [0.5, 0.0, 0.0])
    reach = plan_reach(_ToyRobot(radius=0.8), T_base_A, T_tool_cam, items)
    assert [r.key for r in reach] == [p.key for p in items]
    far = [r for r in reach if not r.reachable]
    near = [r for r in reach if r.reachable]
    assert far and near
    assert all("beyond reach" in r.reason for r in far)
    for r, p in zip(reach, items):
        if r.reachable:
            assert np.allclose(np.array(r.T_base_cam), T_base_A @ p.T())
