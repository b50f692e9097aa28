"""The pybullet simulation that stands in for every device: world, camera, tracker (robots in panda/psm).

Import the submodules directly (``surgapp.sim.world``, ``surgapp.sim.camera``, ``surgapp.sim.tracker``);
``SimWorld`` is re-exported lazily so importing ``surgapp.sim`` stays cheap.
"""

from __future__ import annotations

__all__ = ["SimWorld"]


def __getattr__(name: str):
    if name == "SimWorld":
        from surgapp.sim.world import SimWorld
        return SimWorld
    raise AttributeError(name)
