"""The 3D world view: robot links from the URDF, textured targets, names only for important frames, the rest on hover."""

from __future__ import annotations

import numpy as np
import pytest

from surgapp.frames import FrameRegistry
from surgapp.plugin.visuals import Mesh, Scene

pytestmark = pytest.mark.gui


def test_panda_links_come_from_its_urdf_at_their_registry_frames(tmp_path) -> None:
    import xml.etree.ElementTree as ET
    from surgapp.render.world_items import world_items
    from surgapp.sim.panda import SimPanda  # noqa: F401  (the backend the sessions use)
    from surgapp.kinematics.panda import panda_urdf_path

    class Robot:  # what world_items reads of a robot device: its URDF and link frame names
        kind = "robot"
        kin = type("Kin", (), {"urdf_path": panda_urdf_path()})()
        _frame_of = {f"panda_link{i}": f"arm_link{i}" for i in range(8)} | {"panda_hand": "arm_hand"}

    items = world_items(None, {"robot": Robot()}, tmp_path)
    root = ET.parse(panda_urdf_path()).getroot()
    visual_links = [l.get("name") for l in root.iter("link") if l.find("visual/geometry/mesh") is not None
                    and l.get("name") in Robot._frame_of]
    assert sorted(it.frame for it in items) == sorted(Robot._frame_of[n] for n in visual_links)
    for it in items:
        assert it.path.endswith(".obj") and __import__("os").path.isfile(it.path)
        assert np.allclose(np.array(it.T_frame_mesh), np.eye(4))  # the Panda's visual origins are at the links


def test_a_target_is_a_plane_of_its_size_with_its_texture(tmp_path) -> None:
    import cv2
    from surgapp.render.world_items import body_items
    from surgapp.sim.world import SimWorld
    with SimWorld.empty(seed=1) as world:
        world.add_body("target", "t1", image="aruco:DICT_4X4_50:3", size=0.05)
        items = body_items(world, tmp_path)
        tex = world.body("t1").texture.image
    (plane,) = items
    assert plane.primitive == "plane" and plane.frame == "t1" and plane.size == pytest.approx((0.05, 0.05))
    png = cv2.cvtColor(cv2.imread(plane.texture), cv2.COLOR_BGR2RGB)
    assert png.shape == tex.shape and np.array_equal(png, tex)


def test_only_important_frames_are_named_and_hover_names_any(qtbot) -> None:
    from surgapp.gui.vtk_views import WorldView
    reg = FrameRegistry(clock=lambda: 0.0)
    for i, name in enumerate(["a", "b", "c"]):
        T = np.eye(4)
        T[:3, 3] = [0.2 * i, 0.0, 0.0]
        reg.set("world", name, T, static=True)
    view = WorldView()
    qtbot.addWidget(view)
    view.resize(400, 300)
    view.show()
    qtbot.waitExposed(view)
    scene = Scene({"ax": Mesh("ax", "b", primitive="axes", size=(0.05,))})
    view.refresh(scene, reg)
    assert set(view.frames_layer._labels) == {"world", "b"}  # the root and the frame the plugin draws axes at
    # where frame "c" is drawn, from the camera's own projection (not the view's picking)
    ren = view.renderer
    w, h = view.GetRenderWindow().GetSize()
    M = np.array([[ren.GetActiveCamera().GetCompositeProjectionTransformMatrix(w / h, -1, 1).GetElement(r, c)
                   for c in range(4)] for r in range(4)])
    ndc = M @ np.array([0.4, 0.0, 0.0, 1.0])
    x, y = (ndc[0] / ndc[3] + 1) / 2 * w, (ndc[1] / ndc[3] + 1) / 2 * h
    ratio = view.devicePixelRatioF() or 1.0
    assert view.frame_at(x / ratio, y / ratio) == "c"
    assert view.frame_at(x / ratio + 60, y / ratio + 60) is None
