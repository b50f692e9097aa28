"""Who moves what the robot cannot: the validation board and the arms' passive joints.

In the paper a person places the board under the endoscope and moves the passive joints by hand.  In the
simulation ``SimStaging`` does it through the world (``ctx.world``: the contract's reproduction hook) with
seeded poses; on a real setup ``ManualStaging`` refuses in batch mode and names what the operator must do
(the GUI panel prompts before each step).  The measurement code never looks at which one it has.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.errors import PluginError


class SimStaging:
    """Stages the simulated experiment: board poses under the camera, passive-joint moves, truth lookups."""

    def __init__(self, world: Any, frames: Any, rng: np.random.Generator, *, poi_board: str, calib_board: str,
                 camera_holder: str, robot_body: str, camera_frame: str, needle: str | None = None,
                 backgrounds: tuple[str, ...] = ()) -> None:
        for name in (poi_board, camera_holder, robot_body, *backgrounds):
            world.body(name)  # ConfigError naming the missing body
        self.world, self.frames, self.rng = world, frames, rng
        self.poi_board, self.calib_board = poi_board, calib_board
        self.camera_holder, self.robot_body, self.camera_frame = camera_holder, robot_body, camera_frame
        self.needle, self.backgrounds, self._trials = needle, tuple(backgrounds), 0
        self._home = {n: world.body_pose(n) for n in (poi_board, camera_holder, robot_body, *backgrounds)}
        self._aside(poi_board)
        if self.has_needle():
            self.park_needle()

    def _aside(self, name: str) -> None:
        T = self.world.body_pose(name)
        T[:3, 3] += [0.0, 0.0, -5.0]  # far below the scene: out of every view and ray
        self.world.set_body_pose(name, T)
        self.world.publish()

    def end_board_motion(self) -> None:
        """Step 1 is over: its board goes out of the way."""
        if self.calib_board in self.world.bodies():
            self._aside(self.calib_board)

    def place_poi_board(self, *, shift_m: float = 0.02, tilt_deg: float = 20.0, spin_deg: float = 30.0) -> None:
        """The validation board at a seeded pose about its home pose, facing the camera."""
        T0 = self._home[self.poi_board]
        R = Rotation.from_rotvec(np.append(self.rng.uniform(-1, 1, 2) * math.radians(tilt_deg), 0.0))
        spin = Rotation.from_rotvec([0.0, 0.0, self.rng.uniform(-1, 1) * math.radians(spin_deg)])
        T = T0.copy()
        T[:3, :3] = T0[:3, :3] @ (R * spin).as_matrix()
        T[:3, 3] = T0[:3, 3] + np.append(self.rng.uniform(-shift_m, shift_m, 2), self.rng.uniform(-0.005, 0.005))
        self.world.set_body_pose(self.poi_board, T)
        self.world.publish()

    def move_passive_joints(self, *, shift_m: float = 0.02, turn_deg: float = 6.0) -> None:
        """New set-up joint configurations of both arms: each base turned and shifted a little (seeded),
        keeping the board in the camera's view and in the PSM's reach."""
        for name in (self.camera_holder, self.robot_body):
            T0 = self._home[name]
            T = T0.copy()
            T[:3, :3] = Rotation.from_rotvec(self.rng.uniform(-1, 1, 3) * math.radians(turn_deg)).as_matrix() @ T0[:3, :3]
            T[:3, 3] = T0[:3, 3] + self.rng.uniform(-shift_m, shift_m, 3)
            self.world.set_body_pose(name, T)
        self.world.publish()

    def truth(self, frame: str) -> np.ndarray:
        """T_world_<frame> from the simulator's ground truth."""
        return self.frames.lookup("world", frame)

    # --- the needle grasp trials ------------------------------------------------------------------
    def has_needle(self) -> bool:
        return self.needle is not None and self.needle in self.world.bodies() \
            and f"{self.needle}_wire" in self.world.bodies()

    def place_needle(self, *, shift_m: float = 0.012) -> str:
        """The needle lying flat at a seeded place and turn on the next background (in turn); its name."""
        from surgapp.sim import needle as sim_needle

        self._aside(self.poi_board)
        bg = self.backgrounds[self._trials % len(self.backgrounds)] if self.backgrounds else ""
        self._trials += 1
        for name in self.backgrounds:
            if name != bg:
                self._aside(name)
        T_bg = self._home[bg] if bg else self._home[self.poi_board]
        if bg:
            self.world.set_body_pose(bg, T_bg)
        model = sim_needle.needle_model(self.world, self.needle)
        T = T_bg.copy()
        spin = Rotation.from_rotvec([0.0, 0.0, self.rng.uniform(-math.pi, math.pi)]).as_matrix()
        T[:3, :3] = T_bg[:3, :3] @ spin
        T[:3, 3] = T_bg[:3, :3] @ np.array([*self.rng.uniform(-shift_m, shift_m, 2), model.wire / 2 + 1e-4]) \
            + T_bg[:3, 3]
        sim_needle.hold(self.world, self.needle, T)
        self.world.publish()
        return bg

    def park_needle(self) -> None:
        """The needle and its backgrounds out of the way (before the board is placed again)."""
        for name in (*self.backgrounds, self.needle, f"{self.needle}_wire"):
            if name in self.world.bodies():
                self._aside(name)

    def touches_needle(self, robot: Any) -> bool:
        return any(robot.jaw_contacts(f"{self.needle}_wire").values())

    def close_jaws(self, robot: Any, *, step_deg: float = 2.0, closed_deg: float = -10.0) -> bool:
        """Close the jaws step by step as the world's physics would on a light needle lying loose: a blade
        that touches the wire alone pushes it ahead (along the contact normal); the jaws stop when both
        blades touch it.  True when they closed around the wire (both blades in contact)."""
        from surgapp.sim import needle as sim_needle

        wire = f"{self.needle}_wire"
        q = robot.joint_positions()
        for jaw in np.arange(q[6], math.radians(closed_deg) - 1e-9, -math.radians(step_deg)):
            q[6] = jaw
            robot.move_joints(q, speed=1.0)
            for _ in range(20):
                contacts = robot.jaw_contacts(wire)
                touching = [b for b, c in contacts.items() if c]
                if len(touching) != 1:
                    break
                _, normal, depth = max(contacts[touching[0]], key=lambda c: c[2])
                T = self.world.body_pose(self.needle)
                T[:3, 3] -= normal * (depth + 1e-4)  # the normal points from the wire to the blade
                sim_needle.hold(self.world, self.needle, T)
            if len(touching) == 2:
                return True
        return False

    def aim_error_mm(self, base_frame: str, p_base: np.ndarray) -> float:
        """Simulator truth: distance (mm) from a point given in the robot's base frame to the needle's wire."""
        from surgapp.sim import needle as sim_needle

        model = sim_needle.needle_model(self.world, self.needle)
        p_needle = np.linalg.solve(self.truth(self.needle), self.truth(base_frame) @ np.append(p_base, 1.0))[:3]
        line = model.centre_line(721)
        return 1000 * float(np.min(np.linalg.norm(line - p_needle, axis=1)))


class ManualStaging:
    """A real setup: the operator places the board and moves the passive joints (confirmed in the GUI)."""

    def __init__(self, confirm: Any = None) -> None:
        self.confirm = confirm

    def _ask(self, what: str) -> None:
        if self.confirm is None or not self.confirm(what):
            raise PluginError(f"this step needs the operator: {what}; run it from the GUI, which asks before each "
                              f"step, or leave the validation out (params.validate = false)")

    def has_needle(self) -> bool:
        return False  # the grasp trials are graded on the simulator's contacts

    def end_board_motion(self) -> None:
        """Nothing to wait for: the board may stay (step 2 and 3 do not use the camera)."""

    def place_poi_board(self, **_: Any) -> None:
        self._ask("place the validation board in a new pose under the endoscope")

    def move_passive_joints(self, **_: Any) -> None:
        self._ask("move the passive set-up joints of the camera arm and the PSM to a new configuration")

    def truth(self, frame: str) -> np.ndarray:
        raise PluginError("a real setup has no simulator truth: measure the reaching errors on the board "
                          "(paper 004 V-A: carbon paper and the conductive-foil descent)")
