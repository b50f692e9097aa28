"""Needle grasps (paper 004 V-C) against the simulator's truth: the jaws' contact grading closes around a wire
placed between the blades and not around one beside them or beyond their tips; the needle located on the
stereo endoscope's images lies on the true wire; the grasp plan puts the wire across the jaws."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from surgapp.devices.factory import DeviceEnv, open_device
from surgapp.frames import FrameRegistry
from surgapp.session.clock import SimClock
from surgapp.sim import needle as sim_needle
from surgapp.sim.world import SimWorld

from surgapp_dvrk_calib import grasp, needle_sighting
from surgapp_dvrk_calib.staging import SimStaging

SESSION = Path(__file__).resolve().parents[2] / "sessions" / "dvrk-calib-sim.toml"
NEEDLE = {"name": "needle", "kind": "needle", "gripper": False, "collision": True, "xyz": [0.0, 0.0, -5.0]}


def _env(bodies, seed=0, renderer="tiny"):
    clock = SimClock()
    frames = FrameRegistry(clock=clock)
    world = SimWorld.from_config({"bodies": bodies, "renderer": renderer}, seed=seed, frames=frames, clock=clock)
    return world, frames, DeviceEnv(frames=frames, clock=clock, seed=seed, world_factory=lambda: world)


def _wire_across_jaws(world, frames, *, shift_y=0.0, depth=grasp.GRASP_DEPTH):
    """Put the needle so its +x wire point sits ``depth`` along the true jaw axis and ``shift_y`` along the
    closing direction, the wire along tip x (the grasp geometry), and return that pose."""
    T_tip = frames.lookup("world", "psm_true_tool_tip")
    model = sim_needle.needle_model(world, "needle")
    R = np.column_stack([T_tip[:3, 1], T_tip[:3, 0], -T_tip[:3, 2]])  # radial = tip y, tangent = tip x
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = T_tip[:3, 3] + depth * T_tip[:3, 2] + shift_y * T_tip[:3, 1] - model.radius * R[:, 0]
    sim_needle.hold(world, "needle", T)
    return T


@pytest.mark.parametrize("shift_y, depth, grasped", [
    (0.0, grasp.GRASP_DEPTH, True),      # between the blades: both close on it
    (0.0015, grasp.GRASP_DEPTH, True),   # off-centre: the first blade pushes it to the other
    (0.0065, grasp.GRASP_DEPTH, False),  # beside the open jaws: pushed away, never between them
    (0.0, 0.0125, False),                # 2.5 mm beyond the blade tips: missed
])
def test_jaws_close_around_a_wire_only_when_it_lies_between_them(shift_y, depth, grasped):
    world, frames, env = _env([NEEDLE, {"name": "stand", "kind": "primitive", "shape": "box", "size": [0.01] * 3,
                                        "xyz": [0.0, 0.0, -1.0], "collision": False}])
    psm = open_device("psm", "robot", {"backend": "sim-psm", "control_dt": 0.5}, env)
    with world, psm:
        psm.move_joints(np.array([0.1, -0.1, 0.15, 0.2, 0.1, -0.1, grasp.JAW_OPEN]), speed=1.0)
        staging = SimStaging(world, frames, np.random.default_rng(0), poi_board="stand", calib_board="none",
                             camera_holder="stand", robot_body="stand", camera_frame="camera", needle="needle")
        _wire_across_jaws(world, frames, shift_y=shift_y, depth=depth)
        assert not staging.touches_needle(psm)
        assert staging.close_jaws(psm) is grasped
        contacts = psm.jaw_contacts("needle_wire")
        assert bool(contacts["jaw_left"] and contacts["jaw_right"]) is grasped
        if grasped:  # the two blades press from opposite sides
            nl, nr = contacts["jaw_left"][0][1], contacts["jaw_right"][0][1]
            assert float(nl @ nr) < -0.5


def test_grasp_pose_puts_the_wire_across_the_jaws_at_the_grasp_depth():
    T_needle = np.eye(4)
    T_needle[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T_needle[:3, 3] = [0.01, 0.02, -0.12]
    poses = grasp.grasp_poses(T_needle, 0.0085)
    per_point = 2 * len(grasp.TILTS_DEG)
    assert len(poses) == per_point * len(grasp.SHIFTS_DEG)
    for k, T in enumerate(poses):
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        phi = np.radians(grasp.SHIFTS_DEG[k // per_point])  # the point on the wire, its tangent there
        radial = np.cos(phi) * T_needle[:3, 0] + np.sin(phi) * T_needle[:3, 1]
        tangent = -np.sin(phi) * T_needle[:3, 0] + np.cos(phi) * T_needle[:3, 1]
        local = np.linalg.solve(T, np.append(T_needle[:3, 3] + 0.0085 * radial, 1.0))[:3]
        np.testing.assert_allclose(local, [0.0, 0.0, grasp.GRASP_DEPTH], atol=1e-12)
        assert abs(T[:3, 0] @ tangent) == pytest.approx(1.0)           # the wire's tangent along tip x
        tilt = grasp.TILTS_DEG[(k % per_point) // 2]                    # the jaws come down onto its plane
        assert T[:3, 2] @ T_needle[:3, 2] == pytest.approx(-np.cos(np.radians(tilt)))


def test_needle_found_on_the_stereo_endoscope_lies_on_the_true_wire():
    cfg = tomllib.loads(SESSION.read_text())
    world, frames, env = _env([b for b in cfg["sim"]["bodies"]], seed=3, renderer="auto")
    cams = [open_device(role, "camera", {**cfg["devices"][role], "calibration": "truth"}, env)
            for role in ("camera", "camera_right")]
    staging = SimStaging(world, frames, np.random.default_rng(3), poi_board="poi_board", calib_board="calib_board",
                         camera_holder="endoscope_holder", robot_body="endoscope_holder", camera_frame="endoscope",
                         needle="needle", backgrounds=("bg_white", "bg_photo", "bg_pad"))
    model = sim_needle.needle_model(world, "needle")
    errors = []
    with world, cams[0], cams[1]:
        staging.end_board_motion()
        assert isinstance(needle_sighting.locate(cams[0].grab().image, cams[0].calibration, 0.0085, math.pi), str)
        T_l_r = frames.lookup(cams[0].frame, cams[1].frame)
        for _ in range(4):
            staging.place_needle()
            left, right = cams[0].grab(), cams[1].grab()
            seen = needle_sighting.locate(left.image, cams[0].calibration, model.radius, model.arc,
                                          wire=model.wire, right=(right.image, cams[1].calibration, T_l_r))
            assert not isinstance(seen, str), seen
            T_true = frames.lookup(cams[0].frame, "needle", stamp=left.stamp)
            line = (T_true[:3, :3] @ model.centre_line(721).T).T + T_true[:3, 3]
            errors.append(1000 * np.min(np.linalg.norm(line - seen.grasp_C, axis=1)))
    assert max(errors) < 2.0 and np.mean(errors) < 1.0, errors
