"""The virtual instrument: the shaft through the incision, tooltip motion scaled from the pen, roll mapped."""

import numpy as np
from scipy.spatial.transform import Rotation

from surgapp_dodecapen.instrument import InstrumentMapping, InstrumentSettings, draw_tool, tool_visuals


def _pen(R=np.eye(3), t=(0.0, 0.0, 0.3)):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def test_tool_pivots_about_the_incision_and_follows_the_tip():
    s = InstrumentSettings(incision=(0.1, 0.0, 0.1), offset=(0.0, 0.0, -0.08), scale=2.0)
    m = InstrumentMapping(s)
    tip = np.array([0.0, 0.0, -0.15])
    home = m.update(_pen(), tip)
    assert np.allclose(home.T_world_instrument[:3, 3], [0.1, 0.0, 0.02])
    moved = m.update(_pen(t=(0.01, 0.0, 0.3)), tip)
    assert np.allclose(moved.T_world_instrument[:3, 3] - [0.1, 0, 0.1], [0.02, 0.0, -0.08])
    z = moved.T_world_instrument[:3, 2]
    to_incision = np.array([0.1, 0, 0.1]) - moved.T_world_instrument[:3, 3]
    assert np.allclose(np.cross(z, to_incision), 0, atol=1e-12)  # the shaft passes through the incision
    assert np.isclose(moved.depth_m, np.linalg.norm(to_incision))


def test_roll_about_the_pen_axis_becomes_tool_roll_and_can_open_the_jaws():
    s = InstrumentSettings(roll_opens_jaws_deg=20.0)
    m = InstrumentMapping(s)
    tip = np.array([0.0, 0.0, -0.15])
    m.update(_pen(), tip)
    R = Rotation.from_rotvec([0, 0, np.radians(30)]).as_matrix()
    state = m.update(_pen(R=R, t=(0, 0, 0.3) - R @ tip + tip), tip)
    assert np.isclose(state.roll_deg, 30.0) and np.isclose(state.jaw_deg, 10.0)
    items = tool_visuals(state, s)
    assert {i.key for i in items} == {"dodecapen/instrument/shaft", "dodecapen/instrument/jaw0",
                                      "dodecapen/instrument/jaw1"}


def test_overlay_draws_on_the_scope_image():
    s = InstrumentSettings(incision=(0.0, 0.0, 0.0), offset=(0.0, 0.0, 0.08))
    state = InstrumentMapping(s).update(_pen(), np.zeros(3))
    K = np.array([[400.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
    T_scope_world = np.eye(4)
    T_scope_world[2, 3] = 0.05
    img = np.zeros((480, 640, 3), np.uint8)
    out = draw_tool(img, state, s, T_scope_world, K, np.zeros(5))
    assert out[240, 320].sum() > 0 and img.sum() == 0
    lost = draw_tool(img, state, s, T_scope_world, K, np.zeros(5), lost=True)
    assert lost[20:45, 20:160, 2].max() == 255  # the red "pen lost" label
