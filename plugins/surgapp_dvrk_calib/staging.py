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
                 camera_holder: str, robot_body: str, camera_frame: str) -> None:
        for name in (poi_board, camera_holder, robot_body):
            world.body(name)  # ConfigError naming the missing body
        self.world, self.frames, self.rng = world, frames, rng
        self.poi_board, self.calib_board = poi_board, calib_board
        self.camera_holder, self.robot_body, self.camera_frame = camera_holder, robot_body, camera_frame
        self._home = {n: world.body_pose(n) for n in (poi_board, camera_holder, robot_body)}
        self._aside(poi_board)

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


class ManualStaging:
    """A real setup: the operator places the board and moves the passive joints (confirmed in the GUI)."""

    def __init__(self, confirm: Any = None) -> None:
        self.confirm = confirm

    def _ask(self, what: str) -> None:
        if self.confirm is None or not self.confirm(what):
            raise PluginError(f"this step needs the operator: {what}; run it from the GUI, which asks before each "
                              f"step, or leave the validation out (params.validate = false)")

    def end_board_motion(self) -> None:
        """Nothing to wait for: the board may stay (step 2 and 3 do not use the camera)."""

    def place_poi_board(self, **_: Any) -> None:
        self._ask("place the validation board in a new pose under the endoscope")

    def move_passive_joints(self, **_: Any) -> None:
        self._ask("move the passive set-up joints of the camera arm and the PSM to a new configuration")

    def truth(self, frame: str) -> np.ndarray:
        raise PluginError("a real setup has no simulator truth: measure the reaching errors on the board "
                          "(paper 004 V-A: carbon paper and the conductive-foil descent)")
